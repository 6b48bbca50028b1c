"""Built-in renderers (entry-point group ``flamecli.renderer``)."""
