"""``python -m dbff`` runs the command line."""

from dbff.cli import main

main()
