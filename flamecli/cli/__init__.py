"""``flame``: the group (flame.py), one thin module per command, the options they share
(options.py) and how a command ends: exit codes, errors, JSON (exits.py)."""
