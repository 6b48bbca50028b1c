"""``python -m flamecli`` is the ``flame`` command."""
from .cli import main

main()
