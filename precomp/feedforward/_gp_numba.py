"""Compiled per-sample evaluation of the GP box approximation (:class:`precomp.feedforward.gp.BoxGP`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def box_eval(
    x: float,
    v: float,
    xs: np.ndarray,
    vs: np.ndarray,
    coef: np.ndarray,
    inv_l1: float,
    inv_l2: float,
    hx: float,
    hv: float,
    out: np.ndarray,
) -> None:
    """Write mean, d/dx, d²/dx², d³/dx³ and d/dx' of the box-limited GP mean at (x, v) into ``out[:5]``.

    ``xs`` sorted positions, ``vs`` velocities, ``coef`` sigma_S² beta of the training points.
    """
    lo = np.searchsorted(xs, x - hx)
    hi = np.searchsorted(xs, x + hx, side="right")
    m0 = 0.0
    m1 = 0.0
    m2 = 0.0
    m3 = 0.0
    mv = 0.0
    for i in range(lo, hi):
        dv = v - vs[i]
        if dv > hv or dv < -hv:
            continue
        t = (x - xs[i]) * inv_l1
        s = dv * inv_l2
        w = coef[i] * math.exp(-0.5 * (t * t + s * s))
        m0 += w
        m1 += w * t
        m2 += w * (t * t - 1.0)
        m3 += w * (t * t * t - 3.0 * t)
        mv += w * s
    out[0] = m0
    out[1] = -m1 * inv_l1
    out[2] = m2 * inv_l1 * inv_l1
    out[3] = -m3 * inv_l1 * inv_l1 * inv_l1
    out[4] = -mv * inv_l2


@njit(cache=True)
def box_eval_many(
    Xq: np.ndarray,
    xs: np.ndarray,
    vs: np.ndarray,
    coef: np.ndarray,
    inv_l1: float,
    inv_l2: float,
    hx: float,
    hv: float,
) -> np.ndarray:
    """:func:`box_eval` for each row (x, v) of ``Xq``; (n, 5)."""
    n = Xq.shape[0]
    out = np.empty((n, 5))
    for k in range(n):
        box_eval(Xq[k, 0], Xq[k, 1], xs, vs, coef, inv_l1, inv_l2, hx, hv, out[k])
    return out
