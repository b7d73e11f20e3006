"""Logs of a plan's references, played on a machine precomp cannot drive, turned into an identification data set.

``import_logs(LOGS, PLAN_DIR, OUT_DIR, columns, units)`` reads each log (CSV: a time column, and per axis the
reference the machine was given and the measured position, in the log's own units and at its own rate), finds its
plan entry (by the entry's file stem in the log's name, ``ref_00003...csv``, else by content), estimates the time
offset between the logged and the planned reference (cross-correlation of their velocities, refined by least
squares on the positions), resamples the logged reference and the measured position onto the planned grid shifted
by that offset, refuses a log whose reference then differs from the planned one, and writes one MCAP run per log
(``run_00003.mcap`` for entry 3: the planned reference and the resampled measured position) and ``dataset.json``,
as ``collect`` does, for ``identify`` and ``train``.

All logs are converted in memory before anything is written; one bad log is one error line and nothing is
written. Settings: ``precomp/logs.toml [plan_import]``. SI inside: positions in m, times in s.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from precomp import __version__
from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.logs import PlanImportSettings, Run, log_config, write_run
from precomp.trajectory import Trajectory, read_csv_columns
from precomp.workflows.collect import FORMAT as DATASET_FORMAT
from precomp.workflows.collect import MANIFEST as DATASET_MANIFEST
from precomp.workflows.collect import run_file
from precomp.workflows.plan import PlanEntry, PlanManifest, Progress, read_plan

#: metres per unit of the position units ``--units`` names (``counts:R`` gives R itself)
POSITION_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}
#: seconds per unit of ``--time-units``
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
_ENTRY_IN_NAME = re.compile(r"ref_(\d{5,})")


@dataclass(frozen=True)
class ColumnMap:
    """Which log column holds what: the time, and per axis the reference and the measured position."""

    t: str
    ref: dict[str, str]
    meas: dict[str, str]

    def spec(self) -> str:
        """The map as a ``--columns`` spec."""
        parts = [f"t={self.t}"] + [f"ref_{a}={c}" for a, c in self.ref.items()]
        return ",".join(parts + [f"meas_{a}={c}" for a, c in self.meas.items()])


@dataclass(frozen=True)
class Units:
    """Metres per position unit, seconds per time unit, and the positions' quantisation step (m; 0 if none)."""

    position_m: float
    time_s: float
    quantum_m: float
    text: str


@dataclass(frozen=True)
class ImportedLog:
    """One log imported: its file, the plan entry it matched (and how), the run file it becomes, the estimated
    offset (s: planned sample k is at log time k / rate + offset_s), the log's mean rate (Hz), the largest
    difference between the logged and the planned reference (m, its axis and planned time in s)."""

    log: Path
    entry: PlanEntry
    matched_by: str
    run_path: Path
    offset_s: float
    log_rate_hz: float
    max_deviation_m: float
    deviation_axis: str
    deviation_t_s: float
    run: Run = field(repr=False, compare=False)

    def summary(self) -> dict[str, Any]:
        """A JSON-ready record of the import (µm, ms)."""
        return {
            "log": str(self.log),
            "entry": self.entry.name,
            "matched_by": self.matched_by,
            "run": str(self.run_path),
            "offset_ms": round(self.offset_s * 1e3, 6),
            "log_rate_hz": round(self.log_rate_hz, 6),
            "max_reference_deviation_um": round(self.max_deviation_m * 1e6, 6),
        }


# --------------------------------------------------------------------------- options


def parse_columns(spec: str | None, axes: tuple[str, ...]) -> ColumnMap:
    """A ``--columns`` spec, ``t=time_s,ref_x=Xcmd,meas_x=Xpos,...``, as a :class:`ColumnMap`.

    Keys: ``t`` and ``ref_<axis>`` / ``meas_<axis>`` for each axis; a key not given keeps its default, the
    layout of ``precomp import FILE``: ``t_s``, ``ref_<axis>_m``, ``meas_<axis>_m``.
    """
    cols: dict[str, str] = {"t": "t_s"}
    for a in axes:
        cols[f"ref_{a}"], cols[f"meas_{a}"] = f"ref_{a}_m", f"meas_{a}_m"
    given: set[str] = set()
    for item in (spec or "").split(","):
        if not item.strip():
            continue
        key, sep, name = (s.strip() for s in item.partition("="))
        if not sep or not name:
            raise PrecompError(f"expected KEY=COLUMN, got {item.strip()!r} (e.g. t=time_s,ref_x=Xcmd,meas_x=Xpos)")
        if key not in cols:
            raise PrecompError(f"unknown key {key!r} (keys: {', '.join(cols)})")
        if key in given:
            raise PrecompError(f"key {key} given twice")
        given.add(key)
        cols[key] = name
    names = list(cols.values())
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise PrecompError(f"column {twice[0]!r} is mapped to more than one key")
    return ColumnMap(cols["t"], {a: cols[f"ref_{a}"] for a in axes}, {a: cols[f"meas_{a}"] for a in axes})


def parse_units(position: str = "m", time: str = "s") -> Units:
    """``--units m|mm|um|counts:R`` (R: metres per count, e.g. ``counts:1e-8``) and ``--time-units s|ms|us``."""
    text = position.strip()
    if text.startswith("counts:"):
        try:
            r = float(text.split(":", 1)[1])
        except ValueError:
            r = math.nan
        if not (r > 0 and math.isfinite(r) and r < 1.0):
            raise PrecompError(f"counts:RESOLUTION needs the metres per count, e.g. counts:1e-8, got {text!r}")
        scale, quantum = r, r
    elif text in POSITION_UNITS:
        scale, quantum = POSITION_UNITS[text], 0.0
    else:
        raise PrecompError(f"unknown position unit {text!r} (use m, mm, um or counts:RESOLUTION in m per count)")
    if time.strip() not in TIME_UNITS:
        raise PrecompError(f"unknown time unit {time!r} (use {', '.join(TIME_UNITS)})")
    return Units(scale, TIME_UNITS[time.strip()], quantum, f"{text}, {time.strip()}")


# --------------------------------------------------------------------------- one log


@dataclass(frozen=True)
class _Log:
    """A log in SI: times (s, increasing), the logged reference and the measured position (N × axes, m)."""

    path: Path
    t: np.ndarray
    ref: np.ndarray
    meas: np.ndarray


def read_log(path: Path, columns: ColumnMap, units: Units) -> _Log:
    """Read a CSV log into SI; a missing column, NaN / inf, or time that does not increase is one error line."""
    if not path.is_file():
        raise PrecompError(f"{path}: no such file")
    if path.suffix.lower() != ".csv":
        raise PrecompError(f"{path}: unknown log format {path.suffix or '(no suffix)'!r} (import --plan reads .csv)")
    data = read_csv_columns(path)
    for key, name in (("t", columns.t), *_axis_keys(columns)):
        if name not in data:
            raise PrecompError(
                f"{path}: no column {name!r} (for {key}; set it with --columns {key}=NAME); "
                f"its columns are {', '.join(data)[:300]}"
            )
    t = data[columns.t] * units.time_s
    steps = np.diff(t)
    if not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0)))
        raise PrecompError(f"{path}: time does not increase at data row {k + 2} ({t[k + 1]:.9g} s after {t[k]:.9g} s)")
    ref = np.column_stack([data[c] for c in columns.ref.values()]) * units.position_m
    meas = np.column_stack([data[c] for c in columns.meas.values()]) * units.position_m
    return _Log(path, t, ref, meas)


def _axis_keys(columns: ColumnMap) -> list[tuple[str, str]]:
    return [(f"ref_{a}", c) for a, c in columns.ref.items()] + [(f"meas_{a}", c) for a, c in columns.meas.items()]


def _interp(t: np.ndarray, tq: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of ``values`` (on ``t``) at ``tq``, holding the ends."""
    return np.column_stack([np.interp(tq, t, values[:, a]) for a in range(values.shape[1])])


def estimate_offset(log: _Log, planned: Trajectory) -> float:
    """The log time (s) of the planned reference's first sample: velocity cross-correlation on the planned rate's
    grid, the peak refined by a parabola, then Gauss-Newton on the squared position difference."""
    from scipy import signal

    rate = planned.rate_hz
    m = int(math.floor((log.t[-1] - log.t[0]) * rate)) + 1
    if m < 3:
        raise PrecompError(f"{log.path}: spans {log.t[-1] - log.t[0]:.4g} s, too short to align")
    grid = log.t[0] + np.arange(m) / rate
    v_log = np.diff(_interp(log.t, grid, log.ref), axis=0)
    v_plan = np.diff(planned.r, axis=0)
    c = sum(signal.correlate(v_log[:, a], v_plan[:, a], mode="full", method="fft") for a in range(v_plan.shape[1]))
    lags = signal.correlation_lags(v_log.shape[0], v_plan.shape[0], mode="full")
    k = int(np.argmax(c))
    shift = float(lags[k])
    if 0 < k < c.size - 1:
        den = c[k - 1] - 2 * c[k] + c[k + 1]
        if den < 0:
            shift += float(np.clip(0.5 * (c[k - 1] - c[k + 1]) / den, -0.5, 0.5))
    offset = log.t[0] + shift / rate
    return _refine_offset(log, planned, offset)


def _refine_offset(log: _Log, planned: Trajectory, offset: float, steps: int = 10) -> float:
    """Gauss-Newton on the offset (s) minimising the squared difference between the logged reference and the
    planned one (linear between its samples, as a controller interpolates the samples it is given) at the log's
    sample times within the planned span; each step at most one sample period."""
    period = planned.dt_s
    for _ in range(steps):
        tp = log.t - offset
        inside = (tp >= 0.0) & (tp <= planned.duration_s)
        if inside.sum() < 3:
            break
        e = log.ref[inside] - _planned_at(planned, tp[inside])
        h = 0.5 * period
        d = (_planned_at(planned, tp[inside] + h) - _planned_at(planned, tp[inside] - h)) / (2 * h)
        dd = float(np.sum(d * d))
        if dd <= 0:
            break
        delta = float(np.clip(-np.sum(e * d) / dd, -period, period))
        offset += delta
        if abs(delta) < 1e-10:
            break
    return offset


def _planned_at(planned: Trajectory, t: np.ndarray) -> np.ndarray:
    """The planned reference at times ``t`` (s from its first sample), linear between samples, at rest outside."""
    return _interp(planned.t - planned.t0_s, t, planned.r)


@dataclass(frozen=True)
class _Aligned:
    """A log aligned to a plan entry: offset (s), largest reference difference (m, axis, planned time in s), and
    what is wrong with its coverage of the planned span (None if nothing)."""

    offset_s: float
    deviation_m: float
    deviation_axis: str
    deviation_t_s: float
    coverage_error: str | None


def align(log: _Log, planned: Trajectory, settings: PlanImportSettings) -> _Aligned:
    """Estimate the offset, check the log covers the planned span without gaps, and compare the references."""
    offset = estimate_offset(log, planned)
    tq = np.arange(planned.n) * planned.dt_s + offset
    step = float(np.median(np.diff(log.t)))
    tol = 0.5 * step
    short_start, short_end = log.t[0] - tq[0], tq[-1] - log.t[-1]
    name = planned.meta.get("plan_entry", "?")
    problem = None
    if short_start > tol or short_end > tol:
        where = "start" if short_start > tol else "end"
        by = max(short_start, short_end)
        problem = (
            f"covers only {max(0.0, short_start):.4f}..{planned.duration_s - max(0.0, short_end):.4f} s of plan "
            f"entry {name} (0..{planned.duration_s:.4f} s; falls short by {by * 1e3:.1f} ms at the {where})"
        )
    else:
        lo, hi = np.searchsorted(log.t, [tq[0], tq[-1]])
        gaps = np.diff(log.t[max(lo - 1, 0) : hi + 1])
        limit = settings.max_gap_periods * planned.dt_s
        if gaps.size and gaps.max() > limit * (1 + 1e-9):
            j = int(np.argmax(gaps)) + max(lo - 1, 0)
            problem = (
                f"has a gap of {gaps.max() * 1e3:.2f} ms at log time {log.t[j]:.4f} s within plan entry {name}, "
                f"longer than the {limit * 1e3:.2f} ms allowed (logs.toml [plan_import] max_gap_periods)"
            )
    tp = log.t - offset
    inside = (tp >= 0.0) & (tp <= planned.duration_s)
    dev = np.abs(log.ref[inside] - _planned_at(planned, tp[inside]))
    if not dev.size:
        return _Aligned(offset, math.inf, planned.axes[0], 0.0, problem or f"holds no sample of plan entry {name}")
    k, a = np.unravel_index(int(np.argmax(dev)), dev.shape)
    return _Aligned(offset, float(dev[k, a]), planned.axes[a], float(tp[inside][k]), problem)


def _resample(t: np.ndarray, tq: np.ndarray, values: np.ndarray, how: str) -> np.ndarray:
    """``values`` (on ``t``) at ``tq``: linear, or a not-a-knot cubic spline; both hold the ends outside ``t``."""
    if how == "linear" or t.size < 4:
        return _interp(t, tq, values)
    from scipy.interpolate import CubicSpline

    return CubicSpline(t, values, axis=0, extrapolate=False)(np.clip(tq, t[0], t[-1]))


# --------------------------------------------------------------------------- matching


def _entry_by_name(path: Path, plan: PlanManifest) -> PlanEntry | None:
    """The entry whose file stem the log's name carries (``ref_00003...``); an error if it names a missing one."""
    found = _ENTRY_IN_NAME.search(path.stem)
    if found is None:
        return None
    entry = plan.entry(int(found.group(1)))
    if entry is None:
        raise PrecompError(
            f"{path}: matches no entry of plan {plan.directory} (its name says ref_{found.group(1)}; the plan has "
            f"ref_{plan.entries[0].index:05d}..ref_{plan.entries[-1].index:05d})"
        )
    return entry


def _convert(
    log: _Log, plan: PlanManifest, units: Units, settings: PlanImportSettings, references: dict[int, Trajectory]
) -> tuple[PlanEntry, str, _Aligned]:
    """Match a log to its plan entry and align it; refused if the reference differs or the log falls short."""
    allowed = settings.reference_match_um * 1e-6 + units.quantum_m
    entry = _entry_by_name(log.path, plan)
    if entry is not None:
        aligned = align(log, _reference(plan, entry, references), settings)
        _check(log.path, entry, aligned, allowed)
        return entry, "name", aligned
    span = log.t[-1] - log.t[0]
    best: tuple[float, PlanEntry, _Aligned] | None = None
    for cand in plan.entries:
        if cand.duration_s > span + 2 * float(np.median(np.diff(log.t))):
            continue
        aligned = align(log, _reference(plan, cand, references), settings)
        if best is None or aligned.deviation_m < best[0]:
            best = (aligned.deviation_m, cand, aligned)
    if best is None or best[0] > allowed:
        near = best is not None and best[0] < math.inf
        closest = f"closest: {best[1].name}, {best[2].deviation_m * 1e6:.1f} µm apart; " if near and best else ""
        raise PrecompError(
            f"{log.path}: matches no entry of plan {plan.directory} ({closest}no entry of at most its "
            f"{span:.2f} s has a reference within {allowed * 1e6:.3g} µm of the logged one; name the log after "
            "its entry, e.g. ref_00003.csv, to see how it differs)"
        )
    _check(log.path, best[1], best[2], allowed)  # the log of this entry, but short of it or with a gap
    return best[1], "content", best[2]


def _reference(plan: PlanManifest, entry: PlanEntry, cache: dict[int, Trajectory]) -> Trajectory:
    if entry.index not in cache:
        cache[entry.index] = plan.reference(entry)
    return cache[entry.index]


def _check(path: Path, entry: PlanEntry, aligned: _Aligned, allowed_m: float) -> None:
    """Refuse a log that falls short of its entry's span, has a gap, or whose reference differs from the plan."""
    if aligned.coverage_error:
        raise PrecompError(f"{path}: {aligned.coverage_error}")
    if aligned.deviation_m > allowed_m:
        raise PrecompError(
            f"{path}: its reference differs from plan entry {entry.name} by up to {aligned.deviation_m * 1e6:.1f} µm "
            f"(axis {aligned.deviation_axis}, t = {aligned.deviation_t_s:.3f} s; allowed {allowed_m * 1e6:.3g} µm)"
        )


# --------------------------------------------------------------------------- the data set


def import_logs(
    logs: list[str | Path],
    plan_dir: str | Path,
    out_dir: str | Path,
    columns: str | ColumnMap | None = None,
    units: str | Units = "m",
    time_units: str = "s",
    progress: Progress | None = None,
    settings: PlanImportSettings | None = None,
) -> list[ImportedLog]:
    """Import the ``logs`` of the plan in ``plan_dir`` into the data set ``out_dir``; returns one record per log.

    ``columns``: a ``--columns`` spec or :class:`ColumnMap` (default ``t_s``, ``ref_<axis>_m``, ``meas_<axis>_m``);
    ``units``: ``m``, ``mm``, ``um``, ``counts:R`` (metres per count) or a :class:`Units`; ``time_units``: ``s``,
    ``ms``, ``us``. ``out_dir`` must be new, empty, or a data set imported from the same plan that lacks these
    entries. Every log is converted before anything is written: on any error nothing is written.
    ``progress(done, total)`` is called after each log is converted.
    """
    cfg = settings if settings is not None else log_config().plan_import
    plan = read_plan(plan_dir)
    cmap = columns if isinstance(columns, ColumnMap) else parse_columns(columns, plan.axes)
    unit = units if isinstance(units, Units) else parse_units(units, time_units)
    out = Path(out_dir)
    paths = [Path(p) for p in logs]
    if not paths:
        raise PrecompError("no logs given")
    existing = _check_out_dir(out, plan)
    references: dict[int, Trajectory] = {}
    imported: list[ImportedLog] = []
    for done, path in enumerate(paths, start=1):
        log = read_log(path, cmap, unit)
        entry, how, aligned = _convert(log, plan, unit, cfg, references)
        for other in imported:
            if other.entry.index == entry.index:
                raise PrecompError(f"{path}: is a log of plan entry {entry.name}, as {other.log} is (one log each)")
        if entry.index in existing:
            raise PrecompError(
                f"{path}: plan entry {entry.name} is already in {out} ({run_file(entry.index)}, from "
                f"{existing[entry.index]})"
            )
        planned = references[entry.index]
        tq = np.arange(planned.n) * planned.dt_s + aligned.offset_s
        measured = _resample(log.t, tq, log.meas, cfg.measured_interpolation)
        run = _run(plan, entry, planned, aligned, measured, log, how, unit)
        rate = (log.t.size - 1) / (log.t[-1] - log.t[0])
        imported.append(
            ImportedLog(
                path,
                entry,
                how,
                out / run_file(entry.index),
                aligned.offset_s,
                float(rate),
                aligned.deviation_m,
                aligned.deviation_axis,
                aligned.deviation_t_s,
                run,
            )
        )
        if progress is not None:
            progress(done, len(paths))
    _write_dataset(out, plan, imported)
    return imported


def _run(
    plan: PlanManifest,
    entry: PlanEntry,
    planned: Trajectory,
    aligned: _Aligned,
    measured: np.ndarray,
    log: _Log,
    how: str,
    units: Units,
) -> Run:
    """The run of one imported log: the planned reference and the measured position on its grid, with the meta
    ``collect`` records (machine, its file and hash, entry index, excitation kind) and the import's own."""
    info = {
        "log": log.path.name,
        "matched_by": how,
        "offset_s": aligned.offset_s,
        "log_rate_hz": float((log.t.size - 1) / (log.t[-1] - log.t[0])),
        "log_samples": int(log.t.size),
        "max_reference_deviation_um": aligned.deviation_m * 1e6,
        "units": units.text,
        "plan_seed": plan.seed,
    }
    meta = {
        "machine": plan.machine,
        "preset_hash": plan.preset_hash,
        "preset": plan.preset,
        "seed": None,  # a real machine's run has no seed; the plan entry's machine_seed is in excitation.json
        "precomp_version": __version__,
        "limiter_recorded": False,
        "dataset_index": entry.index,
        "excitation": entry.kind,
        "import": info,
    }
    source = json.dumps({**vars(entry), "import": info}, sort_keys=True, indent=1).encode()
    reference = planned.with_meta(source=entry.file)
    return Run(reference, measured, np.zeros(planned.n, dtype=bool), meta, ("excitation.json", source))


def _plan_hash(plan: PlanManifest) -> str:
    return hashlib.sha256(json.dumps(plan.to_json(), sort_keys=True).encode()).hexdigest()[:16]


def _check_out_dir(out: Path, plan: PlanManifest) -> dict[int, str]:
    """The entries (index -> log name) already imported into ``out``; a folder holding anything else is refused."""
    if out.exists() and not out.is_dir():
        raise PrecompError(f"{out}: is a file, not a folder")
    if not out.is_dir():
        return {}
    if out.resolve() == plan.directory.resolve():
        raise PrecompError(f"{out}: is the plan's folder; write the data set into another one")
    manifest = out / DATASET_MANIFEST
    if not manifest.is_file():
        others = sorted(p.name for p in out.iterdir())
        if others:
            raise PrecompError(f"{out}: not empty and holds no data set ({', '.join(others[:3])}); use a new folder")
        return {}
    try:
        old = json.loads(manifest.read_text(encoding="utf-8"))
        source = old.get("plan", {}).get("plan_hash") if isinstance(old, dict) else None
    except (OSError, UnicodeDecodeError, ValueError, AttributeError) as exc:
        raise PrecompError(f"{manifest}: unreadable data-set manifest ({exc})") from None
    if source != _plan_hash(plan):
        raise PrecompError(f"{out}: holds a data set not imported from plan {plan.directory}; use a new folder")
    return {int(r["index"]): str(r.get("import", {}).get("log", "?")) for r in old.get("runs", [])}


def _write_dataset(out: Path, plan: PlanManifest, imported: list[ImportedLog]) -> None:
    """Write the runs into a hidden folder in ``out``, move them in, then write ``dataset.json``; on any error
    remove what was written."""
    out.mkdir(parents=True, exist_ok=True)
    old_runs = _old_runs(out)
    tmp = Path(tempfile.mkdtemp(prefix=".import-", dir=out))
    moved: list[Path] = []
    try:
        for item in imported:
            write_run(item.run, tmp / item.run_path.name)
        for item in imported:
            os.replace(tmp / item.run_path.name, item.run_path)
            moved.append(item.run_path)
        runs = old_runs + [_dataset_entry(i) for i in imported]
        runs.sort(key=lambda r: r["index"])
        manifest = {
            "format": DATASET_FORMAT,
            "seed": plan.seed,
            "minutes": plan.minutes,
            "machine": plan.machine,
            "preset_hash": plan.preset_hash,
            "excite_config_hash": plan.excite_config_hash,
            "complete": len(runs) == len(plan.entries),
            "plan": {"directory": str(plan.directory), "plan_hash": _plan_hash(plan), "entries": len(plan.entries)},
            "runs": runs,
            "precomp_version": __version__,
        }
        with atomic_write(out / DATASET_MANIFEST, "w") as fh:
            json.dump(manifest, fh, indent=1)
            fh.write("\n")
    except BaseException:
        for p in moved:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _old_runs(out: Path) -> list[dict[str, Any]]:
    path = out / DATASET_MANIFEST
    return list(json.loads(path.read_text(encoding="utf-8"))["runs"]) if path.is_file() else []


def _dataset_entry(item: ImportedLog) -> dict[str, Any]:
    """The ``dataset.json`` record of an imported run: ``collect``'s keys plus the import's."""
    e = item.entry
    return {
        "index": e.index,
        "file": item.run_path.name,
        "kind": e.kind,
        "duration_s": e.duration_s,
        "trajectory_seed": e.trajectory_seed,
        "machine_seed": e.machine_seed,
        "import": {"log": item.log.name, **{k: v for k, v in item.summary().items() if k not in ("log", "run")}},
    }


__all__ = [
    "ColumnMap",
    "ImportedLog",
    "Units",
    "estimate_offset",
    "import_logs",
    "parse_columns",
    "parse_units",
    "read_log",
]
