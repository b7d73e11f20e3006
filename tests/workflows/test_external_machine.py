"""The real-machine path end to end, at small size: a simulated stage treated as an external machine.

precomp only knows the machine file (kind ``external``, the default simulated stage's limits, a name of its own)
and what the "controller" logs. The steps are the README's commands: ``machine new`` → ``excite`` → each planned
reference played on the simulator as if it were the controller, logged as CSV with other column names, mm units
and a time offset → ``import --plan`` → ``identify`` → ``train`` (one epoch) → ``optimize`` a two-contour part with
no ``--machine`` (the models name theirs) → ``-o job.pvt.csv`` → the PVT table read back and played → evaluated.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from precomp.cli import main
from precomp.export import read_program
from precomp.geometry import load_part
from precomp.ident.io import read_metadata
from precomp.machine import load_machine
from precomp.metrics import l1_l2_linf
from precomp.trajectory import Trajectory, check_limits, load

HEADER = "time,Xcmd,Ycmd,Xenc,Yenc"
COLUMNS = "t=time,ref_x=Xcmd,ref_y=Ycmd,meas_x=Xenc,meas_y=Yenc"
OFFSET_S = 0.0173  # the controller's log starts this much before the reference
SIMULATOR_LIMITS = {"workspace_m": "[[-0.19, 0.19], [-0.19, 0.19]]", "velocity_m_s": 1.5, "acceleration_m_s2": 40.0}


def two_circles(path: Path) -> Path:
    """A part of two 6 mm circles 30 mm apart (the second a hole-free island): two contours, one travel move."""
    path.write_text(
        '<svg xmlns="http://www.w3.org/2000/svg" width="60mm" height="20mm" viewBox="0 0 60 20">'
        '<circle cx="15" cy="10" r="3"/><circle cx="45" cy="10" r="3"/></svg>',
        encoding="utf-8",
    )
    return path


def play_as_controller(simulator, ref: Trajectory, seed: int, path: Path) -> None:
    """Run ``ref`` on the simulator and log it like a controller would: its own clock (``OFFSET_S`` earlier),
    0.2 s of rest after the end, other column names, positions in mm."""
    tail = np.repeat(ref.r[-1:], int(0.2 * ref.rate_hz), axis=0)
    played = Trajectory(np.vstack([ref.r, tail]), ref.rate_hz)
    run = simulator.run(played, seed=seed)
    t = played.t + OFFSET_S
    table = np.column_stack([t, played.r * 1e3, run.measured * 1e3])
    np.savetxt(path, table, delimiter=",", header=HEADER, comments="", fmt="%.12g")


def ok(argv: list) -> None:
    """``main(argv)`` succeeds."""
    assert main([str(a) for a in argv]) == 0


@pytest.fixture(scope="module")
def external(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The workflow up to the exported PVT table; returns the folders and the machines."""
    root = tmp_path_factory.mktemp("lab")
    simulator = load_machine()  # what really runs the references: the default simulated stage
    machine_file = root / "lab_stage.toml"
    ok(["machine", "new", machine_file])
    text = machine_file.read_text(encoding="utf-8")  # the simulator's limits, as a user would copy them
    for key, value in SIMULATOR_LIMITS.items():
        text = re.sub(rf"^{key} = .*$", f"{key} = {value}", text, count=1, flags=re.M)
    machine_file.write_text(text, encoding="utf-8")
    assert tomllib.loads(text)["limits"]["acceleration_m_s2"] == 40.0
    ok(["excite", "--machine", machine_file, "--minutes", "0.6", "-o", root / "plan", "--no-progress"])
    plan = json.loads((root / "plan" / "plan.json").read_text())
    logs = root / "logs"
    logs.mkdir()
    for k, entry in enumerate(plan["entries"]):
        ref = load(root / "plan" / entry["file"])
        play_as_controller(simulator, ref, 100 + k, logs / f"{Path(entry['file']).stem}_log.csv")
    log_files = sorted(logs.glob("*.csv"))
    ok(["import", *log_files, "--plan", root / "plan", "-o", root / "data", "--columns", COLUMNS, "--units", "mm"])
    ok(["identify", root / "data", "-o", root / "models" / "lti.json", "--no-refine", "--no-progress", "--json"])
    ok(["train", root / "data", "-o", root / "models", "--epochs", "1", "--no-progress", "--json"])
    part = two_circles(root / "two.svg")
    job = root / "job.pvt.csv"
    ok(["optimize", part, "--amax", "1", "--models", root / "models", "-o", job, "--json", "--quiet"])
    return {"root": root, "simulator": simulator, "machine_file": machine_file, "part": part, "job": job}


def test_the_models_know_their_external_machine(external: dict) -> None:
    meta = read_metadata(external["root"] / "models" / "metadata.json")
    assert meta["machine"] == "lab_stage" and meta["machine_file"]["machine"]["kind"] == "external"


def test_the_exported_job_is_one_limit_checked_program_with_a_travel_move(external: dict) -> None:
    program = read_program(external["job"])
    machine = load_machine(external["machine_file"])
    assert [s.kind for s in program.segments if s.kind != "dwell"] == ["contour", "move", "contour"]
    assert program.tool[program.contour_segments[0].start] and not program.tool[program.segments[1].start + 1]
    assert check_limits(program.trajectory, machine.limits) == []
    assert machine.check(program.trajectory) == []


def test_the_played_job_traces_both_contours(external: dict, capsys) -> None:
    program = read_program(external["job"])
    worst = 0.0
    part = load_part(external["part"], limits=load_machine(external["machine_file"]).limits)
    run = external["simulator"].run(program.trajectory, seed=7)
    for seg in program.contour_segments:
        traced = Trajectory(run.measured[seg.start : seg.stop], program.rate_hz)
        metrics = l1_l2_linf(traced, part.contours[seg.contour])
        # One epoch on 36 s of data makes no good model (quality is measured by the scripts, on real data sets):
        # this checks the program's placement and order: another contour, or a shifted program, is 30 mm off.
        assert metrics.linf_m < 0.5e-3, (seg, metrics)
        worst = max(worst, metrics.linf_m)
    # the same through the commands: `run` plays the PVT table, `evaluate` measures where its tool was on
    log = external["root"] / "played.mcap"
    ok(["run", external["job"], "-o", log, "--seed", "7"])
    capsys.readouterr()
    ok(["evaluate", log, "--geometry", external["part"], "--json"])
    assert json.loads(capsys.readouterr().out)["linf_um"] == pytest.approx(worst * 1e6, abs=1e-6)


def test_another_machines_models_are_refused_for_the_lab_machine(external: dict, capsys) -> None:
    argv = ["optimize", external["part"], "--amax", "1", "--machine", external["machine_file"], "--quiet"]
    status = main([str(a) for a in argv])  # the shipped models are the default machine's
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "xy_linear_motor" in err[0] and "lab_stage" in err[0]


def test_an_external_machine_is_not_run(external: dict, capsys) -> None:
    argv = ["optimize", external["part"], "--amax", "1", "--models", external["root"] / "models", "--run"]
    status = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "external machine" in err[0]
