"""Built-in mappers from the knobs to physical parameters (``flamecli.mapper``)."""
