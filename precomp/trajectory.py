"""Reference trajectories on a uniform time grid: the type, CSV/NPZ I/O, the paper's baseline, limit checks.

All values are SI: positions in m, time in s, rates in Hz. A trajectory is a
sequence of setpoints r_k at t_k = t0 + k / rate_hz; before its first sample and
after its last the machine is taken to be at rest at those points (the paper's
machine moves to the start, waits, and stops after the end).

Files are read as untrusted input: a CSV above :data:`MAX_CSV_BYTES` (128 MiB, about 3 million rows of
``t_s,x_m,y_m``: more than 2 hours at 400 Hz) and an NPZ whose arrays unpack to more than
:data:`MAX_NPZ_BYTES` are refused before they are read; NPZ files are read without pickles.
"""

from __future__ import annotations

import io
import json
import math
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp._files import atomic_write
from precomp.errors import LimitViolation, PrecompError

if TYPE_CHECKING:
    from precomp.geometry import Contour

DEFAULT_RATE_HZ = 400.0
AXES_XY = ("x", "y")
MAX_CSV_BYTES = 128 * 2**20  # the largest CSV read (reference or foreign log); larger ones are refused unread
MAX_NPZ_BYTES = 256 * 2**20  # the largest total unpacked size of an NPZ's arrays


@dataclass(frozen=True)
class Trajectory:
    """Setpoints ``r`` (N × n_axes, m) on the grid t_k = t0_s + k / rate_hz.

    ``meta`` carries provenance (source part, contour, method, flags such as
    ``best_found``); it travels with NPZ files but not with CSV files.
    """

    r: np.ndarray
    rate_hz: float = DEFAULT_RATE_HZ
    t0_s: float = 0.0
    axes: tuple[str, ...] = AXES_XY
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        r = np.asarray(self.r, dtype=float)
        if r.ndim == 1:
            r = r[:, None]
        if r.ndim != 2 or r.shape[1] != len(self.axes):
            raise PrecompError(f"trajectory: expected N x {len(self.axes)} positions, got shape {r.shape}")
        if r.shape[0] < 2:
            raise PrecompError("trajectory: needs at least 2 samples")
        if not np.all(np.isfinite(r)):
            k = int(np.argwhere(~np.isfinite(r))[0, 0])
            raise PrecompError(f"trajectory: non-finite position at sample {k}")
        if not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise PrecompError(f"trajectory: sample rate must be positive, got {self.rate_hz} Hz")
        object.__setattr__(self, "r", r)

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.r.shape[0]

    @property
    def dt_s(self) -> float:
        """Sample period in s."""
        return 1.0 / self.rate_hz

    @property
    def t(self) -> np.ndarray:
        """Sample times in s."""
        return self.t0_s + np.arange(self.n) / self.rate_hz

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample, in s."""
        return (self.n - 1) / self.rate_hz

    def with_meta(self, **meta: Any) -> Trajectory:
        """A copy with ``meta`` updated."""
        return Trajectory(self.r, self.rate_hz, self.t0_s, self.axes, {**self.meta, **meta})


# --------------------------------------------------------------------------- limits


@dataclass(frozen=True)
class Limits:
    """A machine's limits per axis: position range (m), |velocity| (m/s), |acceleration| (m/s²)."""

    position_m: np.ndarray  # (n_axes, 2): min, max
    velocity_m_s: np.ndarray  # (n_axes,)
    acceleration_m_s2: np.ndarray  # (n_axes,)
    axes: tuple[str, ...] = AXES_XY

    @classmethod
    def from_values(
        cls,
        position_m: Any,
        velocity_m_s: Any,
        acceleration_m_s2: Any,
        axes: tuple[str, ...] = AXES_XY,
    ) -> Limits:
        """Build limits, broadcasting scalars (and one [min, max] pair) over the axes."""
        n = len(axes)
        pos = np.broadcast_to(np.asarray(position_m, dtype=float), (n, 2)).copy()
        vel = np.broadcast_to(np.asarray(velocity_m_s, dtype=float), (n,)).copy()
        acc = np.broadcast_to(np.asarray(acceleration_m_s2, dtype=float), (n,)).copy()
        return cls(pos, vel, acc, tuple(axes))


@dataclass(frozen=True)
class Violation:
    """The first sample where one kind of limit is exceeded."""

    kind: str  # "position", "velocity" or "acceleration"
    axis: str
    sample: int
    time_s: float
    value: float  # SI: m, m/s or m/s²
    limit: float

    def describe(self) -> str:
        """One human-readable line with the value and limit in the kind's unit."""
        unit = {"position": "m", "velocity": "m/s", "acceleration": "m/s²"}[self.kind]
        return (
            f"{self.kind} limit exceeded on axis {self.axis} at sample {self.sample} "
            f"(t = {self.time_s:.4f} s): {self.value:.6g} {unit}, limit {self.limit:.6g} {unit}"
        )


def derivatives(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference velocity (N+1 × axes, m/s) and acceleration (N × axes, m/s²).

    The trajectory is padded with rest at its first and last sample, so a start
    or stop at speed shows as the acceleration it implies. Velocity j lies
    between samples j-1 and j (j = 0..N); acceleration k is centred on sample k.
    """
    padded = np.vstack([traj.r[:1], traj.r, traj.r[-1:]])
    vel = np.diff(padded, axis=0) * traj.rate_hz
    acc = np.diff(vel, axis=0) * traj.rate_hz
    return vel, acc


def check_limits(traj: Trajectory, limits: Limits, rtol: float = 1e-9) -> list[Violation]:
    """All kinds of limit the trajectory breaks, each with its first offending sample.

    Returns an empty list when the trajectory is within limits. A relative
    tolerance ``rtol`` absorbs floating-point noise on trajectories planned
    exactly at a limit.
    """
    if len(limits.axes) != len(traj.axes):
        raise PrecompError(f"limits are for axes {limits.axes}, trajectory has {traj.axes}")
    out: list[Violation] = []
    lo, hi = limits.position_m[:, 0], limits.position_m[:, 1]
    span = np.abs(hi - lo)
    below = traj.r < lo - rtol * span
    above = traj.r > hi + rtol * span
    bad = below | above
    if bad.any():
        k, a = _first(bad)
        lim = lo[a] if below[k, a] else hi[a]
        out.append(Violation("position", traj.axes[a], k, float(traj.t[k]), float(traj.r[k, a]), float(lim)))
    vel, acc = derivatives(traj)
    for kind, values, lim, t_of in (
        ("velocity", vel, limits.velocity_m_s, lambda j: traj.t0_s + (j - 0.5) / traj.rate_hz),
        ("acceleration", acc, limits.acceleration_m_s2, lambda k: traj.t0_s + k / traj.rate_hz),
    ):
        bad = np.abs(values) > lim * (1 + rtol)
        if bad.any():
            k, a = _first(bad)
            sample = min(k, traj.n - 1)
            out.append(Violation(kind, traj.axes[a], sample, float(t_of(k)), float(values[k, a]), float(lim[a])))
    return out


def assert_within_limits(traj: Trajectory, limits: Limits, kinds: tuple[str, ...] | None = None) -> None:
    """Raise :class:`LimitViolation` naming the first violation (of the given kinds; all by default)."""
    found = [v for v in check_limits(traj, limits) if kinds is None or v.kind in kinds]
    if found:
        first = min(found, key=lambda v: v.sample)
        more = f" (also: {', '.join(v.kind for v in found if v is not first)})" if len(found) > 1 else ""
        raise LimitViolation(first.describe() + more)


def _first(mask: np.ndarray) -> tuple[int, int]:
    """(row, column) of the first True, in time order."""
    rows, cols = np.nonzero(mask)
    i = int(np.argmin(rows * mask.shape[1] + cols))
    return int(rows[i]), int(cols[i])


# --------------------------------------------------------------------------- baseline


def baseline(contour: Contour, time_s: float, rate_hz: float = DEFAULT_RATE_HZ) -> Trajectory:
    """The paper's non-optimized reference: constant progress speed, r(t) = Ξ(t·S/T).

    Starts from rest at the contour's first point and ends on it after one lap.
    The grid is t_k = k / rate_hz for k = 0..ceil(T·rate_hz); samples past T hold
    the end point, so the last sample is exactly the contour's start.
    """
    if not (time_s > 0 and math.isfinite(time_s)):
        raise PrecompError(f"baseline: the time must be a positive number of seconds, got {time_s}", option="time_s")
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise PrecompError(f"baseline: the rate must be a positive number of Hz, got {rate_hz}", option="rate_hz")
    if not time_s * rate_hz >= 1:
        raise PrecompError(
            f"baseline: the time must be at least one sample period (1 / {rate_hz:g} Hz), got {time_s} s",
            option="time_s",
        )
    n = math.ceil(time_s * rate_hz - 1e-9) + 1
    t = np.arange(n) / rate_hz
    s = np.minimum(t * (contour.length / time_s), contour.length)
    return Trajectory(
        contour.at(s),
        rate_hz=rate_hz,
        meta={"method": "baseline", "time_s": time_s, "contour": getattr(contour, "name", "")},
    )


# --------------------------------------------------------------------------- I/O

CSV_HEADER = ("t_s", "x_m", "y_m")


def save(traj: Trajectory, path: str | Path) -> None:
    """Write a trajectory as CSV (``t_s,x_m,y_m``) or NPZ (``t``, ``r``, ``meta`` JSON), by suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        header = ",".join(("t_s", *(f"{a}_m" for a in traj.axes)))
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([traj.t, traj.r]), delimiter=",", header=header, comments="", fmt="%.12g")
        with atomic_write(path, "w") as fh:
            fh.write(buf.getvalue())
    elif suffix == ".npz":
        with atomic_write(path, "wb") as fh:
            np.savez(fh, t=traj.t, r=traj.r, meta=json.dumps({**traj.meta, "axes": list(traj.axes)}))
    else:
        raise PrecompError(f"{path}: unknown trajectory format {suffix!r} (use .csv or .npz)")


def load(path: str | Path) -> Trajectory:
    """Read a trajectory from CSV (header ``t_s,x_m,y_m``) or NPZ; checks columns, NaN and a uniform grid.

    A program export (:mod:`precomp.export`) reads as its positions: the CSV's ``tool`` column (0 or 1) and a
    ``.pvt.csv``'s velocity columns (``vx_m_s``, ``vy_m_s``) are checked for numbers and otherwise not used.
    """
    path = Path(path)
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        columns = read_csv_columns(path, required=("t_s",))
        axes = tuple(a for a in ("x", "y") if f"{a}_m" in columns)
        if axes != AXES_XY:
            missing = [c for c in CSV_HEADER if c not in columns]
            raise PrecompError(f"{path}: missing column(s) {', '.join(missing)} (expected header t_s,x_m,y_m)")
        tool = columns.get("tool")
        if tool is not None and np.any((tool != 0) & (tool != 1)):
            row = int(np.argmax((tool != 0) & (tool != 1))) + 1
            raise PrecompError(f"{path}: the tool column must hold 0 or 1, got {tool[row - 1]:g} at data row {row}")
        t = columns["t_s"]
        r = np.column_stack([columns[f"{a}_m"] for a in axes])
        meta: dict[str, Any] = {}
    elif suffix == ".npz":
        t, r, meta, axes = _read_npz(path)
    else:
        raise PrecompError(f"{path}: unknown trajectory format {suffix!r} (use .csv or .npz)")
    rate = uniform_rate(t, str(path))
    return Trajectory(r, rate_hz=rate, t0_s=float(t[0]), axes=axes, meta=meta)


def _read_npz(path: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any], tuple[str, ...]]:
    """``t`` (N,), ``r`` (N × axes), ``meta`` (a dict) and the axes of a trajectory NPZ; any defect is one line."""
    what = f"{path}: not a precomp trajectory NPZ"
    if path.stat().st_size == 0:
        raise PrecompError(f"{what} (the file is empty)")
    if not zipfile.is_zipfile(path):
        raise PrecompError(f"{what} (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as data:
            unpacked = sum(info.file_size for info in data.zip.infolist())
            if unpacked > MAX_NPZ_BYTES:
                raise PrecompError(f"{what} (its arrays unpack to {unpacked} bytes, more than {MAX_NPZ_BYTES})")
            missing = [k for k in ("t", "r") if k not in data.files]
            if missing:
                held = ", ".join(data.files) or "none"
                raise PrecompError(f"{what} (no array {', '.join(missing)}; it holds {held})")
            t, r = data["t"], data["r"]
            meta_raw = data["meta"] if "meta" in data.files else None
    except PrecompError:
        raise
    except Exception as exc:  # a damaged or foreign archive fails in many ways (zip, zlib, header, pickle refusal)
        raise PrecompError(f"{what} ({type(exc).__name__}: {' '.join(str(exc).split())[:300]})") from None
    for name, values in (("t", t), ("r", r)):
        if values.dtype.kind not in "iuf":
            kind = "complex" if values.dtype.kind == "c" else str(values.dtype)
            raise PrecompError(f"{path}: array {name} holds {kind} values, expected real numbers")
    t = t.astype(float)
    r = r.astype(float)
    if t.ndim != 1:
        raise PrecompError(f"{path}: array t must be 1-D (N,), got shape {t.shape}")
    if r.ndim == 1:
        r = r[:, None]
    if r.ndim != 2:
        raise PrecompError(f"{path}: array r must be N x axes, got shape {r.shape}")
    if t.shape[0] != r.shape[0]:
        raise PrecompError(f"{path}: t has {t.shape[0]} samples but r has {r.shape[0]}")
    if not np.all(np.isfinite(t)):
        raise PrecompError(f"{path}: NaN or infinite time at sample {int(np.argwhere(~np.isfinite(t))[0, 0])}")
    if not np.all(np.isfinite(r)):
        raise PrecompError(f"{path}: NaN or infinite position at sample {int(np.argwhere(~np.isfinite(r))[0, 0])}")
    meta = _npz_meta(path, meta_raw)
    axes = meta.pop("axes", list(AXES_XY))
    if not (isinstance(axes, list) and all(isinstance(a, str) and a for a in axes) and len(set(axes)) == len(axes)):
        raise PrecompError(f"{path}: meta axes must be a list of distinct names, got {axes!r}")
    if len(axes) != r.shape[1]:
        raise PrecompError(f"{path}: meta names {len(axes)} axes ({', '.join(axes)}) but r has {r.shape[1]} columns")
    return t, r, meta, tuple(axes)


def _npz_meta(path: Path, raw: np.ndarray | None) -> dict[str, Any]:
    """The NPZ's ``meta``: a JSON object in a 0-d string array (empty if there is none)."""
    if raw is None:
        return {}
    if raw.dtype.kind != "U" or raw.ndim != 0:
        raise PrecompError(f"{path}: meta must be one JSON string, got an array of {raw.dtype} with shape {raw.shape}")
    try:
        meta = json.loads(str(raw))
    except (ValueError, RecursionError) as exc:
        raise PrecompError(f"{path}: meta is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise PrecompError(f"{path}: meta must be a JSON object, got a JSON {type(meta).__name__}")
    return meta


def read_csv_columns(
    path: Path, required: tuple[str, ...] = (), max_bytes: int = MAX_CSV_BYTES
) -> dict[str, np.ndarray]:
    """Read a numeric CSV with a header line into named float columns; NaN and missing columns are errors.

    A file larger than ``max_bytes`` (default :data:`MAX_CSV_BYTES`) is refused before it is read.
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise PrecompError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if size > max_bytes:
        raise PrecompError(
            f"{path}: {size / 2**20:.1f} MiB, larger than the {max_bytes / 2**20:.0f} MiB a CSV may have"
            " (split it, or use NPZ)"
        )
    try:
        with open(path, encoding="utf-8") as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": the row count below says it
            header = fh.readline().strip().lstrip("\ufeff")
            names = [h.strip() for h in header.split(",")]
            data = np.loadtxt(fh, delimiter=",", ndmin=2, dtype=float)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise PrecompError(
            f"{path}: not a numeric CSV with a header line ({' '.join(str(exc).split())[:300]})"
        ) from None
    if not header:
        raise PrecompError(f"{path}: not a numeric CSV with a header line (the first line is empty)")
    missing = [c for c in required if c not in names]
    if missing:
        raise PrecompError(f"{path}: missing column(s) {', '.join(missing)} (header is {header[:200]!r})")
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise PrecompError(f"{path}: column(s) {', '.join(duplicated)} appear more than once in the header")
    if data.shape[0] < 2:
        raise PrecompError(f"{path}: needs at least 2 data rows")
    if data.shape[1] != len(names):
        raise PrecompError(f"{path}: {data.shape[1]} values per row but {len(names)} names in the header")
    if not np.all(np.isfinite(data)):
        row, col = np.argwhere(~np.isfinite(data))[0]
        raise PrecompError(f"{path}: NaN or infinite value in column {names[col]} at data row {row + 1}")
    return {name: data[:, i] for i, name in enumerate(names)}


def uniform_rate(t: np.ndarray, what: str, rtol: float = 1e-3) -> float:
    """The sample rate (Hz) of a uniform time column; an error names the first irregular step."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise PrecompError(f"{what}: needs at least 2 time samples")
    with np.errstate(over="ignore", invalid="ignore"):  # huge times: the checks below refuse them
        dt = np.diff(t)
        dt0 = (t[-1] - t[0]) / (t.size - 1)
    if not (dt0 > 0 and math.isfinite(dt0) and math.isfinite(1.0 / dt0)):
        raise PrecompError(f"{what}: time must increase in finite steps")
    bad = np.abs(dt - dt0) > rtol * dt0
    if bad.any():
        k = int(np.argmax(bad))
        raise PrecompError(f"{what}: non-uniform time at row {k + 1}: step {dt[k]:.6g} s, expected {dt0:.6g} s")
    return 1.0 / dt0
