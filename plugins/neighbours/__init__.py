"""Built-in neighbour searches (entry-point group ``flamecli.neighbours``)."""
