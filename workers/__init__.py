"""Runnable services: thin wiring over the library and the ``egcvmap`` commands."""
