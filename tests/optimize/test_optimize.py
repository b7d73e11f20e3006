"""The optimizer pipeline end to end on small models made in the test: collect → identify → train → optimize."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from precomp.cli import main
from precomp.geometry import Contour
from precomp.ident.lti import LTIModel
from precomp.metrics import l1_l2_linf
from precomp.optimize.pipeline import baseline_if_predicted_better
from precomp.optimize.problem import ContourProblem
from precomp.trajectory import Limits, Trajectory, baseline, check_limits, load

SQUARE = (
    '<svg xmlns="http://www.w3.org/2000/svg" width="20mm" height="20mm" viewBox="0 0 20 20">'
    '<rect x="5" y="6" width="9" height="7"/></svg>'
)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Small but real models of the simulated stage: 2 minutes of data, the LTI model, ANNs after 3 epochs."""
    root = tmp_path_factory.mktemp("models")
    data, out = root / "data", root / "models"
    assert main(["collect", "-o", str(data), "--minutes", "2", "--seed", "3", "--workers", "1"]) == 0
    assert main(["identify", str(data), "-o", str(out / "lti.json"), "--no-progress"]) == 0
    assert main(["train", str(data), "-o", str(out), "--epochs", "3", "--seed", "0", "--no-progress"]) == 0
    return out


@pytest.fixture()
def part(tmp_path: Path) -> Path:
    path = tmp_path / "rect.svg"
    path.write_text(SQUARE)
    return path


def test_optimize_writes_a_reference_within_the_limits_and_runs_it(models, part, tmp_path, capsys, stage):
    out = tmp_path / "opt.npz"
    code = main(
        ["optimize", str(part), "--amax", "1", "--tol-um", "50", "--models", str(models)]
        + ["-o", str(out), "--run", "--json", "--quiet"]
    )
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert code in (0, 1)  # 1: only a best-found trajectory (small models), flagged
    (contour,) = report["contours"]
    assert contour["best_found"] == (code == 1)
    assert set(report["solve_s"]) == {"stage1", "stage2"}
    for key in ("predicted", "measured", "baseline"):
        assert set(contour[key]) == {"l1_um", "l2_um", "linf_um"}
        assert all(np.isfinite(v) and v >= 0 for v in contour[key].values())
    ref = load(out)
    assert check_limits(ref, stage.limits) == []
    assert ref.meta["best_found"] == contour["best_found"]
    assert contour["time_s"] == pytest.approx(ref.duration_s)
    # the improvement is computed from the two measured runs
    imp = contour["improvement_pct"]["l2"]
    assert imp == pytest.approx(100 * (1 - contour["measured"]["l2_um"] / contour["baseline"]["l2_um"]))


def test_mcap_output_needs_run(models, part, tmp_path, capsys):
    code = main(["optimize", str(part), "--amax", "1", "--models", str(models), "-o", str(tmp_path / "x.mcap")])
    assert code == 2
    assert "add --run" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_models_for_another_machine_are_refused(models, part, tmp_path, capsys):
    foreign = tmp_path / "foreign"
    shutil.copytree(models, foreign)
    lti = LTIModel.load(foreign / "lti.json")  # the same model, saved whole as if identified on another machine
    lti.meta["preset_hash"] = "0000000000000000"
    lti.save(foreign / "lti.json")
    code = main(["optimize", str(part), "--amax", "1", "--models", str(foreign), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("precomp: error:") and "made for machine" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("args", [["--amax", "0"], ["--amax", "50"], ["--amax", "1", "--tol-um", "-3"]])
def test_bad_requests_exit_2(models, part, capsys, args):
    assert main(["optimize", str(part), "--models", str(models), "--quiet", *args]) == 2
    assert capsys.readouterr().err.startswith("precomp: error:")


class _Identity:
    """A stand-in axis model whose output is its reference."""

    history = 4

    def predict(self, r: np.ndarray) -> np.ndarray:
        return np.asarray(r, dtype=float).copy()


def test_the_same_time_baseline_is_returned_where_it_is_predicted_better():
    limits = Limits.from_values([-0.19, 0.19], 1.5, 40.0)
    square = Contour(np.array([[0.0, 0.0], [0.01, 0.0], [0.01, 0.01], [0.0, 0.01]]), name="sq")
    problem = ContourProblem.create(square, limits, 1.0)
    models = (_Identity(), _Identity())
    slow = baseline(square, 2.0)
    off = Trajectory(slow.r + 30e-6, rate_hz=400.0)  # a reference predicted 30 µm off the part
    got = baseline_if_predicted_better(problem, off, l1_l2_linf(off, square), models)
    assert got is not None
    ref, metrics = got
    assert np.array_equal(ref.r, slow.r) and metrics.l2_m < 1e-9 and "baseline" in ref.meta["method"]
    # a reference predicted as good as the baseline is kept
    assert baseline_if_predicted_better(problem, slow, l1_l2_linf(slow, square), models) is None
    # a baseline beyond the machine's limits is never returned (0.05 s: 0.8 m/s steps at the start)
    fast = baseline(square, 0.05)
    worse = Trajectory(fast.r + 30e-6, rate_hz=400.0)
    assert baseline_if_predicted_better(problem, worse, l1_l2_linf(worse, square), models) is None
