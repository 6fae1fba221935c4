"""The `platform` command line (top layer): `main` assembles one module per command group."""
