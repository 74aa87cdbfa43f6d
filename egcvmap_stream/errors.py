"""One root error and narrow subclasses; the core raises, only the edge catches."""

from __future__ import annotations

from egcvmap_stream.protocol import Reason


class EgcvmapError(Exception):
    """Root of every error this package raises on purpose."""


class InvalidMessage(EgcvmapError, ValueError):
    """Bad input off the wire or from a file.

    ``field`` is the path of the offending field (``elements[3].points[7]``), ``reason``
    a stable machine-readable code: a ``Reason`` of the error reports for input off the
    wire (``invalid_message`` unless a narrower one applies), a code of its own for a bad
    configuration or fusion result; the message reads ``<field>: <detail>``.
    """

    def __init__(self, field: str, detail: str, reason: str = Reason.INVALID_MESSAGE) -> None:
        self.field = field
        self.detail = detail
        self.reason = reason
        super().__init__(f"{field}: {detail}" if field else detail)


class InvalidTile(InvalidMessage):
    """A tile or region key that is not a valid quadkey of the expected level."""

    def __init__(self, field: str, detail: str) -> None:
        super().__init__(field, detail, reason=Reason.INVALID_TILE)


class DatasetError(EgcvmapError, ValueError):
    """A malformed dataset file; names the file and the 1-based line (0: the file as a
    whole, e.g. one that is missing, which the message then names without a line)."""

    def __init__(self, path: str, line: int, detail: str) -> None:
        self.path = path
        self.line = line
        self.detail = detail
        super().__init__(f"{path}:{line}: {detail}" if line > 0 else f"{path}: {detail}")


class StateError(EgcvmapError):
    """Persisted state that is missing, corrupt or inconsistent."""


class StorageFull(StateError):
    """A write the state's file system had no room for (rolled back; may succeed later)."""


class LeaseLost(StateError):
    """This worker's lease on a shard is gone (expired, or taken at a newer epoch): it must stop serving."""


class ModelError(EgcvmapError):
    """A checkpoint that cannot be loaded or does not match its configuration."""
