"""Shipped model weights and checkpoint files (the edge that reads and writes them).

The names import without torch (command help texts name the default); reading loads it.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

from egcvmap_stream.errors import ModelError

#: The checkpoint ``LearnedFuser`` loads by default, inside this package: the anchored model
#: fine-tuned on the mixture of perception-noise models.
DEFAULT_CHECKPOINT = "trip_aware_anchored_mixture.pt"
#: The anchored model trained on the standard noise model only (the default before the mixture one).
SIMULATOR_NOISE_CHECKPOINT = "trip_aware_anchored.pt"
#: A network of a quarter of the default's weights (width 32, one decoder layer) trained on the
#: same mixture, for workers that must fuse a tile in less time.
SMALL_CHECKPOINT = "trip_aware_small.pt"
#: Every checkpoint shipped inside this package; ``package:NAME`` names one as a path.
SHIPPED_CHECKPOINTS = (DEFAULT_CHECKPOINT, SIMULATOR_NOISE_CHECKPOINT, SMALL_CHECKPOINT)
PACKAGE_PREFIX = "package:"


def read_checkpoint(path: str | Path | None = None) -> tuple[dict[str, Any], str]:
    """The payload at ``path`` (default: the shipped checkpoint; ``package:NAME`` another
    shipped one) and where it came from."""
    from egcvmap_stream.model.checkpoint import from_bytes

    if path is None or str(path).startswith(PACKAGE_PREFIX):
        name = DEFAULT_CHECKPOINT if path is None else str(path)[len(PACKAGE_PREFIX) :]
        if name not in SHIPPED_CHECKPOINTS:
            raise ModelError(
                f"checkpoint: no shipped checkpoint {name!r} (shipped: {', '.join(SHIPPED_CHECKPOINTS)})"
            )
        ref = resources.files(__name__).joinpath(name)
        if not ref.is_file():
            raise ModelError(f"the shipped checkpoint {name} is missing from the package")
        return from_bytes(ref.read_bytes()), f"{PACKAGE_PREFIX}{name}"
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ModelError(f"cannot read checkpoint {p}: {exc}") from exc
    return from_bytes(data), str(p)


def shipped_checkpoint_with_weights(weights_hash: str) -> str | None:
    """``package:NAME`` of the shipped checkpoint whose card names these weights, if one does
    (a recording made with the default of its day names only the weights)."""
    for name in SHIPPED_CHECKPOINTS:
        payload, where = read_checkpoint(PACKAGE_PREFIX + name)
        if payload.get("card", {}).get("weights_hash") == weights_hash:
            return where
    return None


def write_checkpoint(payload: dict[str, Any], path: str | Path) -> None:
    """Write atomically (temporary file, then rename) so a crash never leaves half a file."""
    from egcvmap_stream.model.checkpoint import to_bytes

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_bytes(to_bytes(payload))
    tmp.replace(p)
