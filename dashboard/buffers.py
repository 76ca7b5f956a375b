"""Bounded buffers of the dashboard: numpy ring buffers, thinned polylines, decimation,
clock-offset estimation. Pure (no zenoh, no viser), not thread-safe: :mod:`dashboard.model`
holds them under its lock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

PATH_CAPACITY: Final = 8_192
"""Points kept of the driven trail and of the reference path."""
PATH_SPACING_M: Final = 0.02
"""A trail/path point is added when it is this far from the previous one, m."""


class RingBuffer:
    """A fixed-capacity table of float rows (named columns); the oldest rows are overwritten."""

    def __init__(self, columns: Sequence[str], capacity: int) -> None:
        """``columns``: names, the first one the time ``t`` (non-decreasing); ``capacity`` > 0."""
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity!r}")
        self.columns = tuple(columns)
        self.capacity = capacity
        self.index = {name: i for i, name in enumerate(self.columns)}
        self._data = np.zeros((capacity, len(self.columns)))
        self._head = 0  # next row to write
        self._size = 0
        self.total = 0
        """Rows appended since creation (or :meth:`clear`), including overwritten ones."""

    def __len__(self) -> int:
        return self._size

    def clear(self) -> None:
        """Drop every row."""
        self._head = self._size = self.total = 0

    def extend(self, rows: FloatArray) -> None:
        """Append ``rows`` (shape ``(n, len(columns))``), oldest first."""
        rows = np.asarray(rows, dtype=float).reshape(-1, len(self.columns))
        n = rows.shape[0]
        self.total += n
        if n >= self.capacity:
            self._data[:] = rows[-self.capacity:]
            self._head, self._size = 0, self.capacity
            return
        end = self._head + n
        if end <= self.capacity:
            self._data[self._head:end] = rows
        else:
            split = self.capacity - self._head
            self._data[self._head:] = rows[:split]
            self._data[:n - split] = rows[split:]
        self._head = end % self.capacity
        self._size = min(self.capacity, self._size + n)

    def _segments(self) -> tuple[FloatArray, FloatArray]:
        """The rows as two views, older first (the second is empty until the ring wraps)."""
        if self._size < self.capacity:
            return self._data[:self._size], self._data[:0]
        return self._data[self._head:], self._data[:self._head]

    def ordered(self) -> FloatArray:
        """A copy of every row, oldest first, shape ``(len, len(columns))``."""
        older, newer = self._segments()
        return np.concatenate((older, newer))

    def last(self) -> FloatArray | None:
        """The newest row (a copy), or None if empty."""
        return None if self._size == 0 else self._data[(self._head - 1) % self.capacity].copy()

    def since(self, t_min: float, t_max: float = math.inf,
              columns: Sequence[str] | None = None) -> FloatArray:
        """The rows with ``t_min <= t <= t_max``, oldest first (a copy of only those rows).

        ``columns`` selects (and orders) the columns returned; default all. The time
        column is searched in place (binary search), so a short window of a full buffer
        costs only its own rows.
        """
        cols = slice(None) if columns is None else [self.index[c] for c in columns]
        parts = []
        for seg in self._segments():
            if seg.shape[0] == 0:
                continue
            t = seg[:, 0]
            lo = int(np.searchsorted(t, t_min, side="left"))
            hi = int(np.searchsorted(t, t_max, side="right"))
            if hi > lo:
                parts.append(seg[lo:hi, cols])
        if not parts:
            n_cols = len(self.columns) if columns is None else len(columns)
            return np.zeros((0, n_cols))
        return parts[0].copy() if len(parts) == 1 else np.concatenate(parts)

    def column(self, rows: FloatArray, name: str) -> FloatArray:
        """Column ``name`` of ``rows`` (as returned by :meth:`ordered`/:meth:`since`)."""
        return rows[:, self.index[name]]


def rows_from_samples(samples: Mapping[str, Any], columns: Sequence[str]) -> FloatArray:
    """The ``samples`` mapping of column → list as an ``(n, len(columns))`` array.

    Missing columns are NaN; lists of different lengths are cut to the shortest ``t``-aligned
    length. Raises ``ValueError`` if ``t`` is missing or a value is not numeric.
    """
    t = np.asarray(samples["t"], dtype=float).ravel()
    n = t.shape[0]
    out = np.full((n, len(columns)), np.nan)
    for i, name in enumerate(columns):
        if name in samples:
            col = np.asarray(samples[name], dtype=float).ravel()
            m = min(n, col.shape[0])
            out[:m, i] = col[:m]
    return out


def _extremes(blocks: FloatArray) -> FloatArray:
    """Two rows per block ``(k, size, cols)``: first/last time, min/max in time order."""
    out = np.empty((2 * blocks.shape[0], blocks.shape[2]))
    out[0::2, 0] = blocks[:, 0, 0]
    out[1::2, 0] = blocks[:, -1, 0]
    values = blocks[:, :, 1:]
    i_lo, i_hi = np.argmin(values, axis=1), np.argmax(values, axis=1)
    lo = np.take_along_axis(values, i_lo[:, None, :], axis=1)[:, 0, :]
    hi = np.take_along_axis(values, i_hi[:, None, :], axis=1)[:, 0, :]
    lo_first = i_lo <= i_hi
    out[0::2, 1:] = np.where(lo_first, lo, hi)
    out[1::2, 1:] = np.where(lo_first, hi, lo)
    return out


def decimate(rows: FloatArray, max_points: int) -> FloatArray:
    """At most ``max_points`` rows of ``rows`` keeping each column's extremes (min/max).

    The rows are cut into buckets of ``size = ceil(n / (max_points // 2 − 1))``
    consecutive samples (the last one may be shorter); each bucket gives two rows, at its
    first and last time, holding each column's minimum and maximum in the order they
    occur, so spikes and chattering stay visible. Column 0 (time) is not decimated this
    way. Up to ``max_points`` rows are returned unchanged. NaN values propagate to their
    bucket.
    """
    n, n_cols = rows.shape
    if n <= max_points or max_points < 4:
        return rows
    size = -(-n // (max_points // 2 - 1))
    full = n // size
    parts = [_extremes(rows[:full * size].reshape(full, size, n_cols))]
    if full * size < n:
        parts.append(_extremes(rows[full * size:][None, :, :]))
    return np.vstack(parts)


class ClockOffset:
    """Running estimate of ``wall_time − t`` of one stream, s (see module docstring).

    Each batch gives ``wall_time − t_last`` ≥ the true offset (the batch is put after its
    last sample); the minimum over the last ``window`` batches follows slow drift and the
    steps of a simulator that skips time, after at most ``window`` batches.
    """

    def __init__(self, window: int = 100) -> None:
        """Keep the last ``window`` batches."""
        self._values: deque[float] = deque(maxlen=window)

    def reset(self) -> None:
        """Forget every batch (the stream's clock restarted)."""
        self._values.clear()

    def add(self, wall_time: Any, t_last: float) -> None:
        """Take one batch: its ``wall_time`` (unix s; ignored unless a number) and last ``t``."""
        if isinstance(wall_time, (int, float)) and math.isfinite(t_last):
            self._values.append(float(wall_time) - t_last)

    @property
    def value(self) -> float | None:
        """The offset, s, or None before the first batch with ``wall_time``."""
        return min(self._values) if self._values else None


class PathBuffer:
    """A polyline thinned by distance (points closer than ``spacing_m`` are skipped)."""

    def __init__(self, capacity: int = PATH_CAPACITY, spacing_m: float = PATH_SPACING_M) -> None:
        """Keep at most ``capacity`` points spaced at least ``spacing_m`` m apart."""
        self._ring = RingBuffer(("x", "y"), capacity)
        self.spacing_m = spacing_m
        self._last: tuple[float, float] | None = None
        self.version = 0
        """Incremented whenever a point is added or the path cleared (for redraws)."""

    def __len__(self) -> int:
        return len(self._ring)

    def clear(self) -> None:
        """Forget every point."""
        self._ring.clear()
        self._last = None
        self.version += 1

    def extend(self, xs: Iterable[float], ys: Iterable[float]) -> None:
        """Add the points (x, y), m, that lie ``spacing_m`` from the last one kept."""
        added = []
        for x, y in zip(xs, ys, strict=False):
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            if self._last is None or math.hypot(x - self._last[0],
                                                y - self._last[1]) >= self.spacing_m:
                self._last = (x, y)
                added.append((x, y))
        if added:
            self._ring.extend(np.asarray(added))
            self.version += 1

    def points(self) -> FloatArray:
        """The points, oldest first, shape ``(n, 2)``, m."""
        return self._ring.ordered()
