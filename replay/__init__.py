"""Golden recordings of the tile worker and the command that makes them (``make_golden``)."""
