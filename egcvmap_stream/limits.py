"""Documented maxima and formats of the wire messages, shared by the codec and ``schemas/``.

Every number here also appears in the JSON Schema files (``maxItems``, ``maxLength``,
``pattern``, ``minimum``/``maximum``); a test keeps the two in agreement.
"""

from __future__ import annotations

from egcvmap_stream.tiles import MAX_MERCATOR_LAT

#: Largest accepted payload of any message, bytes (checked before decoding).
MAX_PAYLOAD_BYTES = 1 << 20
#: Elements per trip batch, per tile update, and per ``added``/``modified``/``removed`` of a diff.
MAX_ELEMENTS = 500
#: Points per element.
MAX_POINTS = 1000
#: Points of a trip batch's coverage ring.
MAX_COVERAGE_POINTS = 1000
#: Entries of ``trip_ids`` (the trips behind a tile version).
MAX_TRIP_IDS = 1000
#: ``vehicle_id``, ``trip_id`` and each ``trip_ids`` entry; safe as zenoh key chunks.
ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
#: Element ids in tile updates and diffs.
ELEMENT_ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
#: SHA-256, lowercase hex.
CONTENT_HASH_PATTERN = r"^[0-9a-f]{64}$"
#: ``fuser`` names and ``model_id`` values: printable ASCII.
MAX_FUSER_LENGTH = 64
FUSER_PATTERN = r"^[ -~]{1,64}$"
MAX_MODEL_ID_LENGTH = 128
MODEL_ID_PATTERN = r"^[ -~]{0,128}$"
#: The key expression an error report is about (characters).
MAX_KEY_LENGTH = 256
#: Human-readable ``detail`` of error reports and ingest replies (characters).
MAX_DETAIL_LENGTH = 4096
#: Longitude and latitude ranges, degrees (latitude: the Web-Mercator limit).
MAX_ABS_LON = 180.0
MAX_ABS_LAT = MAX_MERCATOR_LAT
#: Times (ns since the Unix epoch), versions and supports are non-negative int64.
MAX_INT64 = (1 << 63) - 1
#: Scores are confidences in [0, 1].
MIN_SCORE = 0.0
MAX_SCORE = 1.0

#: Structural limits handed to the msgpack unpacker, so that a hostile payload cannot
#: make it allocate large structures: no array longer than the longest legal list, no
#: map with more keys than a message could plausibly carry (unknown keys included),
#: no string or binary over 64 KiB, no extension type payloads.
UNPACK_MAX_ARRAY_LEN = max(MAX_ELEMENTS, MAX_POINTS, MAX_COVERAGE_POINTS, MAX_TRIP_IDS)
UNPACK_MAX_MAP_LEN = 256
UNPACK_MAX_STR_LEN = 1 << 16
UNPACK_MAX_BIN_LEN = 1 << 16
UNPACK_MAX_EXT_LEN = 0

#: Stable rejection codes of error reports and ingest replies.
REASONS: tuple[str, ...] = (
    "invalid_message",
    "invalid_tile",
    "invalid_key",
    "wrong_tile",
    "not_served",
    "duplicate_trip",
    "stale_trip",
    "outside_tile",
    "future_trip",
    "rate_limited",
    "payload_too_large",
    "overloaded",
    "internal_error",
)
