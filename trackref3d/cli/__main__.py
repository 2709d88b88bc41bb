"""``python -m trackref3d.cli``: what Ray jobs run (the service's and ``jobs/*.py``'s command line)."""

from trackref3d.cli import main

main()
