"""``python -m powerbeam``: the console command."""

from powerbeam.cli import main

main()
