"""A whole job: a part's contours joined into one program by jerk-limited travel moves, with a tool flag.

A :class:`Program` is one reference trajectory (N × axes, m, at the models' reference rate) with a tool flag per
sample (True while a contour is traced) and its segments in time order: the first contour's reference, then for
each further contour a travel move from where the previous reference ended to where the next one starts, a dwell
at rest there, and the contour's reference. Each contour's reference is the one optimized on its own (it starts
from rest and ends at rest at the contour's first point); the program adds nothing inside a contour.

- :func:`order_contours`: the part's order (``"svg"``) or greedy nearest-neighbour (``"nearest"``).
- :func:`travel_move`: a rest-to-rest, time-optimal, jerk-limited multi-axis move (ruckig), phase-synchronised
  (a straight line), sampled at the reference rate and checked against the limits at every sample.
- :func:`assemble`: the program; it passes :func:`~precomp.trajectory.check_limits` at every sample, junctions
  included, or :class:`~precomp.errors.LimitViolation` names the segment, the sample and the excess.
- :func:`combine_metrics`: a job's L1 / L2 / L∞ from its contours' (sample-weighted mean, RMS, max).

Settings: ``precomp/job.toml`` (:class:`JobSettings`). SI units throughout.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from precomp import _config
from precomp.errors import LimitViolation, PrecompError
from precomp.geometry import Part
from precomp.metrics import ContourMetrics
from precomp.trajectory import Limits, Trajectory, Violation, check_limits

CONFIG_PATH = Path(__file__).with_name("job.toml")
ORDERS = ("svg", "nearest")
SEGMENT_KINDS = ("contour", "move", "dwell")


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class MoveSettings:
    """``job.toml [moves]``: the jerk ramp time (s) used when the machine gives no jerk, and the share of the
    velocity and acceleration limits moves are planned at."""

    jerk_time_s: float
    limit_margin: float


@dataclass(frozen=True)
class DwellSettings:
    """``job.toml [dwell]``: rest (s) at a contour's first point after the move that reaches it."""

    before_contour_s: float


@dataclass(frozen=True)
class JobSettings:
    """All of ``job.toml``."""

    moves: MoveSettings
    dwell: DwellSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> JobSettings:
        """The settings of ``path`` (default: the package's ``job.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        m = self.moves
        if not (math.isfinite(m.jerk_time_s) and m.jerk_time_s > 0):
            raise PrecompError(f"job.toml [moves]: jerk_time_s must be positive, got {m.jerk_time_s}")
        if not 0 < m.limit_margin <= 1:
            raise PrecompError(f"job.toml [moves]: limit_margin must be in (0, 1], got {m.limit_margin}")
        dwell = self.dwell.before_contour_s
        if not (math.isfinite(dwell) and dwell >= 0):
            raise PrecompError(f"job.toml [dwell]: before_contour_s must be >= 0, got {dwell}")

    def with_dwell(self, before_contour_s: float) -> JobSettings:
        """A copy with another dwell (s), checked like the file."""
        out = JobSettings(
            self.moves, _config.replace(self.dwell, "job.toml [dwell]", before_contour_s=before_contour_s)
        )
        out.validate()
        return out


@functools.cache
def job_config() -> JobSettings:
    """The settings of ``precomp/job.toml`` (read once)."""
    return JobSettings.load()


# --------------------------------------------------------------------------- program


@dataclass(frozen=True)
class Segment:
    """Samples ``start`` to ``stop`` (exclusive) of a program.

    ``kind`` is ``"contour"`` (the tool on), ``"move"`` (a travel move: its first sample repeats where the previous
    contour ended, its last is the last before it arrives) or ``"dwell"`` (at rest at the next contour's first
    point, from the move's arrival: at least one sample).
    ``contour`` is the part's index of the contour traced, or, for a move or dwell, of the contour that follows.
    """

    kind: str
    contour: int
    start: int
    stop: int

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.stop - self.start

    def to_json(self) -> dict[str, Any]:
        """``{"kind", "contour", "start", "stop"}``."""
        return {"kind": self.kind, "contour": self.contour, "start": self.start, "stop": self.stop}

    @classmethod
    def from_json(cls, item: Any, what: str) -> Segment:
        """A segment from its JSON object; anything else is one PrecompError line naming ``what``."""
        keys = ("kind", "contour", "start", "stop")
        if not isinstance(item, dict) or sorted(item) != sorted(keys):
            raise PrecompError(f"{what}: a segment must be an object with keys {', '.join(keys)}, got {item!r:.100}")
        if not all(isinstance(item[k], int) and not isinstance(item[k], bool) for k in keys[1:]):
            raise PrecompError(f"{what}: segment contour, start and stop must be integers, got {item!r:.100}")
        return cls(str(item["kind"]), item["contour"], item["start"], item["stop"])


@dataclass(frozen=True, eq=False)
class Program:
    """A whole job: ``trajectory`` (N × axes, m), ``tool`` (N bools, True while a contour is traced) and the
    ``segments`` that tile samples 0..N in time order."""

    trajectory: Trajectory
    tool: np.ndarray
    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        tool = np.asarray(self.tool)
        if tool.shape != (self.trajectory.n,):
            raise PrecompError(f"program: {tool.shape} tool flags for {self.trajectory.n} samples")
        if tool.dtype != bool:
            if not np.all((tool == 0) | (tool == 1)):
                raise PrecompError("program: tool flags must be 0 or 1")
            tool = tool.astype(bool)
        segments = tuple(self.segments)
        _check_tiling(segments, self.trajectory.n)
        tool = tool.copy()
        tool.setflags(write=False)
        object.__setattr__(self, "tool", tool)
        object.__setattr__(self, "segments", segments)

    @property
    def rate_hz(self) -> float:
        """Sample rate, Hz."""
        return self.trajectory.rate_hz

    @property
    def time_s(self) -> float:
        """The whole program's duration, s."""
        return self.trajectory.duration_s

    @property
    def contour_segments(self) -> tuple[Segment, ...]:
        """The contour segments in time order."""
        return tuple(s for s in self.segments if s.kind == "contour")

    @property
    def contours(self) -> list[int]:
        """The part's contour indices in the order they are traced."""
        return [s.contour for s in self.contour_segments]

    @property
    def tracing_s(self) -> float:
        """Time spent tracing contours (the sum of their references' durations), s."""
        return sum((s.n - 1) / self.rate_hz for s in self.contour_segments)

    @property
    def moves_s(self) -> float:
        """Time not spent tracing (travel moves, dwells and the rest samples at their ends), s."""
        return self.time_s - self.tracing_s

    def piece(self, segment: Segment) -> Trajectory:
        """The samples of ``segment`` as a trajectory (its own grid, starting at the segment's time)."""
        traj = self.trajectory
        return Trajectory(
            traj.r[segment.start : segment.stop],
            traj.rate_hz,
            traj.t0_s + segment.start / traj.rate_hz,
            traj.axes,
        )

    def segment_at(self, sample: int) -> Segment:
        """The segment holding ``sample``."""
        for s in self.segments:
            if s.start <= sample < s.stop:
                return s
        return self.segments[-1]


def _check_tiling(segments: tuple[Segment, ...], n: int) -> None:
    """Segments of known kinds, each non-empty, tiling 0..n without gaps or overlaps."""
    if not segments:
        raise PrecompError("program: no segments")
    at = 0
    for s in segments:
        if s.kind not in SEGMENT_KINDS:
            raise PrecompError(f"program: unknown segment kind {s.kind!r} (use {', '.join(SEGMENT_KINDS)})")
        if s.start != at or s.stop <= s.start:
            raise PrecompError(f"program: segment {s.kind} [{s.start}, {s.stop}) does not follow sample {at}")
        at = s.stop
    if at != n:
        raise PrecompError(f"program: segments end at sample {at}, the trajectory has {n}")


# --------------------------------------------------------------------------- order


def order_contours(
    part: Part, order: str, start_m: Sequence[float] | None = None, among: Sequence[int] | None = None
) -> list[int]:
    """The contours of ``part`` (or those listed in ``among``) in the order they are traced.

    ``"svg"``: the part's order (outer contours, then holes, each group in file order; ``among``'s order as given).
    ``"nearest"``: greedy nearest neighbour. It starts at the contour whose first point is nearest ``start_m`` (m;
    default: the first contour of ``among``), then goes each time to the untraced contour whose first point is
    nearest the last one's first point (a closed contour's reference ends where it starts).
    """
    if order not in ORDERS:
        raise PrecompError(f"unknown contour order {order!r} (use {' or '.join(ORDERS)})", option="order")
    chosen = list(range(len(part.contours))) if among is None else [int(k) for k in among]
    for k in chosen:
        if not 0 <= k < len(part.contours):
            raise PrecompError(f"{part.name}: no contour {k} (it has {len(part.contours)})")
    if order == "svg" or len(chosen) < 2:
        return chosen
    starts = {k: np.asarray(part.contours[k].points[0], dtype=float) for k in chosen}
    todo = list(chosen)
    here = starts[todo[0]] if start_m is None else np.asarray(start_m, dtype=float)
    out: list[int] = []
    while todo:
        nxt = min(todo, key=lambda k: float(np.hypot(*(starts[k] - here))))  # ties: the earlier in ``chosen``
        out.append(nxt)
        todo.remove(nxt)
        here = starts[nxt]
    return out


# --------------------------------------------------------------------------- moves


def move_jerk(a_max_m_s2: Any, j_max_m_s3: Any = None, settings: JobSettings | None = None) -> np.ndarray:
    """The jerk limit of travel moves per axis, m/s³: ``j_max_m_s3`` where given, else a_max / jerk_time_s."""
    a = np.atleast_1d(np.asarray(a_max_m_s2, dtype=float))
    if j_max_m_s3 is not None:
        return np.broadcast_to(np.asarray(j_max_m_s3, dtype=float), a.shape).copy()
    cfg = settings if settings is not None else job_config()
    return a / cfg.moves.jerk_time_s


def travel_move(
    p0_m: Any,
    p1_m: Any,
    v_max_m_s: Any,
    a_max_m_s2: Any,
    j_max_m_s3: Any,
    rate_hz: float,
    margin: float | None = None,
) -> np.ndarray:
    """A time-optimal, jerk-limited, rest-to-rest move from ``p0_m`` to ``p1_m`` (m), sampled at ``rate_hz``.

    Returns (K + 1, axes) positions in m at t = k / rate_hz, k = 0..K: the first is ``p0_m``, the last exactly
    ``p1_m`` (K = ⌈T · rate⌉ for the move's duration T; one sample when the points coincide). Limits per axis
    (scalars broadcast): velocity (m/s), acceleration (m/s²), jerk (m/s³); the move is planned at ``margin``
    times the velocity and acceleration limits (default ``job.toml [moves] limit_margin``) and phase-synchronised
    (all axes share one profile shape, so it is a straight line). Its finite differences (as
    :func:`~precomp.trajectory.check_limits` takes them, rest before and after) are verified against the full
    limits; :class:`LimitViolation` otherwise.
    """
    import ruckig

    p0 = np.atleast_1d(np.asarray(p0_m, dtype=float))
    p1 = np.atleast_1d(np.asarray(p1_m, dtype=float))
    n = p0.size
    v, a, j = (np.broadcast_to(np.asarray(x, dtype=float), (n,)).copy() for x in (v_max_m_s, a_max_m_s2, j_max_m_s3))
    for name, x in (("velocity", v), ("acceleration", a), ("jerk", j)):
        if not (np.all(np.isfinite(x)) and np.all(x > 0)):
            raise PrecompError(f"travel move: the {name} limit must be positive, got {x.tolist()}")
    if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(p1)) and p1.shape == p0.shape):
        raise PrecompError(f"travel move: end points must be finite and of one size, got {p0} and {p1}")
    if np.array_equal(p0, p1):
        return p0[None, :].copy()
    k = job_config().moves.limit_margin if margin is None else float(margin)
    inp = ruckig.InputParameter(n)
    inp.current_position, inp.current_velocity, inp.current_acceleration = list(p0), [0.0] * n, [0.0] * n
    inp.target_position, inp.target_velocity, inp.target_acceleration = list(p1), [0.0] * n, [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(v * k), list(a * k), list(j)
    inp.synchronization = ruckig.Synchronization.Phase
    traj = ruckig.Trajectory(n)
    result = ruckig.Ruckig(n).calculate(inp, traj)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise PrecompError(f"travel move: ruckig found no move from {p0.tolist()} to {p1.tolist()} m ({result})")
    steps = max(1, math.ceil(traj.duration * rate_hz - 1e-9))
    samples = np.array([traj.at_time(i / rate_hz)[0] for i in range(steps)]).reshape(steps, n)
    out = np.vstack([samples, p1[None, :]])
    out[0] = p0
    _verify_move(out, v, a, rate_hz)
    return out


def _verify_move(r: np.ndarray, v: np.ndarray, a: np.ndarray, rate_hz: float) -> None:
    """Raise LimitViolation if the sampled move breaks the velocity or acceleration limit at any sample."""
    n = r.shape[1]
    axes = tuple(f"axis{i}" for i in range(n)) if n != 2 else ("x", "y")
    if r.shape[0] < 2:
        return
    free = Limits(np.tile([-np.inf, np.inf], (n, 1)), v, a, axes)
    found = check_limits(Trajectory(r, rate_hz=rate_hz, axes=axes), free)
    if found:
        raise LimitViolation(f"travel move: {found[0].describe()}")


# --------------------------------------------------------------------------- assembly


def assemble(
    references: Sequence[Trajectory],
    limits: Limits,
    v_max_m_s: Any,
    a_max_m_s2: Any,
    j_max_m_s3: Any = None,
    dwell_s: float | None = None,
    rate_hz: float | None = None,
    contours: Sequence[int] | None = None,
    settings: JobSettings | None = None,
    check: bool = True,
    start_m: Any = None,
) -> Program:
    """The program of ``references`` (one per contour, in the order they are traced) joined by travel moves.

    Moves run from each reference's last sample to the next one's first, at ``v_max_m_s`` / ``a_max_m_s2`` per
    axis and the jerk ``j_max_m_s3`` (m/s³; None: a_max / ``jerk_time_s``), then the stage rests ``dwell_s`` (s;
    default ``job.toml [dwell]``) before the next contour. ``start_m`` (m, one per axis): where the program starts,
    at rest; a move and a dwell then lead to the first contour too (default: it starts at the first contour).
    ``contours``: the part's index of each reference (default 0, 1, …). All references share ``rate_hz`` (default
    theirs). With ``check`` (default) the whole program must pass ``limits`` at every sample:
    :class:`LimitViolation` names the segment and the excess.
    """
    if not references:
        raise PrecompError("program: no contour to trace")
    cfg = settings if settings is not None else job_config()
    rate = float(references[0].rate_hz if rate_hz is None else rate_hz)
    for ref in references:
        if not math.isclose(ref.rate_hz, rate, rel_tol=1e-9):
            raise PrecompError(f"program: a reference sampled at {ref.rate_hz:g} Hz, the program at {rate:g} Hz")
    index = list(range(len(references))) if contours is None else [int(k) for k in contours]
    if len(index) != len(references):
        raise PrecompError(f"program: {len(index)} contour indices for {len(references)} references")
    dwell = cfg.dwell.before_contour_s if dwell_s is None else float(dwell_s)
    if not (math.isfinite(dwell) and dwell >= 0):
        raise PrecompError(f"program: the dwell must be >= 0 s, got {dwell}", option="dwell_s")
    n_axes = references[0].r.shape[1]
    v = np.broadcast_to(np.asarray(v_max_m_s, dtype=float), (n_axes,))
    a = np.broadcast_to(np.asarray(a_max_m_s2, dtype=float), (n_axes,))
    j = move_jerk(a, j_max_m_s3, cfg)
    pieces: list[np.ndarray] = []
    segments: list[Segment] = []
    for i, (k, ref) in enumerate(zip(index, references, strict=True)):
        came_from = pieces[-1][-1] if i else start_m
        if came_from is not None:
            move = travel_move(came_from, ref.r[0], v, a, j, rate, cfg.moves.limit_margin)
            if move.shape[0] > 1:  # up to the last sample before it arrives
                _append(pieces, segments, move[:-1], "move", k)
            # the arrival and the dwell: at least one sample at rest before the contour
            _append(pieces, segments, np.repeat(ref.r[:1], 1 + round(dwell * rate), axis=0), "dwell", k)
        _append(pieces, segments, ref.r, "contour", k)
    r = np.vstack(pieces)
    tool = np.zeros(r.shape[0], dtype=bool)
    for s in segments:
        tool[s.start : s.stop] = s.kind == "contour"
    meta = {"method": "precomp job", "contours": index, "dwell_s": dwell, "jerk_m_s3": j.tolist()}
    program = Program(Trajectory(r, rate_hz=rate, axes=references[0].axes, meta=meta), tool, tuple(segments))
    if check:
        assert_program_within_limits(program, limits)
    return program


def _append(pieces: list[np.ndarray], segments: list[Segment], r: np.ndarray, kind: str, contour: int) -> None:
    start = segments[-1].stop if segments else 0
    pieces.append(np.asarray(r, dtype=float))
    segments.append(Segment(kind, int(contour), start, start + r.shape[0]))


def describe_violation(program: Program, violation: Violation) -> str:
    """One line: which segment, which sample, the value, the limit and the excess (SI units)."""
    seg = program.segment_at(violation.sample)
    where = f"contour {seg.contour}" if seg.kind == "contour" else f"the {seg.kind} before contour {seg.contour}"
    if violation.kind == "position":
        excess = abs(violation.value - violation.limit)
    else:
        excess = abs(violation.value) - abs(violation.limit)
    unit = {"position": "m", "velocity": "m/s", "acceleration": "m/s²"}[violation.kind]
    return f"program, in {where}: {violation.describe()}, {excess:.3g} {unit} over"


def assert_program_within_limits(program: Program, limits: Limits) -> None:
    """Raise :class:`LimitViolation` naming the first violation's segment, sample and excess."""
    found = check_limits(program.trajectory, limits)
    if found:
        first = min(found, key=lambda v: v.sample)
        raise LimitViolation(describe_violation(program, first))


# --------------------------------------------------------------------------- job metrics


def combine_metrics(metrics: Sequence[ContourMetrics], counts: Sequence[int], time_s: float | None) -> ContourMetrics:
    """A job's eq. (11) over all its contours' samples: L1 the sample-weighted mean, L2 the RMS, L∞ the maximum.

    ``metrics[k]`` were measured over ``counts[k]`` output samples; ``time_s`` is the job's time (s).
    """
    if not metrics or len(metrics) != len(counts):
        raise PrecompError(f"job metrics: {len(metrics)} contour metrics for {len(counts)} sample counts")
    w = np.asarray(counts, dtype=float)
    if not (np.all(w > 0) and np.all(np.isfinite(w))):
        raise PrecompError("job metrics: every contour needs at least one sample")
    l1 = np.array([m.l1_m for m in metrics])
    l2 = np.array([m.l2_m for m in metrics])
    return ContourMetrics(
        l1_m=float(np.dot(w, l1) / w.sum()),
        l2_m=float(math.sqrt(float(np.dot(w, l2 * l2) / w.sum()))),
        linf_m=max(m.linf_m for m in metrics),
        time_s=None if time_s is None else float(time_s),
    )
