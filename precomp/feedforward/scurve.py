"""Jerk-limited S-curve references (the industrial point-to-point profile of the second paper, §V-D).

A rest-to-rest move of distance ``D`` under |v| ≤ v_max, |a| ≤ a_max, |j| ≤ j_max in minimum time: up to
seven segments of constant jerk (+j, 0, −j, 0, −j, 0, +j). The profile is piecewise polynomial, so
position, velocity, acceleration and jerk are exact at any time (the inverse feedforward uses all four).
Units: m, s, m/s, m/s², m/s³.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from precomp.errors import PrecompError
from precomp.trajectory import Trajectory

#: the paper's S-curve limits (§V-D): 0.2 m/s, 2 m/s², 10 m/s³
DEFAULT_LIMITS = (0.2, 2.0, 10.0)


@dataclass(frozen=True)
class SCurve:
    """A time-optimal rest-to-rest jerk-limited move from ``start_m`` to ``end_m``.

    ``segments`` holds the seven (duration_s, jerk_m_s3) pairs; zero-length segments are kept so the
    layout is always +j, 0, −j, cruise, −j, 0, +j (signed by the direction of the move).
    """

    start_m: float
    end_m: float
    v_max: float
    a_max: float
    j_max: float
    segments: tuple[tuple[float, float], ...] = field(repr=False)

    @property
    def duration_s(self) -> float:
        """Duration of the move in s."""
        return float(sum(d for d, _ in self.segments))

    @property
    def peak_velocity_m_s(self) -> float:
        """The highest |velocity| reached, m/s."""
        return float(abs(self._knots()[1][3, 1]))

    def _knots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Segment start times (8,), states (8 × [p, v, a]) at the starts, jerks (7,)."""
        times = np.zeros(8)
        states = np.zeros((8, 3))
        jerks = np.array([jk for _, jk in self.segments])
        states[0] = (self.start_m, 0.0, 0.0)
        for i, (d, jk) in enumerate(self.segments):
            p, v, a = states[i]
            states[i + 1] = (
                p + v * d + a * d**2 / 2 + jk * d**3 / 6,
                v + a * d + jk * d**2 / 2,
                a + jk * d,
            )
            times[i + 1] = times[i] + d
        return times, states, jerks

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration, jerk at times ``t_s`` (s from the move's start).

        Before the start the move rests at ``start_m``, after its end at ``end_m``.
        """
        t = np.asarray(t_s, dtype=float)
        times, states, jerks = self._knots()
        k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, 6)
        tau = np.clip(t - times[k], 0.0, None)
        inside = (t >= 0) & (t <= times[-1])
        tau = np.where(t > times[-1], times[k + 1] - times[k], tau)
        p0, v0, a0 = states[k, 0], states[k, 1], states[k, 2]
        jk = jerks[k]
        p = p0 + v0 * tau + a0 * tau**2 / 2 + jk * tau**3 / 6
        v = v0 + a0 * tau + jk * tau**2 / 2
        a = a0 + jk * tau
        j = np.where(inside, jk, 0.0)
        p = np.where(t < 0, self.start_m, np.where(t > times[-1], self.end_m, p))
        v = np.where(inside, v, 0.0)
        a = np.where(inside, a, 0.0)
        return p, v, a, j

    def trajectory(self, rate_hz: float = 1000.0, dwell_s: float = 0.1, axis: str = "x") -> Trajectory:
        """The move sampled at ``rate_hz`` with ``dwell_s`` of rest before and after (one axis)."""
        n = int(math.ceil((self.duration_s + 2 * dwell_s) * rate_hz)) + 1
        t = np.arange(n) / rate_hz - dwell_s
        p, *_ = self.sample(t)
        meta = {
            "method": "scurve",
            "scurve": {
                "start_m": self.start_m,
                "end_m": self.end_m,
                "v_max": self.v_max,
                "a_max": self.a_max,
                "j_max": self.j_max,
                "dwell_s": dwell_s,
            },
        }
        return Trajectory(p, rate_hz, 0.0, (axis,), meta)


def _accel_phase(v: float, a_max: float, j_max: float) -> tuple[float, float, float]:
    """(jerk time, constant-acceleration time, distance) to go from rest to velocity ``v``."""
    if v * j_max >= a_max**2:
        tj = a_max / j_max
        ta = v / a_max - tj
    else:
        tj = math.sqrt(v / j_max)
        ta = 0.0
    return tj, ta, v * (2 * tj + ta) / 2


def scurve(
    start_m: float,
    end_m: float,
    v_max: float = DEFAULT_LIMITS[0],
    a_max: float = DEFAULT_LIMITS[1],
    j_max: float = DEFAULT_LIMITS[2],
) -> SCurve:
    """The time-optimal jerk-limited rest-to-rest move (limits in m/s, m/s², m/s³)."""
    for name, value in (("velocity", v_max), ("acceleration", a_max), ("jerk", j_max)):
        if not (value > 0 and math.isfinite(value)):
            raise PrecompError(f"S-curve: {name} limit must be positive, got {value}")
    distance = abs(end_m - start_m)
    sign = 1.0 if end_m >= start_m else -1.0
    if distance == 0:
        return SCurve(start_m, end_m, v_max, a_max, j_max, tuple((0.0, 0.0) for _ in range(7)))
    tj, ta, d_acc = _accel_phase(v_max, a_max, j_max)
    if 2 * d_acc <= distance:
        tv = (distance - 2 * d_acc) / v_max
    else:  # the cruise velocity is not reached: bisect the peak velocity (distance is monotonic in it)
        lo, hi = 0.0, v_max
        for _ in range(200):
            mid = (lo + hi) / 2
            if 2 * _accel_phase(mid, a_max, j_max)[2] < distance:
                lo = mid
            else:
                hi = mid
        tj, ta, _ = _accel_phase((lo + hi) / 2, a_max, j_max)
        tv = 0.0
    j = sign * j_max
    segments = ((tj, j), (ta, 0.0), (tj, -j), (tv, 0.0), (tj, -j), (ta, 0.0), (tj, j))
    return SCurve(float(start_m), float(end_m), v_max, a_max, j_max, segments)
