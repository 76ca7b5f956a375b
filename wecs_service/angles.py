"""Angle helpers shared by the reference, the controller and the sensor models."""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """a wrapped to (−π, π], rad (so +π stays +π and −π becomes +π)."""
    return a - TWO_PI * math.ceil((a - math.pi) / TWO_PI)
