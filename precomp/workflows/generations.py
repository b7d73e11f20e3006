"""``precomp train``: per-axis models from runs, and the paper's training generations (§3.3.2).

With ``generations`` G > 1, generation g's models optimise random part-like contours that are run on the machine
and added to the data of generation g + 1: the loop optimise → run → retrain, above both :mod:`precomp.ident`
(the models) and :mod:`precomp.optimize` (the optimizer). Settings: ``generations.toml``.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from precomp import _config, excite
from precomp._files import atomic_write
from precomp._workers import worker_pool
from precomp.errors import PrecompError
from precomp.geometry import Contour
from precomp.ident.ann import (
    AxisModel,
    axis_series,
    load_defaults,
    read_runs,
    save_members,
    save_models,
    split_runs,
    train_models,
)
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import expand_data_paths, machine_info, machine_of_runs, read_metadata, write_metadata
from precomp.logs import read_run, write_run
from precomp.machine import load_machine
from precomp.optimize.pipeline import optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.trajectory import Trajectory, check_limits

CONFIG_PATH = Path(__file__).with_name("generations.toml")


@dataclass(frozen=True)
class PerturbSettings:
    """``generations.toml [perturb]``: ``copies`` perturbed runs of each optimised reference, the per-axis RMS
    ``rms_m`` (m) and Gaussian width ``width_s`` (s) of their smooth corrections, both log-uniform ranges."""

    copies: int
    rms_m: tuple[float, float]
    width_s: tuple[float, float]


@dataclass(frozen=True)
class FurtherSettings:
    """``generations.toml [further]``: how the networks are trained further after a generation: ``epochs`` from
    learning rate ``lr``, a seeded ``replay_fraction`` of the data's training runs, every generation run counted
    ``repeat`` times."""

    epochs: int
    lr: float
    replay_fraction: float
    repeat: int


@dataclass(frozen=True)
class GenerationSettings:
    """``generations.toml``: ``contours`` per generation, their circumradius range ``contour_radius_m`` (m) and
    a_max range ``amax_m_s2`` (m/s²), both log-uniform, the share ``rectilinear_fraction`` of them with
    axis-parallel edges; the perturbed copies (``perturb``) and the further training (``further``)."""

    contours: int
    contour_radius_m: tuple[float, float]
    amax_m_s2: tuple[float, float]
    rectilinear_fraction: float
    perturb: PerturbSettings
    further: FurtherSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> GenerationSettings:
        """The settings of ``path`` (default: the package's ``generations.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        pt, fu = self.perturb, self.further
        ranges = (self.contour_radius_m, self.amax_m_s2, pt.rms_m, pt.width_s)
        if self.contours < 1 or pt.copies < 0 or fu.epochs < 1 or fu.repeat < 1:
            raise PrecompError("generations.toml: need contours >= 1, copies >= 0, epochs >= 1 and repeat >= 1")
        if any(not 0 < lo <= hi for lo, hi in ranges) or fu.lr <= 0 or not 0 < fu.replay_fraction <= 1:
            raise PrecompError("generations.toml: ranges need 0 < lo <= hi, lr > 0 and 0 < replay_fraction <= 1")
        if not 0 <= self.rectilinear_fraction <= 1:
            raise PrecompError("generations.toml: rectilinear_fraction must lie in [0, 1]")

    def with_changes(self, **changes: Any) -> GenerationSettings:
        """A copy with top-level keys changed (e.g. ``contours=2``), checked like the file."""
        out = _config.replace(self, "generations.toml", **changes)
        out.validate()
        return out


def generation_contours(rng: np.random.Generator, limits: Any, cfg: GenerationSettings) -> list[tuple[Contour, float]]:
    """The parts of one generation: random part-like contours (``precomp.excite.random_contour``, or with the share
    ``rectilinear_fraction`` ``precomp.excite.rectilinear_contour``: axis-parallel edges, so that at each corner an
    axis starts from rest) with an a_max each.

    Returns ``[(Contour, a_max in m/s²), ...]``; the contours are counter-clockwise and lie in the workspace with
    the excitation's margin.
    """
    margin = excite.load_config().workspace_margin_m
    lo, hi = limits.position_m[:, 0] + margin, limits.position_m[:, 1] - margin
    out = []
    for k in range(int(cfg.contours)):
        radius = excite.log_uniform(rng, cfg.contour_radius_m)
        centre = np.array([rng.uniform(lo[i] + radius, hi[i] - radius) for i in range(2)])
        # no draw at all when the share is 0: the contours of settings without rectilinear ones stay as they were
        rectilinear = cfg.rectilinear_fraction > 0 and rng.random() < cfg.rectilinear_fraction
        make = excite.rectilinear_contour if rectilinear else excite.random_contour
        pts = make(rng, centre, radius)[:-1]
        contour = Contour(pts, name=f"contour_{k}")
        if contour.signed_area < 0:
            contour = Contour(pts[::-1], name=f"contour_{k}")
        out.append((contour, excite.log_uniform(rng, cfg.amax_m_s2)))
    return out


def optimize_and_collect(
    models_dir: Path,
    out_dir: Path,
    machine: Any,
    generation: int,
    seed: int,
    progress: bool = True,
    config: GenerationSettings | None = None,
    workers: int = 1,
) -> list[Path]:
    """The paper's §3.3.2 exploitation data: parts optimised with the current models, run on the machine.

    Each of the generation's random part-like contours is optimised (stage 1 + stage 2) with the models in
    ``models_dir`` at its own a_max and run once, then ``[perturb] copies`` times more with smooth random
    corrections added (each copy checked against the machine's limits, each run with a seed of its own).
    Returns the MCAP files in ``out_dir`` (``gen<G>_<k>.mcap`` and ``gen<G>_<k>_p<j>.mcap``; deterministic for
    ``seed`` and ``generation``, whatever ``workers``); files already there are kept (a killed run resumes). A
    contour the optimizer cannot solve within the machine's limits is skipped with a warning. ``workers`` > 1
    solves contours in parallel single-threaded processes.
    """
    cfg = config if config is not None else GenerationSettings.load()
    rng = np.random.default_rng(np.random.SeedSequence([seed, generation, 0x6E6]))
    parts = generation_contours(rng, machine.limits, cfg)
    seeds = [int(rng.integers(2**31)) for _ in parts]
    files = [_contour_files(Path(out_dir), generation, k, cfg.perturb.copies) for k in range(len(parts))]
    todo = [
        (str(models_dir), machine.preset, contour, a_max, seeds[k], generation, [str(f) for f in files[k]], cfg.perturb)
        for k, (contour, a_max) in enumerate(parts)
        if not all(f.exists() for f in files[k])
    ]
    bar = tqdm(total=len(todo), desc=f"generation {generation}", file=sys.stderr, disable=not progress)
    if workers > 1 and len(todo) > 1:
        with worker_pool(min(workers, len(todo))) as pool:
            for messages in pool.map(_optimize_and_run, todo):
                _report(messages, bar)
    else:
        for task in todo:
            _report(_optimize_and_run(task), bar)
    bar.close()
    return [f for fs in files for f in fs if f.exists()]


def _contour_files(out_dir: Path, generation: int, k: int, copies: int) -> list[Path]:
    """Contour ``k``'s run files: the optimised reference's, then its perturbed copies'."""
    stem = f"gen{generation}_{k:05d}"
    return [out_dir / f"{stem}.mcap"] + [out_dir / f"{stem}_p{j}.mcap" for j in range(copies)]


def _report(messages: list[str], bar: Any) -> None:
    for message in messages:
        print(f"warning: {message}", file=sys.stderr)
    bar.update(1)


_GENERATION_MODELS: dict[tuple[str, str], ModelBundle] = {}


def _optimize_and_run(task: tuple[Any, ...]) -> list[str]:
    """Optimise one generation contour, run it and its perturbed copies, write their logs; the messages of what
    was skipped (worker task)."""
    models_dir, preset, contour, a_max, run_seed, generation, paths, perturb = task
    machine = load_machine(preset)
    key = (str(models_dir), machine.preset_hash)
    if key not in _GENERATION_MODELS:  # once per process, not per contour
        _GENERATION_MODELS[key] = ModelBundle.load(models_dir, machine)
    models = _GENERATION_MODELS[key]
    where = f"generation {generation}, {contour.name}"
    try:
        problem = ContourProblem.create(contour, machine.limits, a_max, rate_hz=models.rate_hz)
        reference = optimize_contour(problem, models).reference
    except PrecompError as exc:
        return [f"{where} skipped: {exc}"]
    messages = []
    for j, path in enumerate(paths):
        if Path(path).exists():
            continue
        rng = np.random.default_rng(np.random.SeedSequence([run_seed, j]))
        ref, meta = reference, {"excitation": "optimized_contour"}
        if j > 0:
            ref, meta = _perturbed(rng, reference, perturb)
            violations = check_limits(ref, machine.limits)
            if violations:
                messages.append(f"{where}, copy {j}: skipped, {violations[0].describe()}")
                continue
        run = machine.run(ref, seed=int(rng.integers(2**31)) if j > 0 else run_seed)
        run.meta = {**run.meta, **meta, "generation": generation, "a_max_m_s2": a_max}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_run(run, path)
    return messages


def _perturbed(rng: np.random.Generator, reference: Trajectory, cfg: PerturbSettings) -> tuple[Trajectory, dict]:
    """``reference`` plus a smooth random correction per axis (RMS and width drawn from ``cfg``), and its record."""
    rms = excite.log_uniform(rng, cfg.rms_m)
    width_samples = excite.log_uniform(rng, cfg.width_s) * reference.rate_hz
    correction = excite.smooth_noise(rng, len(reference.r), width_samples, rms)
    ref = Trajectory(reference.r + correction, rate_hz=reference.rate_hz, axes=reference.axes)
    return ref, {
        "excitation": "optimized_contour_perturbed",
        "perturb_rms_m": rms,
        "perturb_width_s": width_samples / reference.rate_hz,
    }


def train(
    data: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    axes: Sequence[str] | None = None,
    generations: int = 1,
    preset: str | None = None,
    progress: bool = True,
    workers: int = 1,
    initial_models: str | os.PathLike | None = None,
    members: int = 1,
    config: GenerationSettings | None = None,
    **options: Any,
) -> dict[str, Any]:
    """``precomp train``: per-axis models from MCAP runs (files or folders) into ``out_dir``; returns the metadata.

    Generation 1 trains ``members`` networks per axis from the seeds SEED, SEED + 1, … (K > 1: the folder's
    ensemble, its mean used by the optimizer) unless ``initial_models`` (a model folder with ``lti.json``,
    already trained on ``data``) stands for it. With ``generations`` G > 1 (the paper's §3.3.2), generation g's
    models optimise random part-like contours (:func:`optimize_and_collect`, ``workers`` processes) that are run
    on the machine (``preset``, default: the one recorded in the runs), and every network is trained further
    on the data plus all generation runs so far (:func:`train_further`); the last generation's are the result.
    ``workers`` > 1 also trains the axes in parallel. ``config``: the generations' settings (default
    ``generations.toml``).
    """
    if members < 1:
        raise PrecompError(f"ensemble members must be at least 1, got {members}", option="members")
    if generations < 1:
        raise PrecompError(f"training generations must be at least 1, got {generations}", option="generations")
    if initial_models is not None and generations < 2:
        raise PrecompError(
            "initial models stand for generation 1: they need 2 or more generations", option="initial_models"
        )
    if initial_models is not None and members > 1:
        raise PrecompError(
            "the initial models' folder brings its own ensemble members: --members is for generation 1's training",
            option="members",
        )
    cfg = config if config is not None else GenerationSettings.load()
    paths = expand_data_paths(data, ".mcap")
    out = Path(out_dir)
    runs = read_runs(paths, progress)
    recorded = machine_of_runs(runs)
    if preset is not None and recorded["preset_hash"] not in (None, machine_info(preset)["preset_hash"]):
        raise PrecompError(f"the runs were made on preset {recorded['machine']}, not {preset}")
    seed = int(options.pop("seed", load_defaults().training.seed))
    lti = (Path(initial_models) if initial_models is not None else out) / "lti.json"
    machine = load_machine(preset or recorded["machine_file"] or recorded["machine"]) if generations > 1 else None
    if machine is not None:  # checked before generation 1's training, not an hour into it
        if not machine.can_run:
            raise PrecompError(
                f"{machine.name} is an external machine: the training generations run parts on the machine",
                option="generations",
            )
        if not lti.is_file():
            raise PrecompError(
                f"{lti}: no LTI model: the training generations optimise parts, which needs the LTI model in the "
                "output folder (precomp identify DATA -o DIR/lti.json) or in --initial-models",
                option="generations",
            )
    meta: dict[str, Any] = {}
    if initial_models is not None:
        models_dir = Path(initial_models)
    else:
        models_dir = _generation_dir(out, 1, generations)
        models = train_models(runs, axes, progress, workers, seed=seed, **options)
        meta = save_models(models, models_dir, paths, generation=1, generations=1)
        if members > 1:
            extra = [train_models(runs, axes, progress, workers, seed=seed + k, **options) for k in range(1, members)]
            meta = save_members({a: [m[a] for m in extra] for a in extra[0]}, models_dir, paths)
    del runs  # the workers read what they need
    generation_paths: list[Path] = []
    for gen in range(2, generations + 1):
        _carry(lti, models_dir)  # stage 1 of the generation's contours needs it beside the networks
        runs_dir = out / f"generation_{gen - 1}"
        generation_paths += optimize_and_collect(models_dir, runs_dir, machine, gen - 1, seed, progress, cfg, workers)
        target = _generation_dir(out, gen, generations)
        meta = train_further(models_dir, target, paths, generation_paths, gen, cfg.further, workers, progress)
        _carry(lti, target)
        models_dir = target
    if generations > 1:  # which contours and corrections the generations were made of, for the folder's record
        meta["generation_settings"] = dataclasses.asdict(cfg)
        write_metadata(out / "metadata.json", meta)
    return meta


def _generation_dir(out: Path, generation: int, generations: int) -> Path:
    """Where generation ``generation``'s models go: ``out`` for the last, ``out/models_generation_<g>`` before it
    (kept, so that the generations can be compared and a killed run loses only the generation it was in)."""
    return out if generation == generations else out / f"models_generation_{generation}"


def _carry(lti: Path, folder: Path) -> None:
    """A copy of the LTI model file ``lti`` in ``folder`` where it has none."""
    if (folder / "lti.json").is_file():
        return
    with atomic_write(folder / "lti.json", "wb") as fh:
        fh.write(lti.read_bytes())


def train_further(
    models_dir: Path,
    out_dir: Path,
    data_paths: Sequence[Path],
    generation_paths: Sequence[Path],
    generation: int,
    cfg: FurtherSettings,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Generation ``generation``'s networks: every network of ``models_dir`` (each axis, each ensemble member)
    trained further on ``data_paths`` and ``generation_paths`` (:meth:`AxisModel.fit_further`), written to
    ``out_dir`` with ``metadata.json`` last; returns the metadata.

    Each network keeps its own validation runs of the data (its seed's split) and holds out a fixed share of the
    generation contours (``val_fraction`` of them by a hash of the contour's name, so that a contour stays on its
    side in every generation); early stopping watches both.
    """
    meta = read_metadata(Path(models_dir) / "metadata.json")
    tasks = [
        (axis, str(models_dir), [entry] + list(entry.get("members", [])), [str(p) for p in data_paths],
         [str(p) for p in generation_paths], cfg, generation, progress)
        for axis, entry in meta["axes"].items()
    ]  # fmt: skip
    if progress:
        print(f"generation {generation}: training {len(tasks)} axes further", file=sys.stderr)
    if workers > 1 and len(tasks) > 1:
        with worker_pool(min(workers, len(tasks))) as pool:
            results = list(pool.map(_further_axis, tasks))
    else:
        results = [_further_axis(task) for task in tasks]
    trained = {task[0]: [AxisModel.from_state(s) for s in states] for task, states in zip(tasks, results, strict=True)}
    all_paths = list(data_paths) + list(generation_paths)
    first = {axis: models[0] for axis, models in trained.items()}
    out = save_models(first, out_dir, all_paths, generation=generation, generations=generation)
    if any(len(ms) > 1 for ms in trained.values()):
        out = save_members({a: ms[1:] for a, ms in trained.items()}, out_dir, all_paths)
    return out


def _further_axis(task: tuple[Any, ...]) -> list[dict[str, Any]]:
    """One axis's networks trained further, as :meth:`AxisModel.state` dicts (worker task)."""
    axis, models_dir, entries, data_paths, generation_paths, cfg, generation, progress = task
    data = [Path(p) for p in data_paths]
    gens = [Path(p) for p in generation_paths]
    read: dict[tuple[Path, float, bool], tuple[np.ndarray, np.ndarray]] = {}  # each log read once for all members

    def pairs(paths: list[Path], m: AxisModel) -> list[tuple[np.ndarray, np.ndarray]]:
        for p in paths:
            if (p, m.rate_hz, m.limited_setpoints) not in read:
                read[p, m.rate_hz, m.limited_setpoints] = axis_series(read_run(p), axis, m.rate_hz, m.limited_setpoints)
        return [read[p, m.rate_hz, m.limited_setpoints] for p in paths]

    states = []
    for entry in entries:
        model = AxisModel.load(Path(models_dir) / entry["file"], axis=axis, checksum=entry["checksum"])
        model.progress = progress
        train_idx, val_idx = split_runs(len(data), model.val_fraction, model.seed)
        rng = np.random.default_rng(np.random.SeedSequence([model.seed, generation]))
        replay = [data[k] for k in train_idx if rng.random() < cfg.replay_fraction]
        held = [_held_out(p, model.val_fraction) for p in gens]
        gen_train = pairs([p for p, h in zip(gens, held, strict=True) if not h], model)
        gen_val = pairs([p for p, h in zip(gens, held, strict=True) if h], model)
        data_val = pairs([data[k] for k in val_idx], model)
        record = model.fit_further(
            pairs(replay, model) + gen_train * cfg.repeat,
            data_val + gen_val,
            cfg.epochs,
            cfg.lr,
            report={"data_validation": data_val, "generation_validation": gen_val},
        )
        after = record["error_after"]["data_validation"]
        model.validation_.update({k: after[k] for k in ("mean_um", "std_um", "rms_um")})
        model.meta.setdefault("further_training", []).append({"generation": generation, **record})
        states.append(model.state())
    return states


def _held_out(path: Path, fraction: float) -> bool:
    """Whether a generation run's contour is held out for validation: a fixed hash of ``gen<G>_<k>``."""
    stem = path.stem.split("_p")[0]
    return zlib.crc32(stem.encode()) % 1000 < round(1000 * fraction)
