"""precomp refine (precomp.workflows.refine): the floor, the loop's JSON, limits at every trial, and the external
path's round trip with the simulated machine treated as external (its logs refused when of another part or
machine). The optimizer is stood in for by the same-time baseline, so that the tests take seconds."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from precomp.cli import main
from precomp.cli._common import resolve_part
from precomp.errors import LimitViolation, PrecompError
from precomp.export import read_program
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.logs import write_run
from precomp.optimize.problem import ContourProblem
from precomp.optimize.stage2 import Stage2Start
from precomp.trajectory import Trajectory, baseline, check_limits
from precomp.trajectory import load as load_trajectory
from precomp.workflows import refine as wf

TIME_S = 1.875  # letter r's optimized time at a_max 1


@pytest.fixture(scope="module")
def bundle():
    pytest.importorskip("torch")
    return ModelBundle.load_with_machine(None, None)


@pytest.fixture(scope="module")
def problem(bundle):
    machine, models = bundle
    part = load_part(resolve_part("letter_r"), limits=machine.limits)
    return ContourProblem.create(part.contours[0], machine.limits, 1.0, None, None, models.rate_hz)


@pytest.fixture(autouse=True)
def first_try_is_the_baseline(monkeypatch):
    """optimize_contour and stage 1 replaced by the same-time baseline (its own target): no solver runs."""

    def optimize_contour(problem, models, settings=None, progress=None, lower_bound=False):
        ref = baseline(problem.contour, TIME_S, problem.rate_hz)
        return SimpleNamespace(reference=ref, message="ok")

    def stage2_start(problem, models, settings, n):
        ref = baseline(problem.contour, TIME_S, problem.rate_hz)
        s = np.minimum(np.arange(ref.n) / problem.rate_hz * problem.contour.length / TIME_S, problem.contour.length)
        return Stage2Start(ref.r, ref.r, problem.contour.tangent_angle(s))

    monkeypatch.setattr(wf, "optimize_contour", optimize_contour)
    monkeypatch.setattr(wf, "stage2_start", stage2_start)


def test_the_floor_of_a_noise_free_machine_is_zero(problem) -> None:
    ref = baseline(problem.contour, TIME_S, problem.rate_hz)

    class Exact:
        def run(self, reference, seed=0):
            return SimpleNamespace(measured=reference.r.copy())

    fl = wf.floor(Exact(), ref, problem.contour, [0, 1, 2])
    assert fl.l2_m < 1e-12 and fl.linf_m < 1e-12
    with pytest.raises(PrecompError, match="2 seeds"):
        wf.floor(Exact(), ref, problem.contour, [0])


def test_on_a_machine_that_repeats_exactly_times_the_floor_is_none(bundle, problem, capsys) -> None:
    """Without run-to-run variation the floor is float round-off (~1e-18 m): "× floor" is null in the JSON (which
    stays valid JSON) and '-' in the table, not a ratio of 1e12."""
    from precomp.cli.refine import _print_table
    from precomp.machine.presets import load_preset
    from precomp.machine.simulated_stage import SimulatedStage, preset_without

    _, models = bundle
    exact = SimulatedStage(preset_without(load_preset("xy_linear_motor"), "variation"))
    result = wf.refine(problem, exact, models, 1, seed0=0)
    assert result.floor.linf_m < wf.FLOOR_RESOLUTION_M
    out = result.to_json()
    assert out["final"]["x_floor"] == {"l2": None, "linf": None} and out["final"]["measured"]["l2_um"] > 0
    json.loads(json.dumps(out, allow_nan=False))
    _print_table(result, None)
    text = capsys.readouterr().out
    assert "× floor - / - / -" in text and "repeats itself exactly" in text


@pytest.mark.parametrize("method", ["lti", "ann"])
def test_refine_reports_the_issues_shape_and_keeps_the_limits(bundle, problem, method) -> None:
    machine, models = bundle
    result = wf.refine(problem, machine, models, 2, method=method, seed0=3)
    out = result.to_json()
    assert set(out) == {"floor", "baseline", "trials", "final"}
    assert set(out["floor"]) == {"l1_um", "l2_um", "linf_um"} == set(out["baseline"])
    assert [t["trial"] for t in out["trials"]] == [1, 2]
    assert set(out["trials"][0]) == {"trial", "measured", "improvement_pct"}
    assert set(out["trials"][0]["improvement_pct"]) == {"l1", "l2", "linf"}
    assert set(out["final"]) == {"measured", "improvement_pct", "x_floor"} and set(out["final"]["x_floor"]) == {
        "l2",
        "linf",
    }
    assert 0 < out["floor"]["l2_um"] < out["baseline"]["l2_um"]
    assert [t.seed for t in result.trials] == [3, 4] and result.final_seed == 5
    for ref in [t.reference for t in result.trials] + [result.final_reference]:
        assert check_limits(ref, machine.limits) == []
    assert result.trials[1].measured.l2_m < result.trials[0].measured.l2_m  # the baseline is easy to improve


def test_the_cli_prints_one_json_object_and_writes_the_played_program(capsys, tmp_path) -> None:
    out = tmp_path / "final.npz"
    assert main(["refine", "letter_r", "--amax", "1", "--trials", "1", "--method", "lti", "--json", "--quiet",
                 "-o", str(out)]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    assert set(report) == {"floor", "baseline", "trials", "final"} and len(report["trials"]) == 1
    program = read_program(out)
    assert [s.kind for s in program.segments] == ["move", "dwell", "contour"]
    assert program.contour_segments[0].n == round(TIME_S * 400) + 1 and program.trajectory.meta["refine"]["trials"]


def test_each_run_approaches_the_start_along_each_axis_first_move(bundle, problem) -> None:
    machine, _ = bundle
    ref = baseline(problem.contour, TIME_S, problem.rate_hz)
    direction = wf.first_move_direction(ref.r)
    assert direction[1] == 1.0  # letter r starts up its stem
    assert wf.first_move_direction(np.array([[0.0, 0.0], [0.0, 2e-7], [-3e-6, 5e-6]])) == (-1.0, 1.0)
    approach = wf.Approach(0.0005, 0.05, direction, 1.5, 1.0)
    program = approach.program(ref, machine.limits)
    move, dwell, contour = program.segments
    r = program.trajectory.r
    assert np.allclose(r[0], ref.r[0] - np.array(direction) * 0.0005)
    assert np.all(np.sign(np.diff(r[: dwell.start + 1], axis=0)) * np.array(direction) >= 0)  # never against it
    assert dwell.n == 1 + round(0.05 * problem.rate_hz) and np.array_equal(r[contour.start :], ref.r)
    assert check_limits(program.trajectory, machine.limits) == []

    class Echo:  # a machine whose output is its reference: play() gives back the contour's samples
        limits = machine.limits

        def run(self, reference, seed=0):
            return SimpleNamespace(measured=reference.r.copy())

    assert np.array_equal(wf.play(Echo(), program, 0), ref.r)
    assert wf.floor(Echo(), program, problem.contour, [0, 1]).time_s == pytest.approx(ref.duration_s)
    off = wf.Approach(0.0, 0.05, direction, 1.5, 1.0).program(ref, machine.limits)
    assert [s.kind for s in off.segments] == ["contour"]
    assert wf.Approach.from_json(approach.to_json()) == approach
    old_state = wf.Approach.from_json(None).program(ref, machine.limits)  # a state written before approaches
    assert [s.kind for s in old_state.segments] == ["contour"]
    assert wf.first_move_direction(np.zeros((10, 2))) == (0.0, 0.0)


def test_an_approach_outside_the_workspace_is_refused_with_where_and_by_how_much(bundle, problem) -> None:
    machine, _ = bundle
    ref = baseline(problem.contour, TIME_S, problem.rate_hz)
    edge = machine.limits.position_m[1, 0]  # the y axis's lower end
    shifted = Trajectory(ref.r + np.array([0.0, edge + 0.0002 - ref.r[0, 1]]), rate_hz=ref.rate_hz)
    with pytest.raises(LimitViolation, match="the move before contour 0: .*position"):
        wf.Approach(0.0005, 0.05, (0.0, 1.0), 1.5, 1.0).program(shifted, machine.limits)


def test_the_cli_refuses_bad_options_in_one_line(capsys, tmp_path) -> None:
    assert main(["refine", "letter_r", "--amax", "1", "--trials", "0"]) == 2
    assert "--trials" in capsys.readouterr().err
    assert main(["refine", "letter_r", "--amax", "1"]) == 2
    assert "--trials" in capsys.readouterr().err
    assert main(["refine", "letter_r", "--amax", "1", "--state", str(tmp_path), "--trials", "2"]) == 2
    assert "--state" in capsys.readouterr().err


def _play(machine, folder, seed: int, path):
    """Play ``folder/next.csv`` on the simulated machine and write its log as MCAP (what ``precomp import`` gives)."""
    ref = load_trajectory(folder / "next.csv")
    return write_run(machine.run(ref, seed=seed), path)


def test_the_external_loop_round_trip_and_its_refusals(bundle, problem, tmp_path, capsys) -> None:
    machine, models = bundle
    state = tmp_path / "state"
    args = ["refine", "letter_r", "--amax", "1", "--method", "lti", "--state", str(state), "--json", "--quiet"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["trial"] == 1
    first = load_trajectory(state / "next.csv")
    written = load_trajectory(state / "ref_001.npz")
    assert first.n > written.n and np.allclose(first.r[-written.n :], written.r, rtol=0, atol=1e-9)  # approach, trial 1
    assert json.loads((state / "state.json").read_text())["approach"]["distance_m"] > 0
    log1 = _play(machine, state, 11, tmp_path / "t1.mcap")
    assert main([*args, "--trial-log", str(log1)]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["trial"] == 1 and rec["measured"]["l2_um"] > 0
    second = load_trajectory(state / "next.csv")
    assert second.n == first.n and not np.allclose(second.r, first.r)
    assert check_limits(second, machine.limits) == []
    assert (state / "ref_002.npz").is_file() and (state / "trial_001.mcap").is_file()

    # the log of trial 1 again (of another reference than trial 2's): refused in one line
    with pytest.raises(PrecompError, match="differs from trial 2's"):
        wf.next_reference(state, log1, problem, machine, models)
    # a log of another part: refused
    other = load_part(resolve_part("letter_u"), limits=machine.limits).contours[0]
    run_u = machine.run(baseline(other, 2.0, problem.rate_hz), seed=0)
    with pytest.raises(PrecompError, match="samples"):
        wf.next_reference(state, write_run(run_u, tmp_path / "u.mcap"), problem, machine, models)
    # trial 2's reference, but run on another machine: refused
    run2 = machine.run(load_trajectory(state / "next.csv"), seed=12)
    moved = dataclasses.replace(run2, meta={**run2.meta, "machine": "xy_other", "preset_hash": "0" * 16})
    with pytest.raises(PrecompError, match="another|xy_other"):
        wf.next_reference(state, write_run(moved, tmp_path / "m.mcap"), problem, machine, models)
    assert main([*args, "--trial-log", str(tmp_path / "m.mcap")]) == 2
    err = capsys.readouterr().err
    assert "xy_other" in err and len(err.strip().splitlines()) == 1
    # the right log goes on
    record, _ = wf.next_reference(state, write_run(run2, tmp_path / "t2.mcap"), problem, machine, models)
    assert record["trial"] == 2 and (state / "ref_003.npz").is_file()
