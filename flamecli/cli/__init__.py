"""``flame``: the group (flame.py), one thin module per command, and the options and
error handling they share (options.py)."""
