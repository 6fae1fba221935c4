"""`python -m stackarena …` is the `platform` command."""

from stackarena.platform.cli import main

main()
