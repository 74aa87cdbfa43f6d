"""The embedded end-to-end demo (``egcvmap demo``): router, workers, fleet, planner, recording."""
