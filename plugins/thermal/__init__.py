"""Built-in thermal solvers and their numerics (entry-point group ``flamecli.thermal``)."""
