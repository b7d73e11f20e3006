"""precomp.workflows.job and ``precomp optimize`` on a part of several contours: one program, per-contour and job
metrics, one output file.

Most tests stand a quick stand-in for the optimizer of one contour (a smooth lap of the contour from rest to rest)
in for :func:`precomp.optimize.pipeline.optimize_contour`, so that they exercise the job around it in seconds; one
test runs the real optimizer with the shipped models on two small squares, its stage 2 cut short.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from precomp.cli import main
from precomp.evaluate import evaluate_run
from precomp.export import read_program
from precomp.geometry import part_from_svg
from precomp.job import combine_metrics
from precomp.logs import read_run
from precomp.metrics import l1_l2_linf
from precomp.optimize.pipeline import ContourResult
from precomp.optimize.settings import default_settings
from precomp.trajectory import Trajectory, check_limits
from precomp.workflows import job as job_workflow
from precomp.workflows.job import optimize_job, write_job

RATE = 400.0
# a 40 mm ring (an outer circle and a hole) and a small circle beside it: three contours, the hole second
RING_SVG = (
    '<svg xmlns="http://www.w3.org/2000/svg" width="80mm" height="50mm" viewBox="0 0 80 50">'
    '<path d="M 45 25 A 20 20 0 1 0 5 25 A 20 20 0 1 0 45 25 Z M 35 25 A 10 10 0 1 1 15 25 A 10 10 0 1 1 35 25 Z"/>'
    '<circle cx="70" cy="25" r="5"/></svg>'
)
SQUARES_SVG = (
    '<svg xmlns="http://www.w3.org/2000/svg" width="20mm" height="10mm" viewBox="0 0 20 10">'
    '<rect x="1" y="1" width="3" height="2"/><rect x="14" y="6" width="2" height="3"/></svg>'
)


def smooth_lap(problem, models=None, settings=None, progress=None, lower_bound=False) -> ContourResult:
    """A stand-in for optimize_contour: one lap along the contour with raised-cosine progress, rest to rest."""
    contour = problem.contour
    time_s = max(0.2, math.sqrt(2 * math.pi * contour.length / 0.5))  # peak tangential acceleration ~0.25 m/s²
    t = np.arange(math.ceil(time_s * RATE) + 1) / RATE
    s = contour.length * 0.5 * (1 - np.cos(math.pi * np.minimum(t / time_s, 1.0)))
    ref = Trajectory(contour.at(s), rate_hz=RATE, meta={"method": "smooth lap", "contour": contour.name})
    return ContourResult(
        contour=contour.name,
        reference=ref.with_meta(best_found=False),
        predicted=l1_l2_linf(ref, contour),
        solve_s={"stage1": 0.0, "stage2": 0.0},
        tol_m=problem.tol_m,
    )


@pytest.fixture()
def fake_optimizer(monkeypatch):
    monkeypatch.setattr(job_workflow, "optimize_contour", smooth_lap)


@pytest.fixture(scope="module")
def ring():
    return part_from_svg(RING_SVG.encode(), "ring.svg")


def test_a_part_with_a_hole_is_one_program_measured_per_contour_and_as_a_job(fake_optimizer, ring, stage):
    assert [c.is_hole for c in ring.contours] == [False, False, True]
    job = optimize_job(ring, stage, a_max=1.0, models=SimpleNamespace(rate_hz=RATE), run=True)
    program = job.program
    assert [s.kind for s in program.segments] == ["contour", "move", "dwell", "contour", "move", "dwell", "contour"]
    assert program.contours == [0, 1, 2] and check_limits(program.trajectory, stage.limits) == []
    run = job.runs["optimized"]
    assert run.reference.n == program.trajectory.n and not run.limiter.any()
    for contour_result, seg, k in zip(job.contours, program.contour_segments, program.contours, strict=True):
        want = l1_l2_linf(run.measured[seg.start : seg.stop], ring.contours[k])
        assert contour_result.measured.l2_m == pytest.approx(want.l2_m)
        assert contour_result.baseline is not None and contour_result.improvement_pct is not None
    counts = [s.n for s in program.contour_segments]
    assert job.measured.l2_m == pytest.approx(combine_metrics([c.measured for c in job.contours], counts, 0).l2_m)
    assert job.measured.linf_m == max(c.measured.linf_m for c in job.contours)
    report = job.to_json()
    assert len(report["contours"]) == 3 and set(report["contours"][0]) >= {"contour", "time_s", "measured"}
    assert set(report["job"]) >= {"time_s", "contours", "predicted", "measured", "baseline", "improvement_pct"}
    assert report["job"]["time_s"] == pytest.approx(program.time_s)
    assert report["job"]["time_s"] == pytest.approx(sum(c["time_s"] for c in report["contours"]) + program.moves_s)
    json.dumps(report, allow_nan=False)


def test_nearest_order_and_chosen_contours(fake_optimizer, ring, stage):
    job = optimize_job(ring, stage, a_max=1.0, models=SimpleNamespace(rate_hz=RATE), order="nearest", contours=[2, 0])
    assert job.program.contours == [2, 0] and job.order == "nearest"
    assert [c.contour for c in job.contours] == ["ring.svg#2", "ring.svg#0"]
    assert job.measured is None and job.to_json()["job"]["measured"] is None


def test_every_output_format_holds_the_whole_program(fake_optimizer, ring, stage, tmp_path):
    job = optimize_job(ring, stage, a_max=1.0, models=SimpleNamespace(rate_hz=RATE), run=True, contours=[0, 2])

    def spans(program) -> list:
        return [(s.kind, s.start, s.stop) for s in program.segments]

    for name in ("job.csv", "job.pvt.csv", "job.npz"):
        back = read_program(write_job(job, tmp_path / name, stage, ring))
        assert np.array_equal(back.trajectory.r, job.program.trajectory.r) and spans(back) == spans(job.program)
        # a CSV numbers the contours in the order traced; an NPZ keeps the part's numbers
        assert back.contours == ([0, 2] if name.endswith(".npz") else [0, 1])
    log = read_run(write_job(job, tmp_path / "job.mcap", stage, ring))
    assert np.array_equal(log.reference.r, job.program.trajectory.r)
    assert log.source == ("ring.svg", RING_SVG.encode())
    assert [s["kind"] for s in log.meta["segments"]] == ["contour", "move", "dwell", "contour"]
    assert log.meta["optimize"]["job"]["contours"] == [0, 2]
    # `precomp evaluate` of the job's run log measures where the tool was on: the travel move is not the part
    ev = evaluate_run(tmp_path / "job.mcap", ring)
    assert ev.metrics.linf_m == pytest.approx(job.measured.linf_m)
    assert ev.metrics.l2_m == pytest.approx(job.measured.l2_m)


def test_the_cli_writes_one_program_and_reports_the_job(fake_optimizer, tmp_path, capsys):
    part = tmp_path / "ring.svg"
    part.write_text(RING_SVG)
    out = tmp_path / "ring.pvt.csv"
    plot = tmp_path / "ring.png"
    code = main(
        ["optimize", str(part), "--amax", "1", "--run", "--json", "--quiet", "-o", str(out), "--plot", str(plot)]
    )
    report = json.loads(capsys.readouterr().out)
    assert code == 0
    assert len(report["contours"]) == 3 and report["job"]["contours"] == [0, 1, 2]
    assert math.isfinite(report["job"]["improvement_pct"]["l2"])  # the stand-in is no better than the baseline
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ring.png", "ring.pvt.csv", "ring.svg"]  # one program file
    assert read_program(out).contours == [0, 1, 2]
    timing = report["timing_s"]  # where the time went, each phase measured, summing to the total
    phases = ("startup_s", "import_s", "models_s", "part_s", "optimize_s", "run_s", "write_s")
    assert all(timing[k] >= 0 for k in phases) and timing["run_s"] > 0
    assert timing["total_s"] == pytest.approx(sum(timing[k] for k in phases))
    assert (
        main(["optimize", str(part), "--amax", "1", "--quiet", "--order", "nearest", "--contour", "2", "--verbose"])
        == 0
    )
    table = capsys.readouterr().out
    assert "ring.svg#2: time" in table and "job: 1 contour(s) in nearest order (2)" in table
    assert "time: startup " in table and " models " in table


def test_the_real_optimizer_on_two_small_squares(tmp_path, stage):
    """The shipped models, stage 2 cut to a few iterations (either backend): a two-contour program within the limits."""
    part = part_from_svg(SQUARES_SVG.encode(), "squares.svg")
    settings = default_settings().with_stage2(max_iter=4, sqp_max_iter=4)
    job = optimize_job(part, stage, a_max=1.0, tol_m=50e-6, settings=settings, run=True)
    assert job.program.contours == [0, 1] and check_limits(job.program.trajectory, stage.limits) == []
    for result, seg in zip(job.contours, job.program.contour_segments, strict=True):
        assert np.array_equal(job.program.trajectory.r[seg.start : seg.stop], result.reference.r)
        assert result.measured is not None and result.baseline is not None
        phases = result.phases  # where each contour's time went
        assert phases["stage1_iterations"] > 0 and 0 < phases["stage1_solve_s"] <= result.solve_s["stage1"]
        assert 0 < phases["stage2_iterations"] <= (4 + 1) * phases["stage2_windows"]  # IPOPT counts iteration 0
    assert job.improvement_pct is not None and job.time_s > sum(c.time_s for c in job.contours)
    assert job.run_s > 0
    assert Path(write_job(job, tmp_path / "squares.csv", stage, part)).is_file()
