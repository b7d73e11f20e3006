"""Identification data sets: a deterministic plan of excitation runs, executed on a machine, one MCAP per run.

``collect(DIR, minutes, seed)`` writes ``DIR/run_00000.mcap``, ... and ``DIR/dataset.json``.
The plan (kind and duration of each run, and each run's seeds) depends only on ``seed``, the
excitation config and ``minutes``; a longer data set with the same seed extends a shorter one.
Every file is written under a temporary name and renamed when complete, so an interrupted
collect leaves only whole runs under their final names; running it again keeps those and makes
the rest.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import sys
from concurrent.futures import FIRST_COMPLETED, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp import __version__, excite
from precomp._files import atomic_write
from precomp._workers import worker_pool
from precomp.errors import PrecompError
from precomp.excite import ExciteSettings, load_config
from precomp.logs import write_run
from precomp.machine import load_machine
from precomp.machine.presets import DEFAULT_PRESET
from precomp.trajectory import DEFAULT_RATE_HZ

if TYPE_CHECKING:
    from precomp.machine.base import Machine

MANIFEST = "dataset.json"
FORMAT = "precomp-dataset/1"
_PLAN_STREAM = 0x5EED  # separates the plan's random stream from the runs' (seed, index) streams

# machines built inside a worker process, by preset name
_MACHINES: dict[str, Machine] = {}


def run_file(index: int) -> str:
    """File name of run ``index``."""
    return f"run_{index:05d}.mcap"


def make_plan(minutes: float, seed: int, config: ExciteSettings | None = None) -> list[dict[str, Any]]:
    """The runs of a data set of at least ``minutes`` of motion: index, file, kind, duration (s) and seeds.

    Run i's trajectory and machine seeds are derived from (seed, i) alone, so plans for the same
    seed agree on every run they share.
    """

    cfg = config if config is not None else load_config()
    if not (minutes > 0 and np.isfinite(minutes)):
        raise PrecompError(f"collect: the data set's minutes must be positive, got {minutes}", option="minutes")
    pc = cfg.plan
    random_below = pc.random_fraction
    timelaw_below = random_below + pc.timelaw_fraction
    rng = np.random.default_rng(np.random.SeedSequence([seed, _PLAN_STREAM]))
    plan: list[dict[str, Any]] = []
    total = 0.0
    while total < minutes * 60.0:
        index = len(plan)
        u = rng.random()
        kind = "random" if u < random_below else "timelaw" if u < timelaw_below else "shapes"
        duration = round(float(rng.uniform(*pc.run_duration_s)), 3)
        traj_seed, machine_seed = (int(x) for x in np.random.SeedSequence([seed, index]).generate_state(2))
        plan.append(
            {
                "index": index,
                "file": run_file(index),
                "kind": kind,
                "duration_s": duration,
                "trajectory_seed": traj_seed,
                "machine_seed": machine_seed,
            }
        )
        total += duration
    return plan


def recipe_hash(config: ExciteSettings) -> str:
    """The excitation recipe's hash: the settings and the reference rate (the same JSON as when excite.toml held
    ``rate_hz``, so data sets made then can still be resumed)."""
    recipe = {"rate_hz": DEFAULT_RATE_HZ, **dataclasses.asdict(config)}
    return hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()[:16]


def _get_machine(spec: str | Machine) -> Machine:
    """The machine for a spec: a preset name/path (built once per process) or a Machine instance."""
    if not isinstance(spec, str):
        return spec
    if spec not in _MACHINES:
        _MACHINES[spec] = load_machine(spec)
    return _MACHINES[spec]


def check_excitable(machine: Machine) -> None:
    """Refuse a machine the excitation cannot move: it draws XY motions (two axes) at 400 Hz, the models' rate."""
    if len(machine.axes) != 2:
        raise PrecompError(
            f"{machine.name} has axes {', '.join(machine.axes)}: the identification excitation is made for two-axis "
            "(XY) machines",
            option="machine",
        )
    rate = machine.rate_hz
    if abs(rate - DEFAULT_RATE_HZ) > 1e-9 * DEFAULT_RATE_HZ:
        raise PrecompError(
            f"{machine.name} takes references at {rate:g} Hz; the excitation (and the models identified from it) "
            f"is made at {DEFAULT_RATE_HZ:g} Hz",
            option="machine",
        )


def make_reference(entry: dict[str, Any], machine: Machine, config: ExciteSettings | None = None) -> Any:
    """The excitation trajectory of one plan entry, within ``machine``'s limits."""
    rng = np.random.default_rng(entry["trajectory_seed"])
    make = {"random": excite.random_trajectory, "shapes": excite.shapes, "timelaw": excite.timelaw_shapes}[
        entry["kind"]
    ]
    return make(rng, entry["duration_s"], machine.limits, config)


def run_entry(spec: str | Machine, entry: dict[str, Any], out_dir: str, config: ExciteSettings | None) -> float:
    """Make, run and log one plan entry (in a worker); returns the seconds of motion logged."""
    cfg = config if config is not None else load_config()
    machine = _get_machine(spec)
    reference = make_reference(entry, machine, cfg)
    run = machine.run(reference, seed=entry["machine_seed"])
    # the preset itself travels with every data-set run, so that a log describes its machine alone
    run.meta = {"preset": machine.preset, **run.meta, "dataset_index": entry["index"], "excitation": entry["kind"]}
    excitation = {**entry, "trajectory_meta": reference.meta}
    run.source = ("excitation.json", json.dumps(excitation, sort_keys=True, indent=1).encode())
    write_run(run, Path(out_dir) / entry["file"], preview_max_rate_hz=cfg.plan.preview_rate_hz)
    return reference.duration_s


def collect(
    out_dir: str | Path,
    minutes: float,
    seed: int = 0,
    workers: int = 1,
    machine: str | Machine | None = None,
    progress: bool = True,
    config: ExciteSettings | None = None,
) -> list[Path]:
    """Collect an identification data set of at least ``minutes`` of motion into ``out_dir``; returns the run files.

    ``machine`` is a preset name or path (default: the default preset; built inside each worker)
    or a :class:`~precomp.machine.base.Machine` (sent to the workers). Runs already in
    ``out_dir`` are kept; a directory holding a data set made with another seed, machine or
    excitation config is refused. ``config``: the excitation settings (default: ``excite.toml``'s; change some
    with ``load_config().with_plan(...)`` / ``with_random`` / ``with_shapes``).
    """

    cfg = config if config is not None else load_config()
    spec: str | Machine = machine if machine is not None else DEFAULT_PRESET
    m = _get_machine(spec)
    check_excitable(m)
    if not getattr(m, "can_run", True):
        raise PrecompError(
            f"{m.name} is a machine precomp cannot drive: write its experiments with `precomp excite`, play them "
            "and bring the logs back with `precomp import LOG... --plan DIR`",
            option="machine",
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = make_plan(minutes, seed, cfg)
    manifest = {
        "format": FORMAT,
        "seed": seed,
        "minutes": minutes,
        "machine": m.name,
        "preset_hash": m.preset_hash,
        "excite_config_hash": recipe_hash(cfg),
        "complete": False,
        "runs": plan,
    }
    _check_existing(out, manifest)
    _remove_stale_parts(out)
    _write_manifest(out, manifest)
    todo = [e for e in plan if not (out / e["file"]).is_file()]
    total_s = sum(e["duration_s"] for e in plan)
    done_s = total_s - sum(e["duration_s"] for e in todo)
    with _MotionBar(total_s, done_s, progress) as bar:
        if workers <= 1:
            for entry in todo:
                run_entry(m, entry, str(out), cfg)
                bar.advance(entry["duration_s"])
        else:
            _run_parallel(spec, todo, out, cfg, workers, bar)
    manifest["complete"] = True
    _write_manifest(out, manifest)
    return [out / e["file"] for e in plan]


def _run_parallel(
    spec: str | Machine, todo: list[dict[str, Any]], out: Path, cfg: ExciteSettings, workers: int, bar: Any
) -> None:
    """The runs of ``todo`` on ``workers`` processes; on any error or Ctrl-C the workers stop and no half file stays."""
    try:
        with worker_pool(workers) as pool:
            pending = {pool.submit(run_entry, spec, e, str(out), cfg): e for e in todo}
            try:
                while pending:
                    finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        entry = pending.pop(fut)
                        fut.result()  # re-raises a worker's error
                        bar.advance(entry["duration_s"])
            except BaseException:
                for fut in pending:
                    fut.cancel()
                raise
    except BaseException:
        _remove_stale_parts(out)  # a worker stopped in the middle of a write leaves its temporary file
        raise


def _check_existing(out: Path, manifest: dict[str, Any]) -> None:
    """Refuse to mix data sets: an existing manifest must have the same seed, machine and config."""
    path = out / MANIFEST
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise PrecompError(f"{path}: unreadable data-set manifest ({exc})") from None
    for key in ("seed", "preset_hash", "excite_config_hash"):
        if old.get(key) != manifest[key]:
            raise PrecompError(
                f"{out}: holds a data set made with {key} = {old.get(key)!r}, not {manifest[key]!r}; "
                "use another directory"
            )


def _remove_stale_parts(out: Path) -> None:
    """Delete temporary files a killed collect left behind (hidden ``.run_*.part``)."""
    for p in out.glob(".run_*.mcap.*.part"):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def _write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    with atomic_write(out / MANIFEST, "w") as fh:
        json.dump({**manifest, "precomp_version": __version__}, fh, indent=1)
        fh.write("\n")


class _MotionBar:
    """A tqdm bar over the plan's seconds of motion, shown in whole seconds (the runs' durations are not)."""

    def __init__(self, total_s: float, done_s: float, enabled: bool) -> None:
        from tqdm import tqdm

        self._total = math.ceil(total_s - 1e-9)
        self._done_s = done_s
        self._bar = tqdm(
            total=self._total,
            initial=min(self._total, round(done_s)),
            unit="s",
            desc="collect (s of motion)",
            file=sys.stderr,
            disable=not enabled,
            dynamic_ncols=True,
        )

    def advance(self, seconds: float) -> None:
        """Count ``seconds`` more of motion logged."""
        self._done_s += seconds
        self._bar.update(min(self._total, round(self._done_s)) - self._bar.n)

    def __enter__(self) -> _MotionBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.close()
