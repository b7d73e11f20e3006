"""Identification experiments for a machine precomp cannot drive: the excitation plan as reference files.

``write_plan(machine, minutes, seed, DIR)`` writes the references of the same excitation plan as ``collect``
(:func:`precomp.workflows.collect.make_plan` / :func:`~precomp.workflows.collect.make_reference`, within the
machine's limits and workspace) as ``DIR/ref_00000.csv`` ... (``t_s,x_m,y_m``, full precision, so a reference
read back is the planned one bit for bit) and ``DIR/plan.json`` (format ``precomp-plan/1``: the machine, its file,
the seed, the excitation settings' hash and, per entry, its file's sha256). The user plays each file on the machine
and logs it; :func:`precomp.workflows.import_logs.import_logs` turns the logs back into a data set.

Every file is written under a temporary name and renamed, ``plan.json`` last; writing the same plan into a folder
that holds it (or an interrupted write of it) again completes it, a folder holding anything else is refused.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp import __version__
from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.excite import ExciteSettings, load_config
from precomp.machine.presets import preset_hash
from precomp.trajectory import MAX_CSV_BYTES, Trajectory, read_csv_columns, uniform_rate
from precomp.workflows.collect import check_excitable, make_plan, make_reference, recipe_hash

if TYPE_CHECKING:
    from precomp.machine.base import Machine

PLAN_MANIFEST = "plan.json"
PLAN_FORMAT = "precomp-plan/1"
MAX_PLAN_BYTES = 16 * 2**20  # the largest plan.json read (a week of motion is ~2000 entries, ~0.5 MB)
_REF_NAME = re.compile(r"^ref_(\d{5,})\.csv$")

#: ``progress(done, total)``: entries (or logs) finished so far
Progress = Callable[[int, int], None]


def ref_file(index: int) -> str:
    """File name of the reference of plan entry ``index``."""
    return f"ref_{index:05d}.csv"


@dataclass(frozen=True)
class PlanEntry:
    """One reference of a plan: its index and file, excitation kind, duration (s), samples, seeds and sha256."""

    index: int
    file: str
    kind: str
    duration_s: float
    samples: int
    trajectory_seed: int
    machine_seed: int
    sha256: str

    @property
    def name(self) -> str:
        """The entry's name in messages: its file's stem, ``ref_00003``."""
        return Path(self.file).stem


@dataclass(frozen=True)
class PlanManifest:
    """A plan on disk: where it is, the machine it is for (name, file hash, the file as a dict, axes, reference
    rate in Hz), the seed, minutes and excitation settings' hash it was made with, and its entries."""

    directory: Path
    machine: str
    preset_hash: str
    preset: dict[str, Any]
    axes: tuple[str, ...]
    rate_hz: float
    seed: int
    minutes: float
    excite_config_hash: str
    entries: tuple[PlanEntry, ...]

    @property
    def duration_s(self) -> float:
        """Seconds of motion of all entries."""
        return float(sum(e.duration_s for e in self.entries))

    def entry(self, index: int) -> PlanEntry | None:
        """The entry of that index, or None."""
        return next((e for e in self.entries if e.index == index), None)

    def reference(self, entry: PlanEntry) -> Trajectory:
        """The planned reference of ``entry``, read from its file; refused if the file changed since it was
        planned (sha256) or is not the plan's grid."""
        path = self.directory / entry.file
        try:
            data = path.read_bytes() if path.stat().st_size <= MAX_CSV_BYTES else b""
        except OSError as exc:
            raise PrecompError(f"{path}: cannot read plan reference ({exc.strerror or exc})") from None
        if hashlib.sha256(data).hexdigest() != entry.sha256:
            raise PrecompError(f"{path}: changed since the plan was written (sha256 differs from {PLAN_MANIFEST})")
        cols = read_csv_columns(path, required=("t_s", *(f"{a}_m" for a in self.axes)))
        t = cols["t_s"]
        rate = uniform_rate(t, str(path))
        if t.size != entry.samples or abs(rate - self.rate_hz) > 1e-6 * self.rate_hz:
            raise PrecompError(
                f"{path}: {t.size} samples at {rate:g} Hz, the plan says {entry.samples} at {self.rate_hz:g} Hz"
            )
        r = np.column_stack([cols[f"{a}_m"] for a in self.axes])
        return Trajectory(r, rate_hz=self.rate_hz, t0_s=float(t[0]), axes=self.axes, meta={"plan_entry": entry.name})

    def to_json(self) -> dict[str, Any]:
        """The ``plan.json`` object."""
        return {
            "format": PLAN_FORMAT,
            "machine": self.machine,
            "preset_hash": self.preset_hash,
            "preset": self.preset,
            "axes": list(self.axes),
            "rate_hz": self.rate_hz,
            "seed": self.seed,
            "minutes": self.minutes,
            "excite_config_hash": self.excite_config_hash,
            "entries": [vars(e) for e in self.entries],
        }

    def identity(self) -> dict[str, Any]:
        """What makes two plans the same plan: machine file hash, rate, seed, minutes and excitation settings."""
        keys = ("preset_hash", "rate_hz", "seed", "minutes", "excite_config_hash")
        return {k: getattr(self, k) for k in keys}


def reference_csv(traj: Trajectory) -> bytes:
    """The CSV text of a reference, ``t_s,<axis>_m,...``, every value with 17 significant digits (exact)."""
    buf = io.StringIO()
    header = ",".join(("t_s", *(f"{a}_m" for a in traj.axes)))
    np.savetxt(buf, np.column_stack([traj.t, traj.r]), delimiter=",", header=header, comments="", fmt="%.17g")
    return buf.getvalue().encode()


def write_plan(
    machine: Machine,
    minutes: float,
    seed: int,
    out_dir: str | Path,
    progress: Progress | None = None,
    config: ExciteSettings | None = None,
) -> PlanManifest:
    """Write the excitation plan of at least ``minutes`` of motion for ``machine`` into ``out_dir``.

    The references are those :func:`~precomp.workflows.collect.collect` would run with the same seed and
    excitation settings (``config``, default ``excite.toml``'s), within the machine's limits and workspace, on the
    machine's reference rate (which must be the excitation's 400 Hz). ``progress(done, total)`` is called after
    each entry. Returns the plan; refuses a folder that holds another plan or other files.
    """
    cfg = config if config is not None else load_config()
    check_excitable(machine)  # two axes, the excitation's rate
    rate = machine.rate_hz
    out = Path(out_dir)
    plan = make_plan(minutes, seed, cfg)
    references = [make_reference(entry, machine, cfg) for entry in plan]
    entries = []
    for entry, ref in zip(plan, references, strict=True):
        machine.check(ref)  # the workspace and the rate: a plan precomp writes is one the machine takes
        entries.append(
            PlanEntry(
                index=entry["index"],
                file=ref_file(entry["index"]),
                kind=entry["kind"],
                duration_s=round(ref.duration_s, 9),
                samples=ref.n,
                trajectory_seed=entry["trajectory_seed"],
                machine_seed=entry["machine_seed"],
                sha256=hashlib.sha256(reference_csv(ref)).hexdigest(),
            )
        )
    manifest = PlanManifest(
        directory=out,
        machine=machine.name,
        preset_hash=machine.preset_hash,
        preset=machine.preset,
        axes=tuple(machine.axes),
        rate_hz=rate,
        seed=int(seed),
        minutes=float(minutes),
        excite_config_hash=recipe_hash(cfg),
        entries=tuple(entries),
    )
    _check_plan_dir(out, manifest)
    for done, (entry, ref) in enumerate(zip(entries, references, strict=True), start=1):
        path = out / entry.file
        if not (path.is_file() and _sha256(path) == entry.sha256):
            with atomic_write(path, "wb") as fh:
                fh.write(reference_csv(ref))
        if progress is not None:
            progress(done, len(entries))
    with atomic_write(out / PLAN_MANIFEST, "w") as fh:
        json.dump({**manifest.to_json(), "precomp_version": __version__}, fh, indent=1)
        fh.write("\n")
    return manifest


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_plan_dir(out: Path, manifest: PlanManifest) -> None:
    """Refuse a folder that holds another plan, or files that are not a plan's (a file where the folder goes)."""
    if out.exists() and not out.is_dir():
        raise PrecompError(f"{out}: is a file, not a folder")
    if not out.is_dir():
        return
    if (out / PLAN_MANIFEST).is_file():
        old = read_plan(out)
        for key, value in manifest.identity().items():
            if old.identity()[key] != value:
                raise PrecompError(
                    f"{out}: holds a plan made with {key} = {old.identity()[key]!r}, not {value!r}; use another folder"
                )
        return
    others = sorted(p.name for p in out.iterdir() if not (_REF_NAME.match(p.name) or p.name.startswith(".ref_")))
    if others:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        raise PrecompError(f"{out}: not empty and holds no plan ({shown}); write the plan into a new folder")


def read_plan(plan_dir: str | Path) -> PlanManifest:
    """The plan in ``plan_dir`` (its ``plan.json``), checked: format, machine file hash, entries."""
    d = Path(plan_dir)
    path = d / PLAN_MANIFEST
    if not d.is_dir():
        raise PrecompError(f"{d}: no such plan folder")
    if not path.is_file():
        raise PrecompError(f"{d}: holds no {PLAN_MANIFEST} (not a plan written by `precomp excite`)")
    if path.stat().st_size > MAX_PLAN_BYTES:
        raise PrecompError(f"{path}: larger than the {MAX_PLAN_BYTES / 2**20:.0f} MiB a plan may have")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise PrecompError(f"{path}: unreadable plan ({' '.join(str(exc).split())[:200]})") from None
    if not isinstance(obj, dict) or obj.get("format") != PLAN_FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else None
        raise PrecompError(f"{path}: not a precomp plan (format {got!r}, expected {PLAN_FORMAT!r})")
    try:
        return _manifest_of(d, obj)
    except (KeyError, TypeError, ValueError) as exc:
        raise PrecompError(f"{path}: corrupt plan ({type(exc).__name__}: {exc})") from None


def _manifest_of(d: Path, obj: dict[str, Any]) -> PlanManifest:
    """The manifest of a parsed ``plan.json``; KeyError / TypeError / ValueError on a malformed one."""
    preset = obj["preset"]
    if not isinstance(preset, dict) or preset_hash(preset) != obj["preset_hash"]:
        raise ValueError("its machine file does not match its preset_hash")
    rate = float(obj["rate_hz"])
    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"rate_hz {rate}")
    entries = []
    for e in obj["entries"]:
        entry = PlanEntry(
            index=int(e["index"]),
            file=str(e["file"]),
            kind=str(e["kind"]),
            duration_s=float(e["duration_s"]),
            samples=int(e["samples"]),
            trajectory_seed=int(e["trajectory_seed"]),
            machine_seed=int(e["machine_seed"]),
            sha256=str(e["sha256"]),
        )
        if entry.file != ref_file(entry.index):
            raise ValueError(f"entry {entry.index} names file {entry.file!r}")
        entries.append(entry)
    if len({e.index for e in entries}) != len(entries):
        raise ValueError("two entries share an index")
    return PlanManifest(
        directory=d,
        machine=str(obj["machine"]),
        preset_hash=str(obj["preset_hash"]),
        preset=preset,
        axes=tuple(str(a) for a in obj["axes"]),
        rate_hz=rate,
        seed=int(obj["seed"]),
        minutes=float(obj["minutes"]),
        excite_config_hash=str(obj["excite_config_hash"]),
        entries=tuple(entries),
    )
