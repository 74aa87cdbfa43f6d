"""What a tile worker admits, shared by the live worker and replay (pure: no I/O, no clock).

* ``step``: ``admit(key, payload, now_ns, rules, limiter)``, the one admission step of a
  trip payload, and ``into_window``, the updater's verdict on what it admitted.
* ``cut``: ``cut_to_tile``, a decoded batch cut to its tile and margin.
* the reason codes are ``protocol.Reason``, shared with the codec and the updater.
"""
