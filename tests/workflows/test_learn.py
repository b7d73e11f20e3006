"""``precomp learn``: data, LTI model, both ANNs within the budget and the error report, in one command."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest

from precomp.cli import main
from precomp.ident.bundle import ModelBundle

BUDGET_MIN = 0.25  # 15 s for both axes


@pytest.fixture(scope="module")
def learned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("learn") / "models"
    argv = ["learn", "-o", str(out), "--minutes", "0.5", "--budget-min", str(BUDGET_MIN), "--no-progress", "--json"]
    argv += ["--workers", "1"]  # one process: two would spend part of the 15 s budget checked below starting up
    argv += ["--plot", str(out.parent / "models.png")]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(argv) == 0
    return out, json.loads(buf.getvalue())


def test_learn_writes_models_of_its_machine_and_reports_their_errors(learned: tuple[Path, dict]) -> None:
    out, report = learned
    machine, models = ModelBundle.load_with_machine(out)
    assert machine.name == "xy_linear_motor" and models.lti is not None and set(models.ann) == {"x", "y"}
    assert (out / "data" / "dataset.json").is_file()  # the data set it collected, beside the models by default
    for axis in ("x", "y"):
        assert 0 < report["ann"][axis]["std_um"] < 50  # a trained model, not a constant
        assert set(report["validation"]["ann"][axis]) >= {"mean_um", "std_um"}
    assert len(report["geometries_by_amax"]) == 2  # the test parts' baselines at a_max 1 and 3
    assert report["timing_s"]["train_s"] <= BUDGET_MIN * 60 * 1.25  # within the budget, setup included
    members = getattr(models.ann["x"], "members", (models.ann["x"],))
    assert len(members) == report["members"] == 2  # learn's default ensemble, each network loaded
    assert report["workers"] == 1
    chosen = report["lti"]["order_selection"]  # the LTI model's order chosen on held-out runs, as saved
    assert report["lti"]["order"] == chosen["chosen"] == models.lti.order
    assert set(chosen["holdout_rms_um"]) == {str(n) for n in chosen["candidates"]} and chosen["holdout_runs"] >= 1


def test_learn_records_learning_curves_and_plots_them(learned: tuple[Path, dict]) -> None:
    """Each network's learning curve is in metadata.json (an epoch per row, the kept weights at the best validation
    error, which is the error the model reports) and --plot draws it with the errors per part."""
    from precomp.ident.ann import learning_curves
    from precomp.ident.io import read_metadata

    out, report = learned
    meta = read_metadata(out / "metadata.json")
    curves = learning_curves(meta)
    assert set(curves) == {"x", "y"} and all(len(nets) == 2 for nets in curves.values())  # the network, a member
    for axis, entry in meta["axes"].items():
        for net, curve in zip([entry, *entry["members"]], curves[axis], strict=True):
            assert [row[0] for row in curve] == list(range(len(curve))) and len(curve) >= 1
            assert min(row[2] for row in curve) == pytest.approx(net["validation"]["rms_um"], rel=1e-3)
        assert len(curves[axis][0]) == entry["epochs_run"]
    assert "series" not in report and set(report["parts"]) >= {"letter_r"}  # JSON only; the per-part errors
    png = (out.parent / "models.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_validate_models_plot_needs_a_known_format_before_any_work(tmp_path: Path) -> None:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["validate-models", "--plot", str(tmp_path / "v.txt"), "--no-progress"]) == 2
    assert "--plot" in err.getvalue() and "unknown format" in err.getvalue()
    assert not (tmp_path / "v.txt").exists()


def test_ensemble_rounds_share_what_is_left_of_the_budget(monkeypatch) -> None:
    """Three networks per axis in 30 s: each round gets a third of what is left less the last round's overrun, with
    its own seed; a round that overran (the first takes 16 s of a fake clock, 6 s beyond its share; the others 1 s
    beyond theirs) shortens the rounds after it, and the budget still bounds the whole (never a share of 0, which
    would mean no limit)."""
    from precomp.workflows import learn as learn_mod

    clock = [0.0]
    shares: list[tuple[float, int]] = []

    def fake_train(runs, axes, share_s, workers, seed, bars):
        clock[0] += 16.0 if seed == 7 else share_s + 1.0
        shares.append((share_s, seed))
        return {a: f"{a}{seed}" for a in axes}

    monkeypatch.setattr(learn_mod, "_train_within", fake_train)
    monkeypatch.setattr(learn_mod.time, "perf_counter", lambda: clock[0])
    got = learn_mod._ensemble_within([], ["x", "y"], 30.0, 3, 2, 7, False, lambda m: None)
    assert got == {"x": ["x7", "x8", "x9"], "y": ["y7", "y8", "y9"]}
    # left 14 s after the first: 14 / 2 - 6 = 1 s; then left 12 s: 12 - 1 = 11 s; 16 + 2 + 12 = 30 s in all
    assert shares == [(10.0, 7), (1.0, 8), (11.0, 9)] and clock[0] == 30.0
    clock[0], shares[:] = 0.0, []
    assert learn_mod._ensemble_within([], ["x"], 10.0, 3, 2, 7, False, lambda m: None) == {"x": ["x7", "x8", "x9"]}
    assert [s for s, _ in shares][1:] == [1.0, 1.0]  # the first overran all of it: the rest get the 1 s floor


def test_learn_uses_a_process_per_axis_up_to_the_cpus_by_default(monkeypatch) -> None:
    """The budget is wall-clock time: without --workers, learn trains the axes side by side where there are CPUs."""
    import precomp.workflows.learn as learn_mod
    from precomp.machine import load_machine

    machine = load_machine("xy_linear_motor")
    for cpus, expected in ((1, 1), (2, 2), (16, 2)):
        monkeypatch.setattr(learn_mod, "usable_cpus", lambda cpus=cpus: cpus)
        assert learn_mod.default_workers(machine) == expected


def test_learns_text_report_names_the_lti_models_order(learned: tuple[Path, dict], monkeypatch, capsys) -> None:
    """Without --json: the LTI model's order and the held-out error of every order tried, as the JSON has them."""
    import precomp.cli.ident as cli_ident

    out, report = learned
    monkeypatch.setattr(cli_ident, "learn", lambda *a, **k: report)  # the fixture's report, printed as text
    assert main(["learn", "-o", str(out), "--data", str(out / "data"), "--no-progress"]) == 0
    text = capsys.readouterr().out
    chosen = report["lti"]["order_selection"]
    assert f"LTI model of order {report['lti']['order']}, free-run error on the data" in text
    assert f"order {chosen['chosen']} chosen: free-run error on {chosen['holdout_runs']} held-out runs" in text
    for order, rms in chosen["holdout_rms_um"].items():
        assert f"{order}: " + " / ".join(f"{v:.2f}" for v in rms) in text


def test_learn_reuses_a_complete_data_set_and_takes_the_order_given(
    learned: tuple[Path, dict], tmp_path: Path, capsys
) -> None:
    out, _ = learned
    again = tmp_path / "again"
    argv = ["learn", "-o", again, "--data", out / "data", "--minutes", "0.5", "--budget-min", "0.1", "--workers", "1"]
    assert main([str(a) for a in [*argv, "--order", "4", "--no-progress", "--json"]]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["timing_s"]["data_s"] < 1.0 and report["data"] == str(out / "data")
    assert report["lti"]["order"] == 4 and "order_selection" not in report["lti"]  # given, not chosen
    assert json.loads((again / "lti.json").read_text())["order"] == 4


def test_learn_refuses_another_machines_data_and_an_external_machine_without_data(
    learned: tuple[Path, dict], tmp_path: Path, capsys
) -> None:
    out, _ = learned
    argv = ["learn", "-o", tmp_path / "m", "--data", out / "data", "--machine", "xy_heavy_gantry", "--no-progress"]
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "xy_linear_motor" in err[0] and "xy_heavy_gantry" in err[0]
    machine_file = tmp_path / "lab.toml"
    main(["machine", "new", str(machine_file)])
    capsys.readouterr()
    assert main(["learn", "-o", str(tmp_path / "n"), "--machine", str(machine_file), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "precomp excite" in err[0]
    assert not (tmp_path / "n" / "lti.json").exists()
    assert main(["learn", "-o", str(tmp_path / "k"), "--members", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--members" in err[0]
    assert main(["learn", "-o", str(tmp_path / "k"), "--order", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--order" in err[0]
