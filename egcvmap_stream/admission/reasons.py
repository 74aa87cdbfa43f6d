"""Reason codes of the worker's refusals that neither the codec nor the updater names.

They travel in error reports and ingest replies, and replay compares them with what it
decides itself (``egcvmap_stream.replay.check``).
"""

from __future__ import annotations

#: The key's tile lies outside the worker's regions.
NOT_SERVED = "not_served"
#: The payload names another tile than its key.
WRONG_TILE = "wrong_tile"
#: Transient: the worker's queue, its tiles or held bytes, or its storage are full.
OVERLOADED = "overloaded"
#: The worker failed on the payload in a way it did not foresee.
INTERNAL = "internal_error"
#: The tile's fusion fails with this trip: it was dropped from the window.
UNFUSABLE = "unfusable_trip"
