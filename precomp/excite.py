"""Identification trajectories (the paper's §3.3): random jerk-limited motions and regular shapes.

- :func:`random_trajectory`: waypoints across the workspace, each reached with its own velocity,
  acceleration and jerk limits (time-optimal jerk-limited profiles from ``ruckig``), stopping at
  some waypoints and passing others at speed, so runs mix slow precise moves, fast sweeps and
  sharp changes of acceleration.
- :func:`shapes`: circles, polygons (with corner fillets sized by the speed) and spirals of varied
  size and place, each traversed at a constant path speed reached by a jerk-limited ramp from
  rest, joined by point-to-point moves.

None of the test geometries (the letters u, r, c, h, the airfoil) is made here. Every trajectory
is checked against the machine's limits before it is returned, so the machine's setpoint limiter
never acts on this data. Settings: ``precomp/excite.toml`` (:class:`ExciteSettings`). SI units throughout.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from precomp import _config
from precomp.errors import PrecompError
from precomp.machine.presets import DEFAULT_PRESET, load_preset, preset_limits
from precomp.timelaw import TimeLaw, kinematic_time_law
from precomp.trajectory import DEFAULT_RATE_HZ, Limits, Trajectory, check_limits

CONFIG_PATH = Path(__file__).with_name("excite.toml")
#: angular step of sampled arcs, rad: keeps the polyline's chord error far below the 400 Hz grid's resolution
ARC_STEP_RAD = math.radians(0.2)
SHAPE_KINDS = ("circle", "polygon", "spiral")
SHARP_SHAPE_KINDS = ("polygon", "contour", "rectilinear")

Range = tuple[float, float]


@dataclass(frozen=True)
class PlanSettings:
    """``excite.toml [plan]``: the kinds of run of a data set, their durations (s) and the logs' preview rate (Hz)."""

    random_fraction: float
    timelaw_fraction: float
    run_duration_s: Range
    preview_rate_hz: float


@dataclass(frozen=True)
class RandomSettings:
    """``excite.toml [random]``: the random jerk-limited motions (ranges in SI units, keys documented there)."""

    velocity_m_s: Range
    acceleration_m_s2: Range
    high_acceleration_fraction: float
    high_acceleration_m_s2: Range
    jerk_m_s3: Range
    step_m: Range
    axis_aligned_fraction: float
    pass_through_fraction: float
    dwell_probability: float
    dwell_s: Range


@dataclass(frozen=True)
class ShapeSettings:
    """``excite.toml [shapes]``: circles, polygons, spirals and the sharp shapes (keys documented there)."""

    weights: dict[str, float]
    speed_m_s: Range
    radius_m: Range
    polygon_sides: tuple[int, int]
    laps: tuple[int, int]
    spiral_turns: Range
    spiral_inner_ratio: Range
    curve_acceleration_m_s2: Range
    ramp_acceleration_m_s2: Range
    ramp_jerk_m_s3: Range
    sharp_fraction: float
    sharp_speed_m_s: Range
    sharp_weights: dict[str, float]
    timelaw_acceleration_m_s2: Range
    timelaw_correction_m: Range
    timelaw_correction_s: Range
    timelaw_spacing_m: float
    rectilinear_columns: tuple[int, int]
    contour_vertices: tuple[int, int]
    contour_inner_ratio: float
    contour_sharp_corner_fraction: float
    contour_fillet_m: Range
    transfer_velocity_m_s: Range
    transfer_acceleration_m_s2: Range
    transfer_jerk_m_s3: Range


@dataclass(frozen=True)
class ExciteSettings:
    """All of ``excite.toml``: the workspace margin (m) and the ``[plan]``, ``[random]`` and ``[shapes]`` tables.

    The reference rate is the package's one, :data:`precomp.trajectory.DEFAULT_RATE_HZ`.
    """

    workspace_margin_m: float
    plan: PlanSettings
    random: RandomSettings
    shapes: ShapeSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> ExciteSettings:
        """The settings of ``path`` (default: the package's ``excite.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        fractions = {
            "plan.random_fraction": self.plan.random_fraction,
            "plan.timelaw_fraction": self.plan.timelaw_fraction,
            "plan.random_fraction + plan.timelaw_fraction": self.plan.random_fraction + self.plan.timelaw_fraction,
            "random.high_acceleration_fraction": self.random.high_acceleration_fraction,
            "random.axis_aligned_fraction": self.random.axis_aligned_fraction,
            "random.pass_through_fraction": self.random.pass_through_fraction,
            "random.dwell_probability": self.random.dwell_probability,
            "shapes.sharp_fraction": self.shapes.sharp_fraction,
            "shapes.contour_sharp_corner_fraction": self.shapes.contour_sharp_corner_fraction,
        }
        for name, value in fractions.items():
            if not 0 <= value <= 1:
                raise PrecompError(f"excite.toml: {name} must be in [0, 1], got {value}")
        for table in (self.plan, self.random, self.shapes):
            for name, value in vars(table).items():
                if isinstance(value, tuple) and (len(value) != 2 or not 0 < value[0] <= value[1]):
                    raise PrecompError(f"excite.toml: {name} must be a range [lo, hi] with 0 < lo <= hi, got {value}")
        for name, weights, kinds in (
            ("weights", self.shapes.weights, SHAPE_KINDS),
            ("sharp_weights", self.shapes.sharp_weights, SHARP_SHAPE_KINDS),
        ):
            unknown = sorted(set(weights) - set(kinds))
            if unknown:
                raise PrecompError(f"excite.toml: [shapes] {name}: unknown kind(s) {', '.join(unknown)}")
            if any(w < 0 for w in weights.values()) or not sum(weights.values()) > 0:
                raise PrecompError(f"excite.toml: [shapes] {name} must be >= 0 with a positive sum, got {weights}")
        if self.workspace_margin_m < 0 or not self.plan.preview_rate_hz > 0 or not self.shapes.timelaw_spacing_m > 0:
            raise PrecompError(
                "excite.toml: need workspace_margin_m >= 0, [plan] preview_rate_hz > 0, [shapes] timelaw_spacing_m > 0"
            )

    def with_plan(self, **changes: Any) -> ExciteSettings:
        """A copy with some ``[plan]`` settings changed (validated)."""
        return self._with(plan=_config.replace(self.plan, "excite.toml [plan]", **changes))

    def with_random(self, **changes: Any) -> ExciteSettings:
        """A copy with some ``[random]`` settings changed (validated)."""
        return self._with(random=_config.replace(self.random, "excite.toml [random]", **changes))

    def with_shapes(self, **changes: Any) -> ExciteSettings:
        """A copy with some ``[shapes]`` settings changed (validated)."""
        return self._with(shapes=_config.replace(self.shapes, "excite.toml [shapes]", **changes))

    def _with(self, **tables: Any) -> ExciteSettings:
        settings = _config.replace(self, "excite.toml", **tables)
        settings.validate()
        return settings


@functools.cache
def _default_config() -> ExciteSettings:
    return ExciteSettings.load()


def load_config(path: str | Path | None = None) -> ExciteSettings:
    """The excitation settings of ``precomp/excite.toml`` (read once), or of another TOML file of the same layout."""
    return _default_config() if path is None else ExciteSettings.load(path)


def default_limits() -> Limits:
    """The default machine's limits (from its preset)."""
    return preset_limits(load_preset(DEFAULT_PRESET))


# --------------------------------------------------------------------------- helpers


def log_uniform(rng: np.random.Generator, lo_hi: Sequence[float]) -> float:
    """Log-uniform draw in [lo, hi]."""
    lo, hi = lo_hi
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _box(limits: Limits, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    lo = limits.position_m[:, 0] + margin_m
    hi = limits.position_m[:, 1] - margin_m
    if np.any(hi <= lo):
        raise PrecompError(f"workspace smaller than twice the excitation margin ({margin_m} m)")
    return lo, hi


class _Builder:
    """Appends motion pieces of continuous duration onto a uniform sample grid starting at t = 0."""

    def __init__(self, start: np.ndarray, rate_hz: float) -> None:
        self.rate = rate_hz
        self.t = 0.0  # end time of the motion so far, s (not necessarily on the grid)
        self.next_k = 0  # next grid sample to fill
        self.p = np.array(start, dtype=float)
        self.parts: list[np.ndarray] = []

    def taus(self, duration_s: float) -> np.ndarray:
        """Local times (s) of the grid samples that a piece of ``duration_s`` appended now covers."""
        last = math.floor((self.t + duration_s) * self.rate + 1e-9)
        ks = np.arange(self.next_k, last + 1)
        return np.clip(ks / self.rate - self.t, 0.0, duration_s)

    def append(self, duration_s: float, positions: np.ndarray, end: np.ndarray) -> None:
        """Append a piece: its positions at :meth:`taus` (``duration_s``) and its end point."""
        positions = np.asarray(positions, dtype=float).reshape(-1, self.p.size)
        if positions.shape[0]:
            self.parts.append(positions)
            self.next_k += positions.shape[0]
        self.t += duration_s
        self.p = np.array(end, dtype=float)

    def add(self, duration_s: float, position_at: Callable[[np.ndarray], np.ndarray], end: np.ndarray) -> None:
        """A piece of ``duration_s`` whose positions at local times τ are ``position_at(τ)``; it ends at ``end``."""
        tau = self.taus(duration_s)
        self.append(duration_s, position_at(tau) if tau.size else np.empty((0, self.p.size)), end)

    def recent(self, k: int) -> np.ndarray:
        """The last ``k`` samples so far (fewer at the start), oldest first."""
        tail: list[np.ndarray] = []
        n = 0
        for part in reversed(self.parts):
            if n >= k:
                break
            tail.insert(0, part[-(k - n) :])
            n += len(tail[0])
        return np.vstack(tail) if tail else np.empty((0, self.p.size))

    def hold(self, duration_s: float) -> None:
        """Stay at rest for ``duration_s``."""
        p = self.p.copy()
        self.add(duration_s, lambda tau: np.broadcast_to(p, (tau.size, p.size)), p)

    def trajectory(self, meta: dict[str, Any]) -> Trajectory:
        """The samples so far plus one final sample at the (resting) end point."""
        r = np.vstack([*self.parts, self.p[None, :]])
        return Trajectory(r, rate_hz=self.rate, meta=meta)


def _ruckig(
    p0: np.ndarray,
    v0: np.ndarray,
    p1: np.ndarray,
    v1: np.ndarray,
    vmax: float,
    amax: float,
    jmax: float,
    synchronized: bool = True,
) -> Any:
    """A time-optimal jerk-limited profile (``ruckig.Trajectory``) from (p0, v0, a=0) to (p1, v1, a=0)."""
    import ruckig

    n = len(p0)
    inp = ruckig.InputParameter(n)
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p0), list(v0), [0.0] * n
    inp.target_position, inp.target_velocity, inp.target_acceleration = list(p1), list(v1), [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [vmax] * n, [amax] * n, [jmax] * n
    if not synchronized:
        inp.synchronization = ruckig.Synchronization.No
    traj = ruckig.Trajectory(n)
    result = ruckig.Ruckig(n).calculate(inp, traj)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise RuntimeError(f"ruckig failed ({result}) from {p0}, {v0} to {p1}, {v1}")
    return traj


def _sample(traj: Any) -> Callable[[np.ndarray], np.ndarray]:
    """A vectorised position sampler of a ruckig trajectory."""

    def at(tau: np.ndarray) -> np.ndarray:
        return np.array([traj.at_time(float(t))[0] for t in tau]).reshape(len(tau), -1)

    return at


def _stop_distance(v: float, a: float, j: float) -> float:
    """Distance to stop from speed ``v`` at zero acceleration with limits a, j (m)."""
    v = abs(v)
    if v * j < a * a:  # never reaches a: triangular acceleration pulse
        return v * math.sqrt(v / j)
    return v * v / (2 * a) + v * a / (2 * j)


# --------------------------------------------------------------------------- random motions


def random_trajectory(
    rng: np.random.Generator,
    duration_s: float,
    limits: Limits | None = None,
    config: ExciteSettings | None = None,
) -> Trajectory:
    """Random jerk-limited motion across the workspace for about ``duration_s`` (s), starting and ending at rest.

    Segment limits (velocity, acceleration, jerk) are drawn from ``config.random`` and capped
    at 90 % of ``limits`` (default: the default machine's). Deterministic for the state of ``rng``.
    """
    cfg = config if config is not None else load_config()
    lim = limits or default_limits()
    rc = cfg.random
    lo, hi = _box(lim, cfg.workspace_margin_m)
    vcap, acap = 0.9 * float(lim.velocity_m_s.min()), 0.9 * float(lim.acceleration_m_s2.min())
    b = _Builder(rng.uniform(lo, hi), DEFAULT_RATE_HZ)
    v = np.zeros(len(lo))
    n_seg = 0
    nxt = _segment_limits(rng, rc, vcap, acap)
    while b.t < duration_s or np.any(v != 0):
        # The next segment's limits are drawn now: a pass-through velocity must be one that the
        # next segment can carry (|v| <= its vmax) and stop from before the workspace's edge.
        (vmax, amax, jmax), nxt = nxt, _segment_limits(rng, rc, vcap, acap)
        target = _next_waypoint(rng, b.p, lo, hi, rc)
        # keep a slow segment over a long distance from running far past the requested duration
        vmax = max(vmax, min(vcap, float(np.max(np.abs(target - b.p))) / max(duration_s - b.t, 1.0)))
        last = b.t >= duration_s
        stop = last or rng.random() >= rc.pass_through_fraction
        v1 = np.zeros_like(v) if stop else _safe_velocity(rng, target, lo, hi, min(vmax, nxt[0]), nxt[1], nxt[2])
        # ruckig's position_extrema was seen wrong for synchronised profiles: check the samples themselves.
        for v_end, sync in ((v1, True), (np.zeros_like(v), True), (np.zeros_like(v), False)):
            traj = _ruckig(b.p, v, target, v_end, vmax, amax, jmax, synchronized=sync)
            tau = b.taus(traj.duration)
            pos = _sample(traj)(tau)
            if tau.size == 0 or (np.all(pos >= lo) and np.all(pos <= hi)):
                break
        v1 = v_end
        b.append(traj.duration, pos, target)
        v = v1
        n_seg += 1
        if not np.any(v) and rng.random() < rc.dwell_probability:
            b.hold(float(rng.uniform(*rc.dwell_s)))
    out = b.trajectory({"excitation": "random", "segments": n_seg, "duration_s": b.t})
    _verify(out, lim)
    return out


def _segment_limits(
    rng: np.random.Generator, rc: RandomSettings, vcap: float, acap: float
) -> tuple[float, float, float]:
    """Velocity (m/s), acceleration (m/s²) and jerk (m/s³) limits of one random segment."""
    vmax = min(log_uniform(rng, rc.velocity_m_s), vcap)
    high = rng.random() < rc.high_acceleration_fraction
    amax = min(log_uniform(rng, rc.high_acceleration_m_s2 if high else rc.acceleration_m_s2), acap)
    return vmax, amax, log_uniform(rng, rc.jerk_m_s3)


def _next_waypoint(
    rng: np.random.Generator, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, rc: RandomSettings
) -> np.ndarray:
    """A waypoint a random distance away in a random (sometimes axis-parallel) direction, inside [lo, hi]."""
    for _ in range(20):
        d = log_uniform(rng, rc.step_m)
        if rng.random() < rc.axis_aligned_fraction:
            direction = np.zeros(len(p))
            direction[rng.integers(len(p))] = rng.choice([-1.0, 1.0])
        else:
            phi = rng.uniform(0, 2 * math.pi)
            direction = np.array([math.cos(phi), math.sin(phi)])
        target = p + d * direction
        if np.all(target >= lo) and np.all(target <= hi):
            return target
    return rng.uniform(lo, hi)


def _safe_velocity(
    rng: np.random.Generator, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, vmax: float, amax: float, jmax: float
) -> np.ndarray:
    """A random pass-through velocity at ``p`` from which each axis can stop before the box's edge."""
    v = rng.uniform(-vmax, vmax, size=len(p))
    for i in range(len(p)):
        room = (hi[i] - p[i]) if v[i] > 0 else (p[i] - lo[i])
        while v[i] != 0 and 1.2 * _stop_distance(v[i], amax, jmax) > room:
            v[i] = 0.0 if abs(v[i]) < 1e-6 else 0.7 * v[i]
    return v


def _verify(traj: Trajectory, limits: Limits, position_only: bool = False) -> None:
    """Excitation must stay within the machine's limits; ``position_only`` lets the setpoint limiter act.

    Sharp constant-speed polygons (like the paper's baselines of parts) need the limiter at their
    corners and starts; models must see that behaviour to predict baselines. Everything else stays
    strictly within all limits.
    """
    found = [v for v in check_limits(traj, limits) if v.kind == "position" or not position_only]
    if found:
        raise RuntimeError(f"excitation broke a limit (a bug): {found[0].describe()}")


# --------------------------------------------------------------------------- regular shapes


def shapes(
    rng: np.random.Generator,
    duration_s: float,
    limits: Limits | None = None,
    config: ExciteSettings | None = None,
    timelaw: bool = False,
) -> Trajectory:
    """Circles, polygons and spirals for about ``duration_s`` (s), each at its own constant path speed.

    Each shape starts and ends at rest (jerk-limited ramps along the path); shapes are joined by
    point-to-point moves. ``meta["shapes"]`` lists each shape's kind, centre, radius and speed.
    ``timelaw``: every shape is instead a sharp one (polygon, contour or rectilinear) traced on its fastest
    time law with a small random correction, like an optimised reference (see :func:`timelaw_shapes`).
    """
    cfg = config if config is not None else load_config()
    lim = limits or default_limits()
    sc = cfg.shapes
    lo, hi = _box(lim, cfg.workspace_margin_m)
    vcap, acap = 0.9 * float(lim.velocity_m_s.min()), 0.9 * float(lim.acceleration_m_s2.min())
    b = _Builder(rng.uniform(lo, hi), DEFAULT_RATE_HZ)
    kinds = list(sc.weights)
    weights = np.array([sc.weights[k] for k in kinds], dtype=float)
    drawn: list[dict[str, Any]] = []
    while b.t < duration_s:
        # A slow, long shape could run far past the requested duration: draw again (a few times) if so.
        remaining = max(duration_s - b.t, 2.0)
        best = None
        for _ in range(20):
            kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
            path, speed, info = _draw_shape(rng, kind, lo, hi, sc, vcap, acap / 2)
            t_est = float(np.sum(np.hypot(*np.diff(path, axis=0).T))) / speed
            if best is None or t_est < best[0]:
                best = (t_est, path, speed, info)
            if t_est <= 1.5 * remaining:
                break
        _, path, speed, info = best
        sharp = timelaw or bool(rng.random() < sc.sharp_fraction)
        if sharp:
            # the paper's baseline on a part: constant speed, starting with a velocity step
            speed = min(log_uniform(rng, sc.sharp_speed_m_s), vcap)
            names = list(sc.sharp_weights)
            w = np.array([sc.sharp_weights[k] for k in names], dtype=float)
            sharp_kind = names[int(rng.choice(len(names), p=w / w.sum()))]
            centre = np.asarray(info["centre_m"])
            if sharp_kind == "contour":
                path = random_contour(rng, centre, info["radius_m"], sc)
            elif sharp_kind == "rectilinear":
                path = rectilinear_contour(rng, centre, info["radius_m"], sc)
            elif sharp_kind == "polygon":
                path = _polygon(*_sharp_polygon_args(rng, path, info))
                info["fillet_m"] = 0.0
            else:
                raise PrecompError(
                    f"excite.toml: unknown sharp shape kind {sharp_kind!r} (polygon, contour, rectilinear)"
                )
            info.update(kind=f"sharp_{sharp_kind}", speed_m_s=round(speed, 6))
        if np.any(path[0] != b.p):
            move = _ruckig(
                b.p,
                np.zeros(2),
                path[0],
                np.zeros(2),
                min(log_uniform(rng, sc.transfer_velocity_m_s), vcap),
                min(log_uniform(rng, sc.transfer_acceleration_m_s2), acap),
                log_uniform(rng, sc.transfer_jerk_m_s3),
            )
            b.add(move.duration, _sample(move), path[0])
        if timelaw:
            a_law = min(log_uniform(rng, sc.timelaw_acceleration_m_s2), acap)
            info.update(_traverse_timelaw(b, rng, path, speed, a_law, sc, lim))
            b.hold(float(rng.uniform(0.05, 0.3)))
        elif sharp:
            _traverse_constant(b, path, speed)
            b.hold(float(rng.uniform(0.05, 0.3)))
        else:
            # tangential (ramp) and normal (curve) acceleration are each capped at half the limit
            a_ramp = min(log_uniform(rng, sc.ramp_acceleration_m_s2), acap / 2)
            _traverse(b, path, speed, a_ramp, log_uniform(rng, sc.ramp_jerk_m_s3))
        drawn.append(info)
    out = b.trajectory({"excitation": "shapes", "shapes": drawn, "duration_s": b.t})
    # the constant-speed sharp shapes may make the setpoint limiter act; time-law shapes stay within all limits
    _verify(out, lim, position_only=not timelaw and any(d["kind"] in SHARP_KINDS for d in drawn))
    return out


def timelaw_shapes(
    rng: np.random.Generator,
    duration_s: float,
    limits: Limits | None = None,
    config: ExciteSettings | None = None,
) -> Trajectory:
    """Sharp shapes for about ``duration_s`` (s), each on its fastest time law (``excite.toml [shapes] timelaw_*``).

    The kind of motion stage 1 plans and stage 2 refines for a part: nearly stopping at sharp corners, where one
    axis starts from standstill while the other stops, with small corrections riding on the path. The same
    shapes, sizes and places as :func:`shapes`' sharp ones; within the machine's limits throughout.
    """
    return shapes(rng, duration_s, limits, config, timelaw=True)


SHARP_KINDS = ("sharp_polygon", "sharp_contour", "sharp_rectilinear")


def random_contour(
    rng: np.random.Generator, centre: np.ndarray, radius: float, sc: ShapeSettings | None = None
) -> np.ndarray:
    """A random part-like closed contour (polyline, m, last point = first) within ``radius`` (m) of ``centre``.

    A star-shaped polygon (random vertex angles and radii, so convex and reflex corners both occur) whose
    corners are each kept sharp or rounded with a random fillet radius, from tight curves that the
    setpoint limiter must slow at speed to wide arcs: the mix of edges, corners and curves of letters.
    ``sc``: the ``[shapes]`` table of the excitation config (default: ``excite.toml``'s).
    """
    sc = sc if sc is not None else load_config().shapes
    n = int(rng.integers(sc.contour_vertices[0], sc.contour_vertices[1] + 1))
    ang = np.sort(rng.uniform(0, 2 * math.pi, n))
    rad = radius * rng.uniform(sc.contour_inner_ratio, 1.0, n)
    verts = centre + rad[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    if rng.random() < 0.5:
        verts = verts[::-1]
    return _round_corners(rng, verts, sc)


def rectilinear_contour(
    rng: np.random.Generator, centre: np.ndarray, radius: float, sc: ShapeSettings | None = None
) -> np.ndarray:
    """A random closed contour with axis-parallel edges only (polyline, m, last point = first), within ``radius``.

    A "skyline" polygon (columns of random widths and heights on a common base, turned by a multiple of 90°):
    at each corner one axis stops and the other starts from rest, as at the corners of most letters and
    machined parts, where static friction and the velocity step from standstill meet. Corners are sharp or
    filleted as in :func:`random_contour`.
    """
    sc = sc if sc is not None else load_config().shapes
    columns = int(rng.integers(sc.rectilinear_columns[0], sc.rectilinear_columns[1] + 1))
    half = radius / math.sqrt(2.0)  # the bounding square's corners lie on the circumcircle
    xs = np.sort(rng.uniform(-half, half, columns - 1))
    xs = np.concatenate([[-half], xs, [half]])
    heights = rng.uniform(sc.contour_inner_ratio, 1.0, columns) * 2 * half - half
    verts = [np.array([-half, -half])]
    for k in range(columns):
        verts += [np.array([xs[k], heights[k]]), np.array([xs[k + 1], heights[k]])]
    verts.append(np.array([half, -half]))
    v = np.array(verts)
    # drop repeated points (coincident column edges); collinear ones go in _drop_collinear
    keep = np.concatenate([[True], np.hypot(*np.diff(v, axis=0).T) > 1e-9])
    v = v[keep]
    quarter = int(rng.integers(4))
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    v = v @ np.linalg.matrix_power(rot, quarter).T + centre
    if rng.random() < 0.5:
        v = v[::-1]
    return _round_corners(rng, _drop_collinear(v), sc)


def _drop_collinear(verts: np.ndarray) -> np.ndarray:
    """The closed polygon ``verts`` (first point not repeated) without vertices where the path goes straight on."""
    prev, nxt = np.roll(verts, 1, axis=0), np.roll(verts, -1, axis=0)
    u_in, u_out = verts - prev, nxt - verts
    cross = u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0]
    scale = np.hypot(*u_in.T) * np.hypot(*u_out.T)
    return verts[np.abs(cross) > 1e-9 * scale]


def _round_corners(rng: np.random.Generator, verts: np.ndarray, sc: ShapeSettings) -> np.ndarray:
    """Close the polygon ``verts`` (m) from its first edge's midpoint, each corner sharp or filleted at random.

    A corner stays sharp with probability ``contour_sharp_corner_fraction``; otherwise its fillet radius is drawn
    log-uniformly from ``contour_fillet_m`` (m) and capped so that the fillet takes at most 45 % of either edge.
    """
    n = len(verts)
    pts = [(verts[0] + verts[1]) / 2]
    for i in range(1, n + 1):
        prev, v, nxt = verts[i - 1], verts[i % n], verts[(i + 1) % n]
        u_in, u_out = v - prev, nxt - v
        l_in, l_out = float(np.linalg.norm(u_in)), float(np.linalg.norm(u_out))
        u_in, u_out = u_in / l_in, u_out / l_out
        turn = math.atan2(u_in[0] * u_out[1] - u_in[1] * u_out[0], float(u_in @ u_out))  # signed, rad
        tangent_max = 0.45 * min(l_in, l_out)
        if rng.random() < sc.contour_sharp_corner_fraction or abs(turn) < 1e-3:
            pts.append(v)
            continue
        fillet = min(log_uniform(rng, sc.contour_fillet_m), tangent_max / math.tan(abs(turn) / 2))
        d = fillet * math.tan(abs(turn) / 2)
        t_in = v - d * u_in
        left = np.array([-u_in[1], u_in[0]]) * math.copysign(1.0, turn)
        c = t_in + fillet * left
        a0 = math.atan2(*(t_in - c)[::-1])
        sweep = a0 + np.linspace(0, turn, max(2, math.ceil(abs(turn) / ARC_STEP_RAD) + 1))
        pts.extend(c + fillet * np.column_stack([np.cos(sweep), np.sin(sweep)]))
    pts.append((verts[0] + verts[1]) / 2)
    return np.array(pts)


def _sharp_polygon_args(
    rng: np.random.Generator, path: np.ndarray, info: dict[str, Any]
) -> tuple[np.ndarray, float, int, float, float]:
    """Centre, circumradius, sides, phase and zero fillet of a sharp polygon in the drawn shape's place."""
    centre = np.asarray(info["centre_m"], dtype=float)
    radius = float(np.max(np.hypot(*(path - centre).T)))
    sides = int(rng.integers(3, 9))
    return centre, radius, sides, float(rng.uniform(0, 2 * math.pi)), 0.0


def _traverse_constant(b: _Builder, path: np.ndarray, speed: float) -> None:
    """Follow ``path`` at constant ``speed`` (m/s) from the first sample on, like the paper's baseline r(t) = Ξ(vt)."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], seg > 0])
    path = path[keep]
    s_knots = np.concatenate([[0.0], np.cumsum(seg[seg > 0])])

    def at(tau: np.ndarray) -> np.ndarray:
        s = np.minimum(tau * speed, s_knots[-1])
        return np.column_stack([np.interp(s, s_knots, path[:, i]) for i in range(path.shape[1])])

    b.add(s_knots[-1] / speed, at, path[-1])


def _traverse_timelaw(
    b: _Builder,
    rng: np.random.Generator,
    path: np.ndarray,
    v_max: float,
    a_max: float,
    sc: ShapeSettings,
    limits: Limits,
) -> dict[str, Any]:
    """Follow ``path`` from rest to rest on its fastest time law under per-axis ``v_max`` (m/s), ``a_max`` (m/s²).

    Like the output stage 1 plans for a part: it slows down to (nearly) a stop at sharp corners, so one axis
    starts from standstill while the other stops. A smooth random correction (per axis, RMS drawn from
    ``sc.timelaw_correction_m``, Gaussian-smoothed over a time drawn from ``sc.timelaw_correction_s``,
    tapered to zero at both ends) stands in for the small corrections an optimised reference carries.
    Both stay within the machine's ``limits`` on the sample grid. The law holds them at its points
    (``sc.timelaw_spacing_m`` apart), but where it is slow an interval between two points lasts longer than a
    sample, and the samples see its change of velocity at once: near rest the sampled acceleration reaches about
    √(2 a ℓ) / Δt (ℓ the spacing, Δt the sample period), 5 m/s² for a = 1.8 m/s² and ℓ = 50 µm. Where it breaks
    the limits (machines of low acceleration limits), the law is planned again on points 4× closer (at most
    ``_REFINEMENTS`` times; a law that cannot be planned there keeps the coarser one) and then, if still needed,
    played slower (its times stretched, ``stretch`` in the description) until the samples keep within them. Where
    law and correction together would break them (a 30 µm correction over 2.5 ms alone accelerates by several
    m/s²), the correction is scaled down until they do not (``correction_share``). On a machine whose limits leave
    room (every bundled one) none of this happens. Returns the description entries of the drawn law.
    """

    seg = np.hypot(*np.diff(path, axis=0).T)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    # the two samples the piece follows on from (rest at the start) and the rest at path[-1] it ends in (a hold)
    before = b.recent(2) if b.parts else np.vstack([b.p, b.p])
    after = np.vstack([path[-1], path[-1]])

    def excess(piece: np.ndarray) -> float:
        return _excess(np.vstack([before, piece, after]), b.rate, limits)

    def sampled(law: TimeLaw) -> np.ndarray:
        tau = b.taus(law.total_s)
        return np.column_stack([np.interp(np.interp(tau, law.t, law.s), s_knots, path[:, i]) for i in range(2)])

    spacing, stretch = float(sc.timelaw_spacing_m), 1.0
    law = _time_law(s_knots, path, spacing, a_max, v_max)
    if excess(sampled(law)) > _PASSES:
        for _ in range(_REFINEMENTS):
            try:
                finer = _time_law(s_knots, path, spacing / 4, a_max, v_max)
            except PrecompError:  # the law's own repairs give up on so many points: keep the coarser one
                break
            spacing, law = spacing / 4, finer
            if excess(sampled(law)) <= _MARGIN:
                break
        for _ in range(_STRETCHES):  # slower: the velocity jumps the samples see shrink with the stretch
            if (over := excess(sampled(law))) <= _MARGIN:
                break
            factor = over / _MARGIN * 1.01
            stretch *= factor
            law = TimeLaw(s=law.s, t=law.t * factor, dtau=law.dtau * factor, speed=law.speed / factor)
    rms = log_uniform(rng, sc.timelaw_correction_m)
    width = log_uniform(rng, sc.timelaw_correction_s)
    n_samples = math.floor(law.total_s * b.rate) + 1
    correction = smooth_noise(rng, n_samples, width * b.rate, rms)
    positions = sampled(law)
    extra = correction[np.clip(np.rint(b.taus(law.total_s) * b.rate).astype(int), 0, n_samples - 1)]
    share = 1.0
    if excess(positions + extra) > _PASSES:  # the largest share within the margin, to 0.1 %
        lo, hi = 0.0, 1.0
        while hi - lo > 1e-3:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if excess(positions + mid * extra) <= _MARGIN else (lo, mid)
        share = lo
    b.append(law.total_s, positions + share * extra, path[-1])
    return {
        "time_law": "fastest",
        "acceleration_m_s2": round(a_max, 6),
        **({"spacing_m": spacing} if spacing != sc.timelaw_spacing_m else {}),
        **({"stretch": round(stretch, 6)} if stretch != 1.0 else {}),
        "correction_rms_m": float(f"{rms * share:.3g}"),
        "correction_s": round(width, 6),
        **({"correction_share": round(share, 6)} if share < 1.0 else {}),
    }


def _time_law(s_knots: np.ndarray, path: np.ndarray, spacing_m: float, a_max: float, v_max: float) -> TimeLaw:
    """The fastest time law along ``path`` (polyline, m; arc lengths ``s_knots``) through points ``spacing_m`` apart
    (:func:`precomp.timelaw.kinematic_time_law`, per-axis ``a_max`` m/s², ``v_max`` m/s)."""
    n = max(3, math.ceil(s_knots[-1] / spacing_m) + 1)
    s = np.linspace(0.0, s_knots[-1], n)
    xy = np.column_stack([np.interp(s, s_knots, path[:, i]) for i in range(2)])
    return kinematic_time_law(s, xy, a_max, v_max)


#: times :func:`_traverse_timelaw` plans a law again on 4× closer points before it plays it slower (50 → 12.5 µm:
#: on 3 µm the law took minutes per 20 min of excitation and its repairs sometimes gave up), and the share of the
#: limits a law or correction it had to change is brought within
_REFINEMENTS = 1
_MARGIN = 0.99
#: check_limits' tolerance: a law or correction within it is kept as drawn (the plans of every machine that passed)
_PASSES = 1.0 + 1e-9
#: stretches at most (each by the excess it found: one is usually enough; excitation that still breaks a limit is
#: refused at the end)
_STRETCHES = 20


def _excess(positions: np.ndarray, rate_hz: float, limits: Limits) -> float:
    """The largest ratio of ``positions``' (N ≥ 3 × axes, m, on a grid of ``rate_hz``) velocity or acceleration to
    the ``limits`` (the finite differences of :func:`precomp.trajectory.derivatives`, over these samples alone)."""
    vel = np.diff(positions, axis=0) * rate_hz
    acc = np.diff(vel, axis=0) * rate_hz
    return float(max(np.max(np.abs(vel) / limits.velocity_m_s), np.max(np.abs(acc) / limits.acceleration_m_s2)))


def smooth_noise(rng: np.random.Generator, n: int, width_samples: float, rms: float) -> np.ndarray:
    """(n, 2) Gaussian-smoothed white noise of per-axis RMS ``rms`` (m), tapered to 0 at both ends (Hann edges)."""
    from scipy.ndimage import gaussian_filter1d

    noise = gaussian_filter1d(rng.standard_normal((n, 2)), sigma=width_samples, axis=0, mode="reflect")
    edge = min(n // 2, max(1, math.ceil(4 * width_samples)))
    taper = np.ones(n)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(edge) / edge)
    taper[:edge], taper[n - edge :] = ramp, ramp[::-1]
    std = noise.std(axis=0)
    return noise * (rms / np.where(std > 0, std, 1.0)) * taper[:, None]


def _traverse(b: _Builder, path: np.ndarray, speed: float, a_ramp: float, j_ramp: float) -> None:
    """Follow ``path`` (polyline, N × 2) from rest to rest at constant ``speed`` between ramps."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], seg > 0])
    path = path[keep]
    s_knots = np.concatenate([[0.0], np.cumsum(seg[seg > 0])])
    law = _ruckig(np.zeros(1), np.zeros(1), s_knots[-1:], np.zeros(1), speed, a_ramp, j_ramp)
    s_at = _sample(law)

    def at(tau: np.ndarray) -> np.ndarray:
        s = s_at(tau)[:, 0]
        return np.column_stack([np.interp(s, s_knots, path[:, i]) for i in range(path.shape[1])])

    b.add(law.duration, at, path[-1])


def _draw_shape(
    rng: np.random.Generator,
    kind: str,
    lo: np.ndarray,
    hi: np.ndarray,
    sc: ShapeSettings,
    vcap: float,
    acap: float,
) -> tuple[np.ndarray, float, dict[str, Any]]:
    """A random shape that fits in [lo, hi]: its polyline, path speed (m/s, ≤ vcap) and a description.

    The centripetal acceleration at its tightest curve is at most ``acap`` (m/s²).
    """
    radius = min(log_uniform(rng, sc.radius_m), 0.5 * float(np.min(hi - lo)))
    centre = np.array([rng.uniform(lo[i] + radius, hi[i] - radius) for i in range(2)])
    speed = min(log_uniform(rng, sc.speed_m_s), vcap)
    a_curve = min(log_uniform(rng, sc.curve_acceleration_m_s2), acap)
    phi0 = rng.uniform(0, 2 * math.pi)
    ccw = bool(rng.random() < 0.5)
    info: dict[str, Any] = {"kind": kind, "centre_m": centre.round(6).tolist(), "radius_m": round(radius, 6)}
    if kind == "circle":
        laps = int(rng.integers(sc.laps[0], sc.laps[1] + 1))
        speed = min(speed, math.sqrt(a_curve * radius))
        theta = phi0 + np.linspace(0, 2 * math.pi * laps, math.ceil(2 * math.pi * laps / ARC_STEP_RAD) + 1)
        path = centre + radius * np.column_stack([np.cos(theta), np.sin(theta)])
        info["laps"] = laps
    elif kind == "polygon":
        sides = int(rng.integers(sc.polygon_sides[0], sc.polygon_sides[1] + 1))
        laps = int(rng.integers(sc.laps[0], sc.laps[1] + 1))
        turn = 2 * math.pi / sides
        side = 2 * radius * math.sin(math.pi / sides)
        fillet_max = 0.45 * side / math.tan(turn / 2)  # the fillet's tangent length stays under half a side
        speed = min(speed, math.sqrt(a_curve * fillet_max))
        fillet = speed**2 / a_curve
        lap = _polygon(centre, radius, sides, phi0, fillet)
        path = np.vstack([lap] + [lap[1:]] * (laps - 1))
        info.update(sides=sides, laps=laps, fillet_m=round(fillet, 9))
    elif kind == "spiral":
        turns = float(rng.uniform(*sc.spiral_turns))
        r_in = radius * float(rng.uniform(*sc.spiral_inner_ratio))
        theta = np.linspace(0, 2 * math.pi * turns, math.ceil(2 * math.pi * turns / ARC_STEP_RAD) + 1)
        pitch = (radius - r_in) / (2 * math.pi * turns)  # dr/dθ
        r = r_in + pitch * theta
        kappa_max = (r_in**2 + 2 * pitch**2) / (r_in**2 + pitch**2) ** 1.5  # Archimedean spiral, tightest at r_in
        speed = min(speed, math.sqrt(a_curve / kappa_max))
        path = centre + r[:, None] * np.column_stack([np.cos(theta + phi0), np.sin(theta + phi0)])
        if rng.random() < 0.5:
            path = path[::-1]  # inward
        info.update(turns=round(turns, 4), inner_radius_m=round(r_in, 6))
    else:
        raise PrecompError(f"excite.toml: unknown shape kind {kind!r} (circle, polygon, spiral)")
    if not ccw:
        path = _mirror_y(path, centre)
    info["speed_m_s"] = round(speed, 6)
    return path, speed, info


def _mirror_y(path: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Mirror about the horizontal line through ``centre`` (reverses the sense of rotation)."""
    out = path.copy()
    out[:, 1] = 2 * centre[1] - path[:, 1]
    return out


def _polygon(centre: np.ndarray, radius: float, sides: int, phi0: float, fillet: float) -> np.ndarray:
    """One counter-clockwise lap of a regular polygon with filleted corners, from a side's midpoint back to it."""
    k = np.arange(sides + 1)
    verts = centre + radius * np.column_stack(
        [np.cos(phi0 + 2 * math.pi * k / sides), np.sin(phi0 + 2 * math.pi * k / sides)]
    )
    turn = 2 * math.pi / sides
    d = fillet * math.tan(turn / 2)
    pts = [(verts[0] + verts[1]) / 2]
    for i in range(1, sides + 1):
        v = verts[i % sides]
        u_in = verts[i % sides] - verts[i - 1]
        u_in /= np.linalg.norm(u_in)
        u_out = verts[(i + 1) % sides] - verts[i % sides]
        u_out /= np.linalg.norm(u_out)
        t_in = v - d * u_in
        if fillet > 0:
            c = t_in + fillet * np.array([-u_in[1], u_in[0]])  # left normal: centre of a CCW arc
            a0 = math.atan2(*(t_in - c)[::-1])
            ang = a0 + np.linspace(0, turn, max(2, math.ceil(turn / ARC_STEP_RAD) + 1))
            pts.extend(c + fillet * np.column_stack([np.cos(ang), np.sin(ang)]))
        else:
            pts.append(v)
    pts.append((verts[0] + verts[1]) / 2)
    return np.array(pts)
