"""``python -m flamecli`` is the ``flame`` command."""
from .cli.flame import main

main()
