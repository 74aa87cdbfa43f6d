"""The zenoh edge: session configuration, reliable publishers, enqueueing subscribers, queries."""
