"""egcvmap-stream: streaming, incremental fusion of crowdsourced vectorized maps."""

__version__ = "0.1.0"
