"""``precomp learn``: a machine's models in one step: data, the LTI model, both axes' ANNs within a budget, a report.

``learn(out_dir, machine, minutes, budget_s)`` collects the identification data set on a simulated machine (or takes
the folder of runs given, e.g. imported from an external machine's logs with ``precomp import --plan``), identifies
the closed loop's LTI model (``lti.json``), trains ``members`` ANNs per axis within ``budget_s`` of wall-clock time
(``ann_<axis>.pt``, ensemble members ``ann_<axis>_<k>.pt``, ``metadata.json``) and validates the models as
``precomp validate-models`` does: prediction errors on the ANN's validation split and, on machines precomp can
run, on the test parts' baselines (the report, also written as ``validation.json``). Every file is written under a
temporary name and renamed; a data set already in the data folder is resumed.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from precomp._workers import usable_cpus
from precomp.errors import PrecompError
from precomp.excite import ExciteSettings
from precomp.ident.ann import AxisModel, read_runs, save_members, save_models, train_models
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import expand_data_paths, machine_of_runs, model_metadata, read_metadata
from precomp.ident.lti import SubspaceIdentifier
from precomp.ident.validate import geometry_baselines, save_report, validation_split
from precomp.machine import Machine
from precomp.workflows.collect import MANIFEST, check_excitable, collect

#: epochs ``learn`` allows: so many that the wall-clock budget ends the training (ann.toml's 12 epochs of 5 h of
#: data took 21 min per axis for the shipped models; an hour of data gets more epochs in the same time)
BUDGET_EPOCHS = 1000
#: ``progress(message)``: one line on what learn is doing now
Progress = Callable[[str], None]


def learn(
    out_dir: str | Path,
    machine: Machine,
    minutes: float,
    budget_s: float,
    data_dir: str | Path | None = None,
    seed: int = 0,
    workers: int | None = None,
    progress: Progress | None = None,
    bars: bool = False,
    excite: ExciteSettings | None = None,
    members: int = 2,
    order: int | None = None,
    series: bool = False,
) -> dict[str, Any]:
    """Models of ``machine`` in ``out_dir``; returns the identification report.

    ``data_dir`` (default ``out_dir/data``): a complete data set there is used as it is (any machine: it must be
    ``machine``'s); otherwise ``minutes`` of motion are collected into it (resumable), which needs a machine precomp
    can run. ``budget_s``: wall-clock seconds for training both axes (each axis gets the budget divided by the
    axes trained at a time, ``workers``; default: one process per axis, up to the CPUs this process may use, since
    the budget is wall-clock time). ``seed``: the data set's and the training's. ``bars``: tqdm bars.
    ``excite``: the excitation settings of the data collected (default ``excite.toml``'s); resuming a data set
    begun with other settings is refused, a complete one is used as it is. ``members``: networks per axis, from the
    seeds ``seed``, ``seed + 1``, … (an ensemble whose mean the optimizer uses), each within its share of the budget.
    ``order``: the LTI model's state dimension (default: chosen from the data, as ``precomp identify`` chooses it).
    ``series``: the report also holds the part baselines' errors sample by sample (``"series"``, numpy arrays, as
    :func:`precomp.ident.validate.geometry_baselines` gives them; not JSON, not saved).
    """
    if members < 1:
        raise PrecompError(f"learn: need at least one network per axis, got {members}", option="members")
    if not budget_s > 0:
        raise PrecompError(f"learn: the training budget must be positive, got {budget_s} s", option="budget_min")
    check_excitable(machine)  # an XY machine at the models' rate: before minutes of collecting and training
    identifier = SubspaceIdentifier(order=order, progress=False)
    identifier.validate()  # before the data are collected
    if workers is None:
        workers = default_workers(machine)
    out = Path(out_dir)
    data = Path(data_dir) if data_dir is not None else out / "data"
    say = progress or (lambda message: None)
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    if not _complete(data):
        say(f"collecting {minutes:g} min of identification data on {machine.name} into {data}")
        collect(data, minutes, seed=seed, workers=workers, machine=machine, progress=bars, config=excite)
    timing["data_s"] = time.perf_counter() - t0
    paths = expand_data_paths([data], ".mcap")
    runs = read_runs(paths, progress=bars)
    recorded = machine_of_runs(runs)
    if recorded["preset_hash"] not in (None, machine.preset_hash):
        raise PrecompError(
            f"{data}: runs made on machine {recorded['machine']} (hash {recorded['preset_hash']}), not on "
            f"{machine.name} (hash {machine.preset_hash})",
            option="machine",
        )
    t1 = time.perf_counter()
    say(f"identifying the LTI model from {len(runs)} runs")
    lti_report = _identify(identifier, runs, paths, out / "lti.json")
    timing["identify_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    axes = list(runs[0].reference.axes)
    say(f"training {', '.join(axes)} within {budget_s:.0f} s")
    nets = _ensemble_within(runs, axes, budget_s, members, workers, seed, bars, say)
    save_models({a: m[0] for a, m in nets.items()}, out, paths, generation=1, generations=1)
    if members > 1:
        save_members({a: m[1:] for a, m in nets.items()}, out, paths)
    timing["train_s"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    say("validating the models")
    report, kept = _validate(out, machine, paths, bars, series)
    save_report(out, {**report, "machine": {"machine": machine.name, "preset_hash": machine.preset_hash}})
    timing["validate_s"] = time.perf_counter() - t3
    return {
        "models": str(out),
        "data": str(data),
        "machine": {"machine": machine.name, "preset_hash": machine.preset_hash},
        "runs": len(runs),
        "minutes": round(sum(r.reference.duration_s for r in runs) / 60.0, 3),
        "budget_s": budget_s,
        "lti": lti_report,
        "ann": {a: read_metadata(out / "metadata.json")["axes"][a]["validation"] for a in axes},
        "members": members,
        "workers": workers,
        **report,
        "timing_s": {k: round(v, 2) for k, v in timing.items()},
        **({"series": kept} if series else {}),
    }


def default_workers(machine: Machine) -> int:
    """Learn's processes when none are asked for: one per axis of ``machine``, up to the CPUs this process may use."""
    return max(1, min(len(machine.axes), usable_cpus()))


def _train_within(runs: list, axes: list[str], budget_s: float, workers: int, seed: int, bars: bool) -> dict:
    """The axes' models, trained within ``budget_s`` of wall-clock time in all.

    The budget, not a number of epochs, ends the training (``BUDGET_EPOCHS`` is only a bound; early stopping
    still applies), and the learning rate decays over the time share (``ann.toml max_time_s``'s rule).
    In parallel (``workers`` ≥ 2 and several axes) each axis gets the whole budget for its epochs. One after the
    other, each axis gets an equal share of what is left, less the setup time (windows, statistics) the axis
    before it took beyond its share, so that the total keeps to the budget.
    """
    if workers > 1 and len(axes) > 1:
        return train_models(runs, axes, bars, workers, seed=seed, max_time_s=budget_s, epochs=BUDGET_EPOCHS)
    models: dict = {}
    left, setup = budget_s, 0.0
    for i, axis in enumerate(axes):
        share = max(1.0, left / (len(axes) - i) - setup)
        t0 = time.perf_counter()
        models.update(train_models(runs, [axis], bars, 1, seed=seed, max_time_s=share, epochs=BUDGET_EPOCHS))
        took = time.perf_counter() - t0
        setup, left = max(0.0, took - share), left - took
    return models


def _ensemble_within(
    runs: list, axes: list[str], budget_s: float, members: int, workers: int, seed: int, bars: bool, say: Progress
) -> dict[str, list[AxisModel]]:
    """``members`` networks per axis from the seeds ``seed``, ``seed + 1``, …, a round of the axes at a time, each
    round within an equal share of what is left of ``budget_s`` (s) less the time the round before took beyond its
    share (windows, statistics, worker start-up), so that a round that overran shortens the rest and the whole
    keeps to the budget.

    Why several: the optimizer seeks the reference its models predict best, so it finds where a network errs; the
    mean of networks from other seeds errs less there (docs/identification.md, Ensembles), and early stopping ends
    a network's training on an hour of data well before a 20 min budget (docs/results/zoo.md).
    """
    nets: dict[str, list[AxisModel]] = {a: [] for a in axes}
    left, setup = budget_s, 0.0
    for k in range(members):
        share = max(1.0, left / (members - k) - setup)
        if members > 1:
            say(f"network {k + 1} of {members} per axis (seed {seed + k}) within {share:.0f} s")
        t0 = time.perf_counter()
        for axis, model in _train_within(runs, axes, share, workers, seed + k, bars).items():
            nets[axis].append(model)
        took = time.perf_counter() - t0
        setup, left = max(0.0, took - share), left - took
    return nets


def _complete(data: Path) -> bool:
    """Whether ``data`` holds a finished data set (``dataset.json`` says so, as collect and import write it)."""
    manifest = data / MANIFEST
    return manifest.is_file() and bool(read_metadata(manifest).get("complete"))


def _identify(identifier: SubspaceIdentifier, runs: list, paths: list[Path], out: Path) -> dict[str, Any]:
    """Identify with ``identifier``, save and summarise the LTI model: free-run error per axis (µm RMS), its order
    and, where it was chosen from the data, the held-out error of each candidate order."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the fit report lists them
        model = identifier.fit(runs)
    model = model.with_meta(**model_metadata(machine_of_runs(runs), paths))
    model.save(out)
    fit = model.fit_report()
    return {
        "rms_um": {a: f["rms_um"] for a, f in fit.get("fit", {}).items()},
        "order": fit["order"],
        **({"order_selection": fit["order_selection"]} if "order_selection" in fit else {}),
    }


def _validate(
    folder: Path, machine: Machine, paths: list[Path], bars: bool, series: bool
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Both models' errors on the ANN's validation split and, where precomp can run the machine, on the test parts'
    baselines (the keys of ``precomp validate-models --json``); and, with ``series``, the baselines' errors sample by
    sample (else, or on a machine precomp cannot run, empty)."""
    models = ModelBundle.load(folder, machine)
    out: dict[str, Any] = {"validation": validation_split(models, paths, bars)}
    kept: dict[str, Any] = {}
    if machine.can_run:
        geo = geometry_baselines(models, machine, progress=bars, series=series)
        out["geometries_by_amax"], out["parts"] = geo["by_amax"], geo["parts"]
        out.update({"parts_skipped": geo["skipped"]} if "skipped" in geo else {})
        kept = geo.get("series", {})
    return out, kept
