"""What every part of the updater's configuration shares: time units, validation, the plain form.

Each part's frozen config dataclass lives beside the module that uses it: ``window``
(``WindowConfig``), ``triggers`` (``TriggerConfig``), ``identity`` (``IdentityConfig``),
``tolerance`` (``ToleranceConfig``), ``evidence`` (``EvidenceConfig``), ``existence``
(``ExistenceConfig``) and ``publication`` (``PublicationConfig``).
``tile_updater.UpdaterConfig`` composes them and builds a tile's updater. This module
imports no part of the updater, so every part can import it.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from egcvmap_stream.errors import InvalidMessage

SECOND_NS = 1_000_000_000
DAY_NS = 86_400 * SECOND_NS


def require(config: object, section: str, name: str, ok: bool, detail: str) -> None:
    """Refuse ``config`` unless ``ok``: ``InvalidMessage("<section>.<name>", "<detail>, got <value>")``."""
    if not ok:
        raise InvalidMessage(f"{section}.{name}", f"{detail}, got {getattr(config, name)!r}",
                             reason="invalid_config")


def part_from_dict(part_cls: Any, data: object, section: str) -> Any:
    """One part from its plain form: missing fields take defaults, unknown ones are refused."""
    if not isinstance(data, dict):
        raise InvalidMessage(section, "must be a map")
    known = {f.name for f in fields(part_cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise InvalidMessage(f"{section}.{key}", "unknown field")
        default = getattr(part_cls(), key)
        if isinstance(default, bool) or isinstance(value, bool):
            raise InvalidMessage(f"{section}.{key}", "must be a number")
        if isinstance(default, int):
            if not isinstance(value, int):
                raise InvalidMessage(f"{section}.{key}", "must be an integer")
        elif isinstance(default, float):
            if not isinstance(value, (int, float)):
                raise InvalidMessage(f"{section}.{key}", "must be a number")
            value = float(value)
        kwargs[key] = value
    return part_cls(**kwargs)
