"""``precomp validate-models``: the per-sample errors behind its tables, and the figure drawn from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from precomp.ident.io import default_models_dir
from precomp.ident.validate import validate_models


@pytest.fixture(scope="module")
def report() -> dict:
    """The shipped models' report with the part baselines' errors sample by sample."""
    return validate_models(default_models_dir(), progress=False, series=True)


def test_the_series_are_the_errors_the_tables_summarise(report: dict) -> None:
    series = report["series"]
    assert set(series) == set(report["parts"])
    for part, by_key in series.items():
        assert set(by_key) == set(report["parts"][part])
        for key, cell in by_key.items():
            n = cell["t_s"].size
            assert cell["speed_m_s"].shape == (n,) and np.all(cell["speed_m_s"] >= 0) and cell["speed_m_s"].max() > 0
            assert cell["limited"].shape == (n,) and cell["limited"].dtype == bool
            # a baseline starts with a velocity step, which the machine's setpoint limiter turns into a ramp
            assert cell["limited"][:5].any() and not cell["limited"].all()
            for model in ("ann", "lti"):
                assert cell[model].shape == (n, 2)
                for i, axis in enumerate(("x", "y")):
                    table = report["parts"][part][key][model][axis]
                    assert np.std(cell[model][:, i]) * 1e6 == pytest.approx(table["std_um"], rel=1e-9)
                    assert np.mean(cell[model][:, i]) * 1e6 == pytest.approx(table["mean_um"], rel=1e-9, abs=1e-9)


def test_the_figure_is_drawn_with_and_without_curves_or_baselines(report: dict, tmp_path: Path) -> None:
    from precomp.plots import plot_model_errors

    series = report["series"]
    curves = {"x": [[[0, 5.0, 6.0], [1, 4.0, 5.5]]], "y": [[]]}  # y: a network without a recorded curve
    tables = {k: v for k, v in report.items() if k != "series"}
    external = {k: v for k, v in tables.items() if k not in ("parts", "geometries_by_amax")}  # learn's, on one
    for name, shown, kept, drawn in (("full.png", tables, series, curves), ("external.svg", external, {}, {})):
        plot_model_errors(shown, kept, drawn, tmp_path / name, title="test")
    assert (tmp_path / "full.png").read_bytes()[:4] == b"\x89PNG"
    assert b"<svg" in (tmp_path / "external.svg").read_bytes()[:2000]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["external.svg", "full.png"]  # no temporary left behind


def test_test_parts_that_do_not_fit_a_small_workspace_are_skipped_with_why() -> None:
    """A 60 x 50 mm stage cannot trace the 150 mm airfoil: its models are measured on the letters, and the report
    says why the airfoil is missing instead of failing after the whole of `learn`."""
    from types import SimpleNamespace

    from precomp.ident.validate import validation_parts
    from precomp.trajectory import Limits

    small = SimpleNamespace(limits=Limits.from_values([[0.0, 0.06], [0.0, 0.05]], 0.3, 8.0))
    fits, skipped = validation_parts(small)
    assert set(skipped) == {"airfoil"} and "larger than the workspace" in skipped["airfoil"]
    assert {"letter_r", "letter_u"} <= set(fits)
    assert all(np.all(p.outer.points >= 0.0) and np.all(p.outer.points[:, 0] <= 0.06) for p in fits.values())
    fits, skipped = validation_parts(SimpleNamespace(limits=Limits.from_values([[-0.2, 0.2], [-0.2, 0.2]], 1.0, 40.0)))
    assert skipped == {} and "airfoil" in fits


def test_repeats_split_the_error_into_the_machines_scatter_and_the_models_own(report: dict) -> None:
    """--repeats R: the first run's tables stay as they were; the scatter is each run minus the mean run, scaled to
    one run's, and each model is measured against the mean run, as recomputed here from the runs themselves."""
    from precomp.ident.bundle import ModelBundle
    from precomp.ident.validate import REPEAT_SEED_STEP, baseline_runs

    repeated = validate_models(default_models_dir(), progress=False, repeats=3)
    assert repeated["parts"] == report["parts"] and repeated["geometries_by_amax"] == report["geometries_by_amax"]
    assert repeated["repeatability"]["runs"] == 3 and set(repeated["repeatability"]["by_amax"]) == {"1", "3"}
    machine, models = ModelBundle.load_with_machine(default_models_dir(), None, require_lti=False)
    scatter: list[np.ndarray] = []
    ann: list[np.ndarray] = []
    for _, key, seen, run in baseline_runs(machine, progress=False):
        if key != "1":
            continue
        seed = run.meta["seed"]
        runs = np.stack([run.measured] + [machine.run(run.reference, seed=seed + i * REPEAT_SEED_STEP).measured
                                          for i in (1, 2)])  # fmt: skip
        scatter.append((runs - runs.mean(axis=0)).reshape(-1, 2) * np.sqrt(3 / 2))
        ann.append(models.predict(seen)["ann"] - runs.mean(axis=0))
    table = repeated["repeatability"]["by_amax"]["1"]
    for i, axis in enumerate(("x", "y")):
        assert table["scatter"][axis]["std_um"] == pytest.approx(np.concatenate(scatter)[:, i].std() * 1e6, rel=1e-9)
        assert table["ann"][axis]["std_um"] == pytest.approx(np.concatenate(ann)[:, i].std() * 1e6, rel=1e-9)
        assert 0.5 < table["scatter"][axis]["std_um"] < report["geometries"]["ann"][axis]["std_um"]
    assert "repeatability" not in report  # one run: no such section


def test_on_a_machine_that_repeats_itself_the_scatter_is_nil_and_the_mean_run_is_the_run() -> None:
    from precomp.ident.bundle import ModelBundle
    from precomp.ident.validate import geometry_baselines
    from precomp.machine.presets import load_preset
    from precomp.machine.simulated_stage import SimulatedStage, preset_without

    _, models = ModelBundle.load_with_machine(default_models_dir(), None, require_lti=False)
    exact = SimulatedStage(preset_without(load_preset("xy_linear_motor"), "variation"))
    geo = geometry_baselines(models, exact, progress=False, repeats=2)
    for key, table in geo["repeatability"].items():
        for axis in ("x", "y"):
            assert table["scatter"][axis]["std_um"] < 1e-9
            assert table["ann"][axis]["std_um"] == pytest.approx(geo["by_amax"][key]["ann"][axis]["std_um"], rel=1e-9)


def test_validate_models_repeats_prints_the_split_and_refuses_zero_runs(capsys) -> None:
    from precomp.cli import main

    assert main(["validate-models", "--repeats", "0", "--no-progress"]) == 2
    assert "--repeats" in capsys.readouterr().err
    assert main(["validate-models", "--repeats", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "a_max 1, each run 2 times:" in out and "machine's run-to-run scatter: x: std" in out
    assert "ann against the mean run" in out
