"""`python -m stackarena …` is the `platform` command."""

from stackarena.platform.cli.main import main

main()
