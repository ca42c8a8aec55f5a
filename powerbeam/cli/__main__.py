"""``python -m powerbeam.cli``: the console command (what the launcher starts its children with)."""

from powerbeam.cli import main

main()
