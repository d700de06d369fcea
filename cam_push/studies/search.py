"""The bracket update shared by the impulse searches of ``region`` (max recoverable impulse per
case) and ``gradients.bisect_istar`` (I* per push): a round evaluates impulses inside each bracket
``[lo, hi]`` (``lo`` recovered, ``hi`` not) and keeps the sub-bracket where recovery first fails,
recovery being assumed monotone in the impulse (docs/tuning.md measures where it is not)."""

from __future__ import annotations

import numpy as np


def interior_points(lo: np.ndarray, hi: np.ndarray, points: int) -> np.ndarray:
    """``points`` impulses evenly inside each bracket, ``(n, points)`` N s (``lo``, ``hi``:
    ``(n,)``); with ``points = 1`` the midpoint (a bisection). A round of them shrinks a bracket
    by ``points + 1``."""
    frac = np.arange(1, points + 1) / (points + 1)
    return lo[:, None] + (hi - lo)[:, None] * frac[None]


def first_failure_bracket(
    pts: np.ndarray, ok: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """New brackets from one round: ``pts``, ``ok`` ``(n, m)`` sorted impulses strictly inside
    the brackets ``lo``, ``hi`` ``(n,)`` and whether each recovered. Returns ``(lo, hi)``: the
    last recovered impulse before the first failure and that failure (``lo`` / ``hi`` when
    every / no impulse recovered). ``m = 0`` returns the brackets unchanged."""
    if pts.shape[1] == 0:
        return lo, hi
    rows = np.arange(len(pts))
    first = np.where((~ok).any(axis=1), (~ok).argmax(axis=1), pts.shape[1])
    ext = np.concatenate([lo[:, None], pts, hi[:, None]], axis=1)
    return ext[rows, first], ext[rows, first + 1]
