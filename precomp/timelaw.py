"""Kinematic time laws along a sampled path, and resampling a stage-1 time law onto a uniform time grid.

A *time law* assigns to N path points Ξ_k (equally spaced in arc length s_k) the times t_k at which
the output should pass them; the steps Δτ_k = t_{k+1} - t_k are what stage 1 optimizes. This module
gives (a) the fastest time law a point mass could follow under component-wise limits
|v_i| ≤ v_max_i and |a_i| ≤ a_max_i, starting and ending at rest, used as stage 1's initial guess;
(b) the discrete velocity/acceleration operators stage 1 constrains, so the guess is checked with
exactly the same formulas; (c) ``resample``: the arc-length progress s(t) at a fixed rate (400 Hz)
along a stage-1 result, from which stage 2 builds its target Ξ̄_i = Ξ(s(t_i)).

Discrete kinematics (shared with stage 1): the chord velocity v_k = (Ξ_{k+1} - Ξ_k)/Δτ_k belongs to
the middle of interval k; the acceleration at point k is (v_k - v_{k-1}) / ((Δτ_{k-1} + Δτ_k)/2), with
a virtual velocity 0 at t_0 and t_{N-1} (rest at both ends), i.e. a_0 = v_0 / (Δτ_0/2). For a motion
of constant tangential acceleration these formulas are exact.

Component-wise caveat: the limits are per axis (the paper's eq. 8i–j), not on the norm, so along a
diagonal the path speed may reach √2·v_max. The forward–backward pass below is exact for the
component-wise limits at the points (it intersects, per point, the intervals of tangential
acceleration s̈ allowed by each axis given the centripetal part ṡ²κ), but it assumes a constant s̈ per
interval; a last loop checks the discrete formulas above and slows down where they are exceeded.
All values SI (m, s, m/s, m/s²).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp.errors import PrecompError
from precomp.trajectory import DEFAULT_RATE_HZ

if TYPE_CHECKING:
    from precomp.geometry import Contour


@dataclass(frozen=True)
class TimeLaw:
    """Times at which the path points are reached.

    ``s`` (N,) arc length of the points in m; ``t`` (N,) times in s (t_0 = 0); ``dtau`` (N-1,) steps in s;
    ``speed`` (N,) path speed at the points in m/s (0 at both ends).
    """

    s: np.ndarray
    t: np.ndarray
    dtau: np.ndarray
    speed: np.ndarray

    @property
    def total_s(self) -> float:
        """Duration in s."""
        return float(self.t[-1])


def _per_axis(value: Any, name: str) -> np.ndarray:
    """A positive limit broadcast to the two axes."""
    arr = np.broadcast_to(np.asarray(value, dtype=float), (2,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise PrecompError(f"time law: {name} must be positive and finite, got {value}")
    return arr


def discrete_kinematics(xy: np.ndarray, dtau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chord velocities (N-1, 2) in m/s and point accelerations (N, 2) in m/s² of points ``xy`` (N, 2)
    passed with steps ``dtau`` (N-1,) s, at rest before the first and after the last point."""
    xy = np.asarray(xy, dtype=float)
    dtau = np.asarray(dtau, dtype=float)
    v = np.diff(xy, axis=0) / dtau[:, None]
    zero = np.zeros((1, 2))
    v_ext = np.vstack([zero, v, zero])
    half = np.concatenate([[0.0], dtau, [0.0]])
    span = 0.5 * (half[:-1] + half[1:])  # (N,): time between the neighbouring chord midpoints
    a = np.diff(v_ext, axis=0) / span[:, None]
    return v, a


def _node_geometry(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Chord lengths (N-1,), unit tangents (N, 2), unit normals (N, 2) and signed discrete curvature (N,) 1/m.

    The curvature at a point is the turning angle between its chords over their mean length, so a
    sharp corner of the sampled polyline gets a large but finite curvature (as stage 1 sees it).
    """
    d = np.diff(xy, axis=0)
    ell = np.hypot(d[:, 0], d[:, 1])
    if np.any(ell <= 0):
        raise PrecompError("time law: two consecutive path points coincide")
    u = d / ell[:, None]
    tan = np.vstack([u[:1], u[:-1] + u[1:], u[-1:]])
    norm = np.hypot(tan[:, 0], tan[:, 1])
    # a reversal (u_k = -u_{k-1}) leaves no mean direction; keep the incoming one
    rev = norm < 1e-12
    tan[rev] = np.vstack([u[:1], u])[rev]
    tan /= np.hypot(tan[:, 0], tan[:, 1])[:, None]
    nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
    turn = np.zeros(len(xy))
    cross = u[:-1, 0] * u[1:, 1] - u[:-1, 1] * u[1:, 0]
    dot = np.sum(u[:-1] * u[1:], axis=1)
    turn[1:-1] = np.arctan2(cross, dot)
    kappa = np.zeros(len(xy))
    kappa[1:-1] = turn[1:-1] / (0.5 * (ell[:-1] + ell[1:]))
    return ell, tan, nrm, kappa


def _sdd_interval(u: np.ndarray, tan: np.ndarray, cn: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Allowed tangential acceleration [lo, hi] (m/s²) at squared speed ``u`` (m²/s²) per point.

    ``cn`` (N, 2) is κ·n (centripetal direction times curvature). lo > hi means no s̈ is allowed.
    """
    lo = np.full(u.shape, -np.inf)
    hi = np.full(u.shape, np.inf)
    for i in range(2):
        c = u * cn[:, i]
        t = tan[:, i]
        moving = np.abs(t) > 1e-12
        b1 = np.where(moving, (-a[i] - c) / np.where(moving, t, 1.0), -np.inf)
        b2 = np.where(moving, (a[i] - c) / np.where(moving, t, 1.0), np.inf)
        lo = np.maximum(lo, np.where(moving, np.minimum(b1, b2), np.where(np.abs(c) <= a[i], -np.inf, np.inf)))
        hi = np.minimum(hi, np.where(moving, np.maximum(b1, b2), np.where(np.abs(c) <= a[i], np.inf, -np.inf)))
    return lo, hi


def _speed_caps(tan: np.ndarray, cn: np.ndarray, a: np.ndarray, vmax: np.ndarray) -> np.ndarray:
    """Largest squared speed per point (m²/s²) for which some s̈ is allowed and |v_i| ≤ v_max_i."""
    with np.errstate(divide="ignore", over="ignore"):
        uv = np.min(np.where(np.abs(tan) > 1e-12, (vmax / np.maximum(np.abs(tan), 1e-300)) ** 2, np.inf), axis=1)
    # the feasible set {u : lo(u) <= hi(u)} is an interval [0, u*] (hi - lo is concave in u): bisect
    lo_u = np.zeros(len(tan))
    hi_u = uv.copy()
    ok = _sdd_interval(hi_u, tan, cn, a)
    done = ok[0] <= ok[1]
    hi_u = np.where(np.isfinite(hi_u), hi_u, 1e6)
    for _ in range(80):
        mid = 0.5 * (lo_u + hi_u)
        lo_m, hi_m = _sdd_interval(mid, tan, cn, a)
        good = lo_m <= hi_m
        lo_u = np.where(good, mid, lo_u)
        hi_u = np.where(good, hi_u, mid)
    return np.where(done, uv, lo_u)


def _sdd_scalar(u: float, tan: list[float], cn: list[float], a: list[float]) -> tuple[float, float]:
    """:func:`_sdd_interval` for one point (plain floats: it runs inside the sequential passes)."""
    lo, hi = -math.inf, math.inf
    for i in range(2):
        c = u * cn[i]
        t = tan[i]
        if abs(t) > 1e-12:
            b1, b2 = (-a[i] - c) / t, (a[i] - c) / t
            lo, hi = max(lo, min(b1, b2)), min(hi, max(b1, b2))
        elif abs(c) > a[i]:
            return math.inf, -math.inf
    return lo, hi


def _forward_backward(ell: np.ndarray, tan: np.ndarray, cn: np.ndarray, a: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """Squared path speeds (N,) under the caps, at rest at both ends, constant s̈ per interval."""
    n = len(cap)
    u = [float(c) for c in cap]
    u[0] = u[-1] = 0.0
    a_f = [float(a[0]), float(a[1])]
    ell_f = [float(x) for x in ell]
    tan_f, cn_f = tan.tolist(), cn.tolist()  # plain floats: indexing numpy rows per point cost most of the time
    for k in range(n - 2, -1, -1):  # backward: be able to brake for everything ahead
        lo, _ = _sdd_scalar(u[k + 1], tan_f[k + 1], cn_f[k + 1], a_f)
        u[k] = min(u[k], u[k + 1] - 2.0 * ell_f[k] * min(lo, 0.0))
    for k in range(n - 1):  # forward: accelerate as hard as allowed, never above the backward profile
        _, hi = _sdd_scalar(u[k], tan_f[k], cn_f[k], a_f)
        u[k + 1] = min(u[k + 1], u[k] + 2.0 * ell_f[k] * max(hi, 0.0))
    return np.maximum(np.array(u), 0.0)


def kinematic_time_law(
    s: np.ndarray,
    xy: np.ndarray,
    a_max: Any,
    v_max: Any,
    margin: float = 0.02,
    max_repairs: int = 60,
) -> TimeLaw:
    """The fastest time law through the points ``xy`` (N, 2) m at arc lengths ``s`` (N,) m.

    Component-wise limits ``a_max`` (m/s²) and ``v_max`` (m/s), scalars or per axis; rest at both ends.
    The point-mass law is planned with limits reduced by ``margin`` and then repaired (slowed down
    where needed) until :func:`discrete_kinematics` is within the full limits.
    """
    s = np.asarray(s, dtype=float)
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 3 or s.shape != (xy.shape[0],):
        raise PrecompError(f"time law: need N >= 3 points (N, 2) and N arc lengths, got {xy.shape} and {s.shape}")
    a = _per_axis(a_max, "a_max")
    vmax = _per_axis(v_max, "v_max")
    ell, tan, nrm, kappa = _node_geometry(xy)
    cn = kappa[:, None] * nrm
    a_plan = a * (1.0 - margin)
    cap = _speed_caps(tan, cn, a_plan, vmax * (1.0 - margin))
    for _ in range(max_repairs):
        u = _forward_backward(ell, tan, cn, a_plan, cap)
        speed = np.sqrt(u)
        # never two consecutive zero speeds (a point where u* = 0: a reversal); crawl through it instead
        floor = 1e-6 * float(np.max(speed)) if np.max(speed) > 0 else 1e-6
        speed[1:-1] = np.maximum(speed[1:-1], floor)
        dtau = 2.0 * ell / (speed[:-1] + speed[1:])
        v, acc = discrete_kinematics(xy, dtau)
        over_a = np.max(np.abs(acc) / a, axis=1)
        over_v = np.max(np.abs(v) / vmax, axis=1)
        bad_nodes = over_a > 1.0
        bad_chords = over_v > 1.0
        if not bad_nodes.any() and not bad_chords.any():
            break
        # slow down at the offending points (and the ends of offending chords), then plan again
        factor = np.ones(len(cap))
        factor[bad_nodes] = np.minimum(factor[bad_nodes], 0.9 / over_a[bad_nodes])
        idx = np.nonzero(bad_chords)[0]
        for j in (idx, idx + 1):
            factor[j] = np.minimum(factor[j], (0.95 / over_v[idx]) ** 2)
        grow = np.minimum(np.minimum(factor, np.roll(factor, 1)), np.roll(factor, -1))
        cap = np.minimum(cap, np.where(grow < 1.0, u * grow, cap))
    else:
        raise PrecompError("time law: could not meet the discrete velocity/acceleration limits (path too irregular?)")
    t = np.concatenate([[0.0], np.cumsum(dtau)])
    return TimeLaw(s=s, t=t, dtau=dtau, speed=speed * np.r_[0.0, np.ones(len(speed) - 2), 0.0])


def resample(
    stage1_result: Any, contour: Contour | None = None, rate_hz: float = DEFAULT_RATE_HZ
) -> tuple[np.ndarray, np.ndarray]:
    """Arc-length progress at a fixed rate along stage 1's time law.

    Returns ``t`` (M,) s with t_i = i / rate_hz for i = 0..ceil(T·rate_hz), and ``s`` (M,) m, the arc
    length reached at t_i (linear in time between stage 1's points, held at the end after T). Stage 2
    builds its target as Ξ̄_i = contour.at(s_i). With ``contour`` given, its length must match.
    """
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise PrecompError(f"resample: rate must be positive, got {rate_hz} Hz")
    t_k = np.asarray(stage1_result.t, dtype=float)
    s_k = np.asarray(stage1_result.s, dtype=float)
    if contour is not None and abs(float(contour.length) - float(s_k[-1])) > 1e-9 + 1e-6 * float(contour.length):
        raise PrecompError(
            f"resample: stage 1 covers {s_k[-1] * 1e3:.6g} mm but the contour is {contour.length * 1e3:.6g} mm long"
        )
    total = float(t_k[-1])
    m = math.ceil(total * rate_hz - 1e-9) + 1
    t = np.arange(m) / rate_hz
    s = np.interp(t, t_k, s_k)
    return t, s
