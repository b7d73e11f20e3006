"""A program (:class:`precomp.job.Program`) as a file a controller plays: CSV, NPZ or a position-velocity-time table.

By suffix:

- ``.csv``: ``t_s,x_m,y_m,tool``, one row per sample at the program's rate, the tool flag 0 or 1; numbers in 17
  significant digits, so that the file reads back to the same floating-point positions.
- ``.pvt.csv``: ``t_s,x_m,vx_m_s,y_m,vy_m_s,tool``: per axis position and velocity at each sample, the form of the
  streamed PVT (position-velocity-time) moves of common motion controllers, which interpolate each axis between
  rows by the cubic Hermite polynomial of the two rows' positions and velocities. The velocity is the central
  difference (r[k+1] − r[k−1]) · rate / 2, zero at the first and last sample (the program starts and ends at
  rest): with it the Hermite interpolant of the rows is the Catmull-Rom spline of the samples, which passes
  through every sample and is exact for positions that are locally quadratic in time.
- ``.npz``: arrays ``t`` (N,), ``r`` (N × axes), ``tool`` (N, bool), and ``segments`` and ``meta`` as JSON
  strings (read without pickles).

Every write first checks the program against the machine's limits (:func:`precomp.job.assert_program_within_limits`)
and writes nothing when it fails; files are written atomically. :func:`read_program` reads all three back as
untrusted input: a defect is one :class:`~precomp.errors.PrecompError` line.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.job import Program, Segment, assert_program_within_limits
from precomp.trajectory import MAX_NPZ_BYTES, Limits, Trajectory, read_csv_columns, uniform_rate

FORMATS = (".csv", ".pvt.csv", ".npz")
CSV_COLUMNS = ("t_s", "x_m", "y_m", "tool")
PVT_COLUMNS = ("t_s", "x_m", "vx_m_s", "y_m", "vy_m_s", "tool")
_FMT = "%.17g"


def program_format(path: str | Path) -> str:
    """The export format of ``path`` by its suffix: ``".pvt.csv"``, ``".csv"`` or ``".npz"`` (else PrecompError)."""
    name = Path(path).name.lower()
    for suffix in (".pvt.csv", ".csv", ".npz"):
        if name.endswith(suffix):
            return suffix
    raise PrecompError(f"{path}: unknown program format (use {', '.join(FORMATS)})")


def pvt_velocity(r: np.ndarray, rate_hz: float) -> np.ndarray:
    """Velocity (N × axes, m/s) at each sample of ``r`` (N × axes, m): central differences, zero at both ends."""
    r = np.asarray(r, dtype=float)
    v = np.zeros_like(r)
    if r.shape[0] > 2:
        v[1:-1] = (r[2:] - r[:-2]) * (0.5 * rate_hz)
    return v


def write_program(program: Program, path: str | Path, limits: Limits) -> Path:
    """Write ``program`` by suffix (``.csv``, ``.pvt.csv``, ``.npz``) after checking it against ``limits``.

    Nothing is written when the program breaks a limit (:class:`~precomp.errors.LimitViolation`); returns the path.
    """
    path = Path(path)
    kind = program_format(path)
    if tuple(program.trajectory.axes) != ("x", "y"):
        raise PrecompError(f"{path}: a program file holds axes x, y; this program has {program.trajectory.axes}")
    assert_program_within_limits(program, limits)
    if kind == ".npz":
        _write_npz(program, path)
    else:
        _write_csv(program, path, pvt=kind == ".pvt.csv")
    return path


def _write_csv(program: Program, path: Path, pvt: bool) -> None:
    traj = program.trajectory
    tool = program.tool.astype(float)
    if pvt:
        v = pvt_velocity(traj.r, traj.rate_hz)
        table = np.column_stack([traj.t, traj.r[:, 0], v[:, 0], traj.r[:, 1], v[:, 1], tool])
        header = PVT_COLUMNS
    else:
        table = np.column_stack([traj.t, traj.r, tool])
        header = CSV_COLUMNS
    fmt = [_FMT] * (table.shape[1] - 1) + ["%d"]
    buf = io.StringIO()
    np.savetxt(buf, table, delimiter=",", header=",".join(header), comments="", fmt=fmt)
    with atomic_write(path, "w") as fh:
        fh.write(buf.getvalue())


def _write_npz(program: Program, path: Path) -> None:
    traj = program.trajectory
    meta = {**traj.meta, "axes": list(traj.axes)}
    with atomic_write(path, "wb") as fh:
        np.savez(
            fh,
            t=traj.t,
            r=traj.r,
            tool=program.tool.astype(bool),
            segments=json.dumps([s.to_json() for s in program.segments]),
            meta=json.dumps(meta),
        )


# --------------------------------------------------------------------------- reading


def read_program(path: str | Path) -> Program:
    """A program from a ``.csv``, ``.pvt.csv`` or ``.npz`` that :func:`write_program` wrote (or one like it).

    CSV files carry no segments: they are rebuilt from the tool flag (each run of 1s a contour, numbered in time
    order; the samples between two contours a move, its trailing samples at rest at the next contour's start a
    dwell). A PVT file's velocity columns must be the central differences of its positions (to 1e-6 relative).
    """
    path = Path(path)
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    kind = program_format(path)
    if kind == ".npz":
        return _read_npz(path)
    columns = read_csv_columns(path, required=PVT_COLUMNS if kind == ".pvt.csv" else CSV_COLUMNS)
    t = columns["t_s"]
    rate = uniform_rate(t, str(path))
    r = np.column_stack([columns["x_m"], columns["y_m"]])
    tool = _tool_flags(columns["tool"], path)
    if kind == ".pvt.csv":
        _check_pvt_velocity(columns, r, rate, path)
    traj = Trajectory(r, rate_hz=rate, t0_s=float(t[0]), meta={"source": path.name})
    return Program(traj, tool, segments_from_tool(r, tool))


def _tool_flags(values: np.ndarray, path: Path) -> np.ndarray:
    bad = (values != 0) & (values != 1)
    if bad.any():
        k = int(np.argmax(bad))
        raise PrecompError(f"{path}: the tool column must hold 0 or 1, got {values[k]:g} at data row {k + 1}")
    return values == 1


def _check_pvt_velocity(columns: dict[str, np.ndarray], r: np.ndarray, rate: float, path: Path) -> None:
    expected = pvt_velocity(r, rate)
    for a, name in enumerate(("vx_m_s", "vy_m_s")):
        got = columns[name]
        scale = max(float(np.abs(expected[:, a]).max()), 1e-12)
        bad = np.abs(got - expected[:, a]) > 1e-6 * scale
        if bad.any():
            k = int(np.argmax(bad))
            raise PrecompError(
                f"{path}: {name} at data row {k + 1} is {got[k]:.6g} m/s, not the central difference of the "
                f"positions ({expected[k, a]:.6g} m/s)"
            )


def segments_from_tool(r: np.ndarray, tool: np.ndarray) -> tuple[Segment, ...]:
    """Segments rebuilt from the tool flag: runs of True are contours 0, 1, …; between them a move, then a dwell
    (its trailing samples at the next contour's first position). Leading or trailing samples with the tool off
    belong to the move before the first contour or after the last (numbered like the contour that follows)."""
    n = len(tool)
    edges = np.flatnonzero(np.diff(tool.astype(np.int8))) + 1
    bounds = [0, *edges.tolist(), n]
    segments: list[Segment] = []
    contour = 0
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        if tool[lo]:
            segments.append(Segment("contour", contour, lo, hi))
            contour += 1
            continue
        end = r[hi] if hi < n else r[hi - 1]
        still = np.all(r[lo:hi] == end, axis=1)
        rest = _trailing_true(still)
        if rest < hi - lo:
            segments.append(Segment("move", contour, lo, hi - rest))
        if rest:
            segments.append(Segment("dwell", contour, hi - rest, hi))
    return tuple(segments)


def _trailing_true(mask: np.ndarray) -> int:
    """How many of the last entries of ``mask`` are True."""
    false = np.flatnonzero(~mask)
    return len(mask) if false.size == 0 else len(mask) - 1 - int(false[-1])


def _read_npz(path: Path) -> Program:
    what = f"{path}: not a precomp program NPZ"
    if path.stat().st_size == 0 or not zipfile.is_zipfile(path):
        raise PrecompError(f"{what} (empty, or not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as data:
            unpacked = sum(info.file_size for info in data.zip.infolist())
            if unpacked > MAX_NPZ_BYTES:
                raise PrecompError(f"{what} (its arrays unpack to {unpacked} bytes, more than {MAX_NPZ_BYTES})")
            missing = [k for k in ("t", "r", "tool", "segments", "meta") if k not in data.files]
            if missing:
                raise PrecompError(f"{what} (no array {', '.join(missing)})")
            arrays = {k: data[k] for k in ("t", "r", "tool", "segments", "meta")}
    except PrecompError:
        raise
    except Exception as exc:  # a damaged or foreign archive fails in many ways (zip, zlib, header, pickle refusal)
        raise PrecompError(f"{what} ({type(exc).__name__}: {' '.join(str(exc).split())[:300]})") from None
    t, r = _real(arrays["t"], "t", path), _real(arrays["r"], "r", path)
    if t.ndim != 1 or r.ndim != 2 or r.shape != (t.shape[0], 2):
        raise PrecompError(f"{path}: t must be (N,) and r (N, 2), got {t.shape} and {r.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(r))):
        raise PrecompError(f"{path}: NaN or infinite time or position")
    tool = arrays["tool"]
    if tool.dtype.kind not in "biu" or tool.shape != t.shape:
        raise PrecompError(f"{path}: tool must be N booleans, got {tool.dtype} of shape {tool.shape}")
    meta = _json_string(arrays["meta"], "meta", path)
    segments = _json_string(arrays["segments"], "segments", path)
    if not isinstance(meta, dict) or not isinstance(segments, list):
        raise PrecompError(f"{path}: meta must be a JSON object and segments a JSON list")
    meta.pop("axes", None)
    rate = uniform_rate(t, str(path))
    traj = Trajectory(r, rate_hz=rate, t0_s=float(t[0]), meta=meta)
    where = f"{path}: segments"
    return Program(traj, _tool_flags(tool.astype(float), path), tuple(Segment.from_json(s, where) for s in segments))


def _real(values: np.ndarray, name: str, path: Path) -> np.ndarray:
    if values.dtype.kind not in "iuf":
        raise PrecompError(f"{path}: array {name} holds {values.dtype} values, expected real numbers")
    return values.astype(float)


def _json_string(raw: np.ndarray, name: str, path: Path) -> Any:
    if raw.dtype.kind != "U" or raw.ndim != 0:
        raise PrecompError(f"{path}: {name} must be one JSON string, got {raw.dtype} of shape {raw.shape}")
    try:
        return json.loads(str(raw))
    except (ValueError, RecursionError) as exc:
        raise PrecompError(f"{path}: {name} is not valid JSON ({' '.join(str(exc).split())[:200]})") from None
