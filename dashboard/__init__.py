"""Dashboard (viser, fed by zenoh telemetry) — see issue 4."""
