"""The WECS dashboard: a viser web page fed only by zenoh telemetry (``docs/dashboard.md``).

- :mod:`~dashboard.buffers`, :mod:`~dashboard.model` (pure): bounded buffers, robot
  registry, running metrics, staleness;
- :mod:`~dashboard.views`: what a page shows of one robot (plot series, HTML snippets);
- :mod:`~dashboard.scene`, :mod:`~dashboard.panel`, :mod:`~dashboard.app`: the viser scene,
  the per-browser panel and the app with its GUI thread;
- :mod:`~dashboard.zenoh_io`: wildcard subscriptions and operator commands (queries);
- ``wecs-dashboard`` (:mod:`~dashboard.cli`) and ``wecs-demo`` (:mod:`~dashboard.demo`).
"""
