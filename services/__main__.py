"""`python -m services` is the `vlnav` command (used where the console script is not on PATH)."""

from services.cli import main

main()
