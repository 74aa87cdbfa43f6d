"""What a tile worker admits, shared by the live worker and replay (pure: no I/O, no clock).

* ``step``: ``admit(key, payload, now_ns, rules, limiter)``, the one admission step of a
  trip payload, and ``into_window``, the updater's verdict on what it admitted.
* ``cut``: ``cut_to_tile``, a decoded batch cut to its tile and margin.
* ``reasons``: the reason codes of the worker's own refusals.
"""
