"""The live web map view: a small HTTP server that replicates tiles and serves one page.

``model.ViewModel`` holds what the page shows (latest state, bounded history per tile,
the version that last changed each element, ground truth); ``server.ViewServer`` serves
the page, JSON endpoints and a Server-Sent Events stream; ``live.LiveSource`` feeds the
model from ``planner.TileSubscriber``. Coordinates sent to the page are in one metric
frame (``projection.ViewFrame``), so neighbouring tiles line up.
"""
