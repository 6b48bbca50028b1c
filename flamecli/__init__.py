"""flamecli: stable, art-directable particle flames (Tashiro 2021) from the command line."""
__version__ = "0.1.0"
