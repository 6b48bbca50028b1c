"""flamecli's preset scenes (TOML data), found through importlib.resources."""
