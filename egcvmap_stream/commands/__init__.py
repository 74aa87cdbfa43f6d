"""Subcommands of the ``egcvmap`` CLI, one module each (see ``egcvmap_stream.cli``)."""
