"""Inversion-based velocity feedforward for the feed drive (the second paper, §III-D, §IV-B, §V-C).

The signal goes to the drive's external velocity-feedforward input (m/s); the P position loop stays as is:
u = u_ff,r − u_ff,d + K_pos (x_d − x_l), eq. (8).

- baseline: the drive's own industrial velocity + acceleration feedforward (``None``: nothing external);
- exact inverse (eq. 9–12): u_ff,r = x⃛/ω₀² + 2D₀ ẍ/ω₀ + ẋ, and the same inverse applied to the GP
  prediction of Φ_NL(x_d, ẋ_d) with its time derivatives of eq. (12) (ẍ ≈ 0: Φ̇ = Φ_x ẋ, Φ̈ = Φ_xx ẋ²,
  Φ⃛ = Φ_xxx ẋ³);
- robust modified inverse (eq. 17): the same with the synthesised (ω_0,i, D_0,i) per channel, the tracking
  lag left out (the S-curve is band-limited, §V-C) and the disturbance part low-passed by F_c,d forward and
  backward (zero phase, needs the reference's preview, which a CNC look-ahead has).
Units: m, s, m/s.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from precomp.errors import PrecompError
from precomp.feedforward.robust import InverseGains
from precomp.trajectory import Trajectory

#: derivative orders (in x, in ẋ) the inverse asks the GP for: Φ, Φ_x, Φ_xx, Φ_xxx
ORDERS = ((0, 0), (1, 0), (2, 0), (3, 0))


class DisturbanceModel(Protocol):
    """What the inverse needs of the GP of Φ_NL(x, ẋ) (m), as :class:`precomp.feedforward.gp.PhiGP` has it."""

    def derivatives(self, Xq: np.ndarray, orders: tuple[tuple[int, int], ...]) -> np.ndarray:
        """(N, len(orders)): ∂^(a+b)Φ/∂x^a ∂ẋ^b at inputs Xq = (x m, ẋ m/s)."""
        ...


def reference_derivatives(reference: Trajectory, axis: int = 0) -> tuple[np.ndarray, ...]:
    """Position, velocity, acceleration, jerk of a sampled reference by central differences (at rest outside).

    Prefer the exact derivatives when the reference is an S-curve (:meth:`SCurve.sample`).
    """
    x = reference.r[:, axis]
    dt = reference.dt_s
    pad = np.concatenate([[x[0]] * 3, x, [x[-1]] * 3])
    v = np.gradient(pad, dt)
    a = np.gradient(v, dt)
    j = np.gradient(a, dt)
    return x, v[3:-3], a[3:-3], j[3:-3]


def inverse_pt2_integrator(v: np.ndarray, a: np.ndarray, j: np.ndarray, gains: InverseGains) -> np.ndarray:
    """G_0⁻¹ applied to a signal given by its first three derivatives: j/ω² + 2D a/ω + v (eq. 10)."""
    w = gains.omega0
    return j / w**2 + 2 * gains.damping * a / w + v


def disturbance_derivatives(
    model: DisturbanceModel, x: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Φ_NL and its time derivatives along (x_d, ẋ_d) by eq. (12) (ẍ_d ≈ 0), m, m/s, m/s², m/s³."""
    d = np.asarray(model.derivatives(np.column_stack([x, v]), orders=ORDERS), dtype=float)
    if d.shape != (x.size, 4):
        raise PrecompError(f"disturbance model returned shape {d.shape}, expected ({x.size}, 4)")
    phi, dx, dxx, dxxx = d.T
    return phi, dx * v, dxx * v**2, dxxx * v**3


def lag3_forward_backward(u: np.ndarray, tc_s: float, rate_hz: float) -> np.ndarray:
    """F_c = 1/(T_c s + 1)³ applied forward then backward (zero phase), each pass three exact first-order lags.

    The signal is taken to rest beyond both ends (padded with its end values for 10 T_c).
    """
    if tc_s <= 0:
        return np.asarray(u, dtype=float).copy()
    from scipy.signal import sosfiltfilt

    alpha = math.exp(-1.0 / (rate_hz * tc_s))  # step-invariant discretisation of 1/(T_c s + 1)
    sos = np.tile([1 - alpha, 0.0, 0.0, 1.0, -alpha, 0.0], (3, 1))
    pad = int(min(max(10 * tc_s * rate_hz, 3), 10 * len(u)))
    ext = np.concatenate([np.full(pad, u[0]), u, np.full(pad, u[-1])])
    return sosfiltfilt(sos, ext, padtype=None)[pad:-pad]


def lag3_forward(u: np.ndarray, tc_s: float, rate_hz: float) -> np.ndarray:
    """F_c applied causally (forward only)."""
    if tc_s <= 0:
        return np.asarray(u, dtype=float).copy()
    from scipy.signal import sosfilt, sosfilt_zi

    alpha = math.exp(-1.0 / (rate_hz * tc_s))
    sos = np.tile([1 - alpha, 0.0, 0.0, 1.0, -alpha, 0.0], (3, 1))
    zi = sosfilt_zi(sos) * u[0]
    return sosfilt(sos, u, zi=zi)[0]


def feedforward(
    reference: Trajectory,
    track: InverseGains,
    dist: InverseGains | None = None,
    model: DisturbanceModel | None = None,
    derivatives: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    tracking_lag: bool = False,
    forward_backward: bool = True,
) -> np.ndarray:
    """The velocity feedforward u_ff = K_ff,r x_d − K_ff,d Φ_NL (m/s) on the reference's grid.

    ``derivatives``: exact (x, ẋ, ẍ, x⃛) of the reference (else central differences). ``model`` None leaves
    out the disturbance part. ``tracking_lag``: apply F_c,r to the tracking part (the paper leaves it out);
    ``forward_backward``: the disturbance lag zero-phase (§V-C) or causal.
    """
    x, v, a, j = derivatives if derivatives is not None else reference_derivatives(reference)
    rate = reference.rate_hz
    lag = lag3_forward_backward if forward_backward else lag3_forward
    u = inverse_pt2_integrator(v, a, j, track)
    if tracking_lag:
        u = lag(u, track.tc_s, rate)
    if model is not None:
        dist = dist if dist is not None else track
        _, d1, d2, d3 = disturbance_derivatives(model, x, v)
        u_d = inverse_pt2_integrator(d1, d2, d3, dist)
        u = u - lag(u_d, dist.tc_s, rate)
    return u


def exact_gains(omega0: float, damping: float) -> InverseGains:
    """The exact inverse of eq. (9): the identified ω_0, D_0 and no lag."""
    return InverseGains(float(omega0), float(damping), 0.0)
