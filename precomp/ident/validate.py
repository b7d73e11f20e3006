"""Prediction errors of the shipped models, the paper's Table 2a (``precomp validate-models``).

(a) on the ANN's validation split (the whole runs it held out; needs the data), and (b) on the
baselines of the five test geometries at the paper's times, run on the simulated stage. Errors are
prediction minus measurement, reported as mean and standard deviation in µm per axis. With ``repeats``
each baseline is run that many times: the machine's run-to-run scatter, which no model can predict, and each
model's error against the mean of the runs, which is the model's own.
"""

from __future__ import annotations

import functools
import hashlib
import json
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from precomp import _config
from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.geometry import bundled_geometry, load_part
from precomp.ident.ann import read_runs
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import expand_data_paths
from precomp.machine import setpoints
from precomp.trajectory import baseline

CONFIG_PATH = Path(__file__).with_name("validate.toml")
# The report validate-models (and learn) leave beside the models they measured; optimize prints its part errors.
REPORT_FILE = "validation.json"


@dataclass(frozen=True)
class GeometriesSettings:
    """``validate.toml [geometries]``: the a_max values (m/s²), each test part's baseline time (s) per a_max, the
    first machine run's seed, and whether the models see the limited setpoints."""

    amax_m_s2: tuple[float, ...]
    times_s: dict[str, list[float]]
    seed: int
    use_limited_setpoints: bool


@dataclass(frozen=True)
class ValidationSettings:
    """All of ``validate.toml``."""

    geometries: GeometriesSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> ValidationSettings:
        """The settings of ``path`` (default: the package's ``validate.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        geo = self.geometries
        for part, times in geo.times_s.items():
            if len(times) != len(geo.amax_m_s2) or not all(t > 0 for t in times):
                raise PrecompError(
                    f"validate.toml [geometries.times_s] {part}: need one positive time per a_max, got {times}"
                )


@functools.cache
def _default_config() -> ValidationSettings:
    return ValidationSettings.load()


def load_config(path: str | Path | None = None) -> ValidationSettings:
    """The settings of ``validate.toml`` (read once), or of another file of its layout."""
    return _default_config() if path is None else ValidationSettings.load(path)


def error_stats(errors_m: np.ndarray) -> dict[str, float]:
    """``{"mean_um", "std_um"}`` of prediction errors given in m."""
    e = np.asarray(errors_m, dtype=float)
    return {"mean_um": float(e.mean() * 1e6), "std_um": float(e.std() * 1e6)}


def _table(errors: dict[str, list[np.ndarray]], axes: Sequence[str]) -> dict[str, Any]:
    """Per model and axis, the stats of the pooled errors (lists of N × axes arrays)."""
    table: dict[str, Any] = {}
    for model, parts in errors.items():
        pooled = np.concatenate(parts, axis=0)
        table[model] = {a: error_stats(pooled[:, j]) for j, a in enumerate(axes)}
    return table


def validation_split(
    models: ModelBundle, data: Sequence[str | Path], progress: bool = True, config: ValidationSettings | None = None
) -> dict[str, Any]:
    """(a): both models on the runs the ANN held out for validation (found by file name in ``data``).

    With ``use_limited_setpoints`` the models see each run's setpoints after the machine's limiter
    (:func:`precomp.machine.setpoints`), as the ANN was trained; runs where the limiter never acted are unchanged.
    """

    limited = (config if config is not None else load_config()).geometries.use_limited_setpoints

    names = set(models.ann[models.axes[0]].validation_.get("runs", []))
    paths = [p for p in expand_data_paths(data, ".mcap") if p.name in names]
    if not paths:
        raise PrecompError("none of the ANN's validation runs is in the given data")
    errors: dict[str, list[np.ndarray]] = {}
    for run in read_runs(paths, progress):
        for model, pred in models.predict(setpoints(run) if limited else run.reference.r).items():
            errors.setdefault(model, []).append(pred - run.measured)
    return _table(errors, models.axes)


def validation_parts(machine: Any, config: ValidationSettings | None = None) -> tuple[dict[str, Any], dict[str, str]]:
    """The test parts of the config placed in ``machine``'s workspace (name → Part), and those that do not fit it
    (name → why, one line): a small stage cannot trace the 150 mm airfoil, and its models are measured on the rest."""
    cfg = (config if config is not None else load_config()).geometries
    fits, skipped = {}, {}
    for name in cfg.times_s:
        path = bundled_geometry(name)
        if path is None:
            raise PrecompError(f"bundled geometry {name} not found")
        try:
            fits[name] = load_part(path, limits=machine.limits)
        except PrecompError as err:
            skipped[name] = str(err)
    return fits, skipped


def baseline_runs(
    machine: Any, config: ValidationSettings | None = None, progress: bool = True, parts: dict[str, Any] | None = None
) -> Iterator[tuple[str, str, np.ndarray, Any]]:
    """(b)'s cells: ``(part, a_max key, setpoints N × axes (m), Run)`` for each test part that fits the machine's
    workspace (:func:`validation_parts`, or the ``parts`` given from it) and a_max of the config.

    Each part's baseline at the paper's time runs on ``machine`` with a fixed seed per cell; the setpoints are
    what the closed loop saw (after the machine's limiter, with ``use_limited_setpoints``), the models' input.
    """
    from tqdm import tqdm

    cfg = (config if config is not None else load_config()).geometries
    amaxes = [float(a) for a in cfg.amax_m_s2]
    parts = parts if parts is not None else validation_parts(machine, config)[0]
    names = list(cfg.times_s)
    cells = [(k, name, j) for k, name in enumerate(names) if name in parts for j in range(len(amaxes))]
    for k, name, j in tqdm(cells, desc="geometries", file=sys.stderr, disable=not progress):
        ref = baseline(parts[name].outer, float(cfg.times_s[name][j]))
        run = machine.run(ref, seed=int(cfg.seed) + 10 * k + j)
        seen = machine.limit(ref)[0] if cfg.use_limited_setpoints and hasattr(machine, "limit") else ref.r
        yield name, f"{amaxes[j]:g}", seen, run


#: seed offset of a baseline's repeated runs: run i (1, 2, ...) of a cell uses the cell's seed + i × this
REPEAT_SEED_STEP = 1000


def geometry_baselines(
    models: ModelBundle,
    machine: Any,
    config: ValidationSettings | None = None,
    progress: bool = True,
    series: bool = False,
    repeats: int = 1,
) -> dict[str, Any]:
    """(b): both models on the baselines of the test parts at the paper's times, run on ``machine``.

    Returns ``{"by_amax": {"1": table, "3": table}, "parts": {name: {"1": table, ...}}}`` where a table
    is ``{model: {axis: {"mean_um", "std_um"}}}``; "by_amax" pools the five parts (those that fit the workspace:
    ``"skipped"`` names the others, each with why; none fits: ``by_amax`` is empty). With ``series`` also
    ``"series": {name: {"1": {"t_s", "speed_m_s", "limited", model: error N × axes (m)}}}``, the errors sample by
    sample with the setpoints' path speed and where the machine's setpoint limiter acted (numpy arrays, for
    :func:`precomp.plots.plot_model_errors`; not JSON). With ``repeats`` ≥ 2 each baseline also runs with
    ``repeats`` − 1 more seeds (the cell's + i · :data:`REPEAT_SEED_STEP`), and ``"repeatability": {"1": table,
    ...}`` pools per a_max the machine's run-to-run ``"scatter"`` (each run minus the mean run, times
    √(R / (R − 1)) so that it estimates one run's) and each model's error against the mean run; the tables above
    stay those of the first run.
    """
    pooled: dict[str, dict[str, list[np.ndarray]]] = {}
    repeated: dict[str, dict[str, list[np.ndarray]]] = {}
    per_part: dict[str, Any] = {}
    kept: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    parts, skipped = validation_parts(machine, config)
    for name, key, seen, run in baseline_runs(machine, config, progress, parts):
        predicted = models.predict(seen)
        errors = {model: pred - run.measured for model, pred in predicted.items()}
        per_part.setdefault(name, {})[key] = _table({m: [e] for m, e in errors.items()}, models.axes)
        for model, e in errors.items():
            pooled.setdefault(key, {}).setdefault(model, []).append(e)
        if repeats >= 2:
            for model, errs in _against_mean_run(machine, run, predicted, repeats).items():
                repeated.setdefault(key, {}).setdefault(model, []).append(errs)
        if series:
            speed = np.linalg.norm(np.diff(seen, axis=0, prepend=seen[:1]), axis=1) * run.reference.rate_hz
            cell = {"t_s": run.reference.t, "speed_m_s": speed, "limited": run.limiter}
            kept.setdefault(name, {})[key] = {**cell, **errors}
    out = {"by_amax": {key: _table(errs, models.axes) for key, errs in pooled.items()}, "parts": per_part}
    out.update({"repeatability": {k: _table(e, models.axes) for k, e in repeated.items()}} if repeats >= 2 else {})
    out.update({"skipped": skipped} if skipped else {})
    return {**out, "series": kept} if series else out


def _against_mean_run(machine: Any, run: Any, predicted: dict[str, np.ndarray], repeats: int) -> dict[str, np.ndarray]:
    """``run``'s reference run ``repeats`` times in all (``run`` the first): ``{"scatter": (R·N) × axes, model:
    N × axes}`` (m), each run minus the mean run scaled to one run's scatter, each model's prediction minus the
    mean run."""
    seed = int(run.meta["seed"])
    outputs = [run.measured] + [
        machine.run(run.reference, seed=seed + i * REPEAT_SEED_STEP).measured for i in range(1, repeats)
    ]
    stack = np.stack(outputs)
    mean = stack.mean(axis=0)
    scatter = (stack - mean).reshape(-1, stack.shape[2]) * np.sqrt(repeats / (repeats - 1))
    return {"scatter": scatter, **{model: pred - mean for model, pred in predicted.items()}}


def validate_models(
    models_dir: str | Path,
    machine: Any = None,
    data: Sequence[str | Path] | None = None,
    progress: bool = True,
    series: bool = False,
    repeats: int = 1,
) -> dict[str, Any]:
    """Table 2a: ``{"validation": {"lti", "ann"}, "geometries": {"lti", "ann"}, ...}`` (µm per axis).

    ``machine``: a Machine or a machine name/file (default: the machine the models were made for). "validation" needs
    ``data`` (the folders the models were trained from); without it the ANN's figures recorded at
    training time are given and the LTI's are null. "geometries" is a_max 1 (the paper's headline
    column); "geometries_by_amax" and "parts" hold every cell. ``series``: also the part baselines' errors sample by
    sample (:func:`geometry_baselines`' ``"series"``, not JSON). ``repeats`` ≥ 2: also ``"repeatability": {"runs",
    "by_amax"}``, the machine's run-to-run scatter on the baselines and each model's error against their mean run.
    """
    if repeats < 1:
        raise PrecompError(f"need at least 1 run per baseline, got {repeats}", option="repeats")
    folder = Path(models_dir)
    machine, models = ModelBundle.load_with_machine(folder, machine, require_lti=False)
    if not machine.can_run:
        raise PrecompError(
            f"{machine.name} is an external machine: validate-models runs the test parts' baselines on the machine;"
            " import runs of them and use `precomp evaluate`",
            option="machine",
        )
    if data:
        validation = validation_split(models, data, progress)
    else:
        validation = {
            "ann": {a: {k: m.validation_[k] for k in ("mean_um", "std_um")} for a, m in models.ann.items()},
            "lti": None,
        }
    geo = geometry_baselines(models, machine, progress=progress, series=series, repeats=repeats)
    first = next(iter(geo["by_amax"]), None)
    report = {
        "validation": validation,
        "geometries": geo["by_amax"][first] if first is not None else None,
        "geometries_by_amax": geo["by_amax"],
        "parts": geo["parts"],
        **({"repeatability": {"runs": repeats, "by_amax": geo["repeatability"]}} if repeats >= 2 else {}),
        **({"parts_skipped": geo["skipped"]} if "skipped" in geo else {}),
        "machine": {"machine": machine.name, "preset_hash": machine.preset_hash},
    }
    return {**report, "series": geo["series"]} if series else report


def models_fingerprint(folder: str | Path) -> str:
    """A hash of a model folder's ``metadata.json`` (which records every network's checksum) and ``lti.json``:
    a saved report belongs to the models whose fingerprint it records."""
    digest = hashlib.sha256()
    for name in ("metadata.json", "lti.json"):
        path = Path(folder) / name
        digest.update(path.read_bytes() if path.is_file() else b"")
    return digest.hexdigest()[:16]


def save_report(folder: str | Path, report: dict[str, Any]) -> Path:
    """Write ``report`` (:func:`validate_models`'s) as ``folder/validation.json`` with the models' fingerprint."""
    path = Path(folder) / REPORT_FILE
    with atomic_write(path, "w") as fh:
        json.dump({"models_fingerprint": models_fingerprint(folder), "report": report}, fh, indent=1)
        fh.write("\n")
    return path


def saved_report(folder: str | Path) -> dict[str, Any] | None:
    """The report saved beside the models in ``folder``, or None where there is none, it cannot be read, or it was
    made for other models (retrained since: its fingerprint differs)."""
    path = Path(folder) / REPORT_FILE
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(saved, dict) or saved.get("models_fingerprint") != models_fingerprint(folder):
        return None
    report = saved.get("report")
    return report if isinstance(report, dict) else None


def baseline_errors_um(report: dict[str, Any], a_max_m_s2: float) -> tuple[float, dict[str, float]] | None:
    """From a saved report: the a_max (m/s²) of its part baselines nearest ``a_max_m_s2`` and the ANN's error std
    there per axis (µm); None where the report has no part baselines (an external machine's models)."""
    cells = report.get("geometries_by_amax")
    if not isinstance(cells, dict):
        return None
    found = []
    for key, cell in cells.items():
        try:
            a = float(key)
            stds = {axis: float(v["std_um"]) for axis, v in cell["ann"].items()}
        except (TypeError, ValueError, KeyError, AttributeError):
            continue
        found.append((abs(np.log(a / a_max_m_s2)) if a > 0 else np.inf, a, stds))
    if not found:
        return None
    _, a, stds = min(found, key=lambda f: f[0])
    return a, stds
