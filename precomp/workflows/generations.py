"""``precomp train``: per-axis models from runs, and the paper's training generations (§3.3.2).

With ``generations`` G > 1, generation g's models optimise random part-like contours that are run on the machine
and added to the data of generation g + 1: the loop optimise → run → retrain, above both :mod:`precomp.ident`
(the models) and :mod:`precomp.optimize` (the optimizer). Settings: ``generations.toml``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from precomp import _config, excite
from precomp._workers import worker_pool
from precomp.errors import PrecompError
from precomp.geometry import Contour
from precomp.ident.ann import load_defaults, read_runs, save_members, save_models, train_models
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import expand_data_paths, machine_info, machine_of_runs
from precomp.logs import write_run
from precomp.machine import load_machine
from precomp.optimize.pipeline import optimize_contour
from precomp.optimize.problem import ContourProblem

CONFIG_PATH = Path(__file__).with_name("generations.toml")


@dataclass(frozen=True)
class GenerationSettings:
    """``generations.toml``: ``contours`` per generation, their circumradius range ``contour_radius_m`` (m) and
    a_max range ``amax_m_s2`` (m/s²), both log-uniform."""

    contours: int
    contour_radius_m: tuple[float, float]
    amax_m_s2: tuple[float, float]

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> GenerationSettings:
        """The settings of ``path`` (default: the package's ``generations.toml``)."""
        return _config.load(cls, path)


def generation_contours(rng: np.random.Generator, limits: Any, cfg: GenerationSettings) -> list[tuple[Contour, float]]:
    """The parts of one generation: random part-like contours (``precomp.excite.random_contour``) with an a_max each.

    Returns ``[(Contour, a_max in m/s²), ...]``; the contours are counter-clockwise and lie in the workspace with
    the excitation's margin.
    """
    margin = excite.load_config().workspace_margin_m
    lo, hi = limits.position_m[:, 0] + margin, limits.position_m[:, 1] - margin
    out = []
    for k in range(int(cfg.contours)):
        radius = float(np.exp(rng.uniform(*np.log(cfg.contour_radius_m))))
        centre = np.array([rng.uniform(lo[i] + radius, hi[i] - radius) for i in range(2)])
        pts = excite.random_contour(rng, centre, radius)[:-1]
        contour = Contour(pts, name=f"contour_{k}")
        if contour.signed_area < 0:
            contour = Contour(pts[::-1], name=f"contour_{k}")
        out.append((contour, float(np.exp(rng.uniform(*np.log(cfg.amax_m_s2))))))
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
    ``models_dir`` at its own a_max and run once. Returns the MCAP files written to ``out_dir`` (deterministic
    for ``seed`` and ``generation``, whatever ``workers``); files already there are kept (a killed run resumes).
    A contour the optimizer cannot solve within the machine's limits is skipped with a warning. ``workers`` > 1
    solves contours in parallel single-threaded processes.
    """
    cfg = config if config is not None else GenerationSettings.load()
    rng = np.random.default_rng(np.random.SeedSequence([seed, generation, 0x6E6]))
    parts = generation_contours(rng, machine.limits, cfg)
    seeds = [int(rng.integers(2**31)) for _ in parts]
    paths = [Path(out_dir) / f"gen{generation}_{k:05d}.mcap" for k in range(len(parts))]
    todo = [
        (str(models_dir), machine.preset, contour, a_max, seeds[k], generation, str(path))
        for k, ((contour, a_max), path) in enumerate(zip(parts, paths, strict=True))
        if not path.exists()
    ]
    bar = tqdm(total=len(todo), desc=f"generation {generation}", file=sys.stderr, disable=not progress)
    if workers > 1 and len(todo) > 1:
        with worker_pool(min(workers, len(todo))) as pool:
            for message in pool.map(_optimize_and_run, todo):
                _report(message, bar)
    else:
        for task in todo:
            _report(_optimize_and_run(task), bar)
    bar.close()
    return [p for p in paths if p.exists()]


def _report(message: str | None, bar: Any) -> None:
    if message:
        print(f"warning: {message}", file=sys.stderr)
    bar.update(1)


_GENERATION_MODELS: dict[tuple[str, str], ModelBundle] = {}


def _optimize_and_run(task: tuple[Any, ...]) -> str | None:
    """Optimise one generation contour, run it and write its log; a message if it was skipped (worker task)."""
    models_dir, preset, contour, a_max, run_seed, generation, path = task
    machine = load_machine(preset)
    key = (str(models_dir), machine.preset_hash)
    if key not in _GENERATION_MODELS:  # once per process, not per contour
        _GENERATION_MODELS[key] = ModelBundle.load(models_dir, machine)
    models = _GENERATION_MODELS[key]
    try:
        problem = ContourProblem.create(contour, machine.limits, a_max, rate_hz=models.rate_hz)
        result = optimize_contour(problem, models)
    except PrecompError as exc:
        return f"generation {generation}, {contour.name} skipped: {exc}"
    run = machine.run(result.reference, seed=run_seed)
    run.meta = {**run.meta, "generation": generation, "excitation": "optimized_contour", "a_max_m_s2": a_max}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_run(run, path)
    return None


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
    **options: Any,
) -> dict[str, Any]:
    """``precomp train``: per-axis models from MCAP runs (files or folders) into ``out_dir``; returns the metadata.

    With ``generations`` G > 1 (the paper's §3.3.2), generation g's models optimise random part-like
    contours (:func:`optimize_and_collect`, ``workers`` processes) that are run on the machine (``preset``,
    default: the one recorded in the runs) and added to the data of generation g + 1; the models of the last
    generation are the result. ``initial_models``: a model folder (with ``lti.json``) that stands for
    generation 1, already trained on ``data``, so that only the later generations are trained.
    ``workers`` > 1 also trains the axes in parallel. ``members`` K > 1: K − 1 more models per axis from the next
    seeds on the last generation's data, written as its ensemble members (:func:`precomp.ident.ann.save_members`).
    """
    if members < 1:
        raise PrecompError(f"ensemble members must be at least 1, got {members}", option="members")
    if generations < 1:
        raise PrecompError(f"training generations must be at least 1, got {generations}", option="generations")
    if initial_models is not None and generations < 2:
        raise PrecompError(
            "initial models stand for generation 1: they need 2 or more generations", option="initial_models"
        )
    paths = expand_data_paths(data, ".mcap")
    out = Path(out_dir)
    meta: dict[str, Any] = {}
    for gen in range(1, generations + 1):
        runs = read_runs(paths, progress)
        recorded = machine_of_runs(runs)
        if preset is not None and recorded["preset_hash"] not in (None, machine_info(preset)["preset_hash"]):
            raise PrecompError(f"the runs were made on preset {recorded['machine']}, not {preset}")
        if gen == 1 and initial_models is not None:
            models_dir = Path(initial_models)
        else:
            models = train_models(runs, axes, progress, workers, **options)
            meta = save_models(models, out, paths, generation=gen, generations=generations)
            models_dir = out
        if gen < generations:
            machine = load_machine(preset or recorded["machine_file"] or recorded["machine"])
            if not machine.can_run:
                raise PrecompError(
                    f"{machine.name} is an external machine: the training generations run parts on the machine",
                    option="generations",
                )
            seed = int(options.get("seed", load_defaults().training.seed))
            gen_dir = out / f"generation_{gen}"
            paths = paths + optimize_and_collect(models_dir, gen_dir, machine, gen, seed, progress, workers=workers)
    if members > 1:
        seed = int(options.pop("seed", load_defaults().training.seed))
        extra = [train_models(runs, axes, progress, workers, seed=seed + k, **options) for k in range(1, members)]
        meta = save_members({a: [m[a] for m in extra] for a in extra[0]}, out, paths)
    return meta
