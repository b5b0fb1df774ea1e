"""``python -m aba``: the ``aba`` command line."""

from aba.cli.main import main

main()
