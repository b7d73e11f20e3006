"""Identification experiments for a machine precomp cannot drive: ``excite`` writes the plan, the machine plays it,
``import --plan`` brings the logs back as a data set.

The default simulated stage stands in for the external machine: each planned reference is played on it the way a
controller with a 2 kHz interpolator would (the 400 Hz reference linearly interpolated to 2 kHz), with 0.1 s of
rest after the end; the log keeps about 1 kHz of those samples at jittered steps (1 ms, one in five 0.5 or
1.5 ms), starts 12.3 ms before the reference, and is written in mm with other column names. The truth for the
imported run is the 2 kHz run's measured position at the planned 400 Hz instants.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from precomp.cli import main
from precomp.errors import PrecompError
from precomp.excite import load_config
from precomp.logs import read_run
from precomp.machine import load_machine
from precomp.machine.presets import DEFAULT_PRESET, preset_path
from precomp.trajectory import Trajectory
from precomp.workflows.collect import make_plan, make_reference
from precomp.workflows.import_logs import import_logs, parse_columns, parse_units
from precomp.workflows.plan import PLAN_MANIFEST, read_plan, write_plan

OFFSET_S = 0.0123  # the log starts this much before the reference
COLUMNS = "t=time_s,ref_x=Xcmd,ref_y=Ycmd,meas_x=Xpos,meas_y=Ypos"
HEADER = "time_s,Xcmd,Ycmd,Xpos,Ypos"


def small_config() -> Any:
    """The default excitation with 2-4 s runs, to keep the test short."""
    return load_config().with_plan(run_duration_s=(2.0, 4.0))


def write_log(path: Path, t: np.ndarray, ref: np.ndarray, meas: np.ndarray, scale: float = 1e3) -> Path:
    """A CSV log: log time (s), logged reference and measured position in units of 1/scale m (mm by default)."""
    cols = np.column_stack([t, ref * scale, meas * scale])
    np.savetxt(path, cols, delimiter=",", header=HEADER, comments="", fmt="%.12g")
    return path


@pytest.fixture(scope="module")
def played(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A plan of 0.3 minutes, each entry played on the simulated stage and logged as described above."""
    root = tmp_path_factory.mktemp("external")
    machine = load_machine()
    plan = write_plan(machine, 0.3, 5, root / "plan", config=small_config())
    logs, truth, raw = [], {}, {}
    for e in plan.entries:
        ref = plan.reference(e)
        t2 = np.arange(0.0, ref.duration_s + 0.1, 1 / 2000.0)
        r2 = np.column_stack([np.interp(t2, ref.t, ref.r[:, a]) for a in range(2)])
        run = machine.run(Trajectory(r2, 2000.0), seed=e.machine_seed)
        truth[e.index] = run.measured[: 5 * (ref.n - 1) + 1 : 5]
        steps = np.random.default_rng(e.index).choice([1, 2, 3], size=t2.size, p=[0.1, 0.8, 0.1])
        idx = np.unique(np.r_[0, np.cumsum(steps)])
        idx = idx[idx < t2.size]
        pre = np.arange(0.0, OFFSET_S - 1e-9, 1e-3)  # rest before the reference starts
        t_log = np.r_[pre, t2[idx] + OFFSET_S]
        ref_log = np.vstack([np.repeat(r2[:1], pre.size, 0), r2[idx]])
        meas_log = np.vstack([np.repeat(run.measured[:1], pre.size, 0), run.measured[idx]])
        raw[e.index] = (t_log, ref_log, meas_log)
        # even entries carry their plan entry in the name, odd ones are matched by content
        name = f"ref_{e.index:05d}_take1.csv" if e.index % 2 == 0 else f"stage_log_{e.index}.csv"
        logs.append(write_log(root / name, t_log, ref_log, meas_log))
    return {"root": root, "plan": plan, "logs": logs, "truth": truth, "raw": raw, "machine": machine}


# --------------------------------------------------------------------------- the plan


def test_the_plan_holds_collects_references_exactly(tmp_path: Path) -> None:
    machine = load_machine()
    cfg = small_config()
    plan = write_plan(machine, 0.2, 7, tmp_path / "p", config=cfg)
    entries = make_plan(0.2, 7, cfg)
    assert [e.index for e in plan.entries] == [e["index"] for e in entries]
    for e, expected in zip(plan.entries, entries, strict=True):
        ref = make_reference(expected, machine, cfg)
        got = plan.reference(e)
        assert np.array_equal(got.r, ref.r) and got.rate_hz == 400.0 and e.samples == ref.n
        assert e.kind == expected["kind"] and e.machine_seed == expected["machine_seed"]
    obj = json.loads((tmp_path / "p" / PLAN_MANIFEST).read_text())
    assert obj["format"] == "precomp-plan/1" and obj["machine"] == machine.name
    assert obj["preset_hash"] == machine.preset_hash and obj["preset"] == machine.preset
    # the same plan again completes it (a deleted file comes back), another seed is refused
    (tmp_path / "p" / plan.entries[0].file).unlink()
    again = write_plan(machine, 0.2, 7, tmp_path / "p", config=cfg)
    assert again.entries == plan.entries and (tmp_path / "p" / plan.entries[0].file).is_file()
    with pytest.raises(PrecompError, match="seed = 7, not 8"):
        write_plan(machine, 0.2, 8, tmp_path / "p", config=cfg)
    (tmp_path / "q").mkdir()
    (tmp_path / "q" / "notes.txt").write_text("mine")
    with pytest.raises(PrecompError, match="not empty and holds no plan"):
        write_plan(machine, 0.2, 7, tmp_path / "q", config=cfg)


def test_excite_cli_writes_the_plan_of_the_api(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["excite", "--minutes", "0.2", "-o", str(tmp_path / "cli"), "--seed", "2", "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    api = write_plan(load_machine(), 0.2, 2, tmp_path / "api")
    assert out["files"] == len(api.entries) and out["rate_hz"] == 400.0 and out["machine"] == "xy_linear_motor"
    assert read_plan(tmp_path / "cli").entries == api.entries


def test_a_plan_file_changed_after_planning_is_refused(tmp_path: Path) -> None:
    plan = write_plan(load_machine(), 0.05, 0, tmp_path / "p", config=small_config())
    path = tmp_path / "p" / plan.entries[0].file
    path.write_text(path.read_text().replace("0,", "1e-9,", 1))
    with pytest.raises(PrecompError, match="changed since the plan was written"):
        plan.reference(plan.entries[0])


# --------------------------------------------------------------------------- import


def test_import_cli_end_to_end_then_identify(played: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    root, plan = played["root"], played["plan"]
    data = root / "data_cli"
    logs = [str(p) for p in played["logs"]]
    argv = ["import", *logs, "--plan", str(root / "plan"), "-o", str(data), "--columns", COLUMNS, "--units", "mm"]
    assert main([*argv, "--json", "--no-progress"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert sorted(r["entry"] for r in report["runs"]) == [e.name for e in plan.entries]
    assert {r["matched_by"] for r in report["runs"]} == {"name", "content"}
    for r in report["runs"]:
        assert abs(r["offset_ms"] - OFFSET_S * 1e3) < 0.5  # measured: < 1e-6 ms
        assert r["max_reference_deviation_um"] < 0.01
    manifest = json.loads((data / "dataset.json").read_text())
    assert manifest["format"] == "precomp-dataset/1" and manifest["complete"] is True
    assert manifest["preset_hash"] == played["machine"].preset_hash
    assert [r["file"] for r in manifest["runs"]] == [f"run_{e.index:05d}.mcap" for e in plan.entries]
    run = read_run(data / "run_00001.mcap")
    assert run.meta["machine"] == "xy_linear_motor" and run.meta["dataset_index"] == 1
    assert run.meta["preset"] == played["machine"].preset and run.meta["excitation"] == plan.entries[1].kind
    assert np.array_equal(run.reference.r, plan.reference(plan.entries[1]).r)
    lti = root / "lti.json"
    assert main(["identify", str(data), "-o", str(lti), "--no-refine", "--no-progress", "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert fit["meta"]["machine"] == "xy_linear_motor" and fit["dc_gain_error"] < 1e-2


@pytest.mark.parametrize(
    ("units", "time_units", "scale", "t_scale"),
    [("mm", "s", 1e3, 1.0), ("counts:1e-8", "ms", 1e8, 1e3)],
    ids=["mm", "counts"],
)
def test_imported_runs_match_the_played_ones(
    played: dict[str, Any], tmp_path: Path, units: str, time_units: str, scale: float, t_scale: float
) -> None:
    logs = []
    for i, (t, ref, meas) in played["raw"].items():
        if units.startswith("counts"):
            ref, meas = np.round(ref * scale) / scale, np.round(meas * scale) / scale
        logs.append(write_log(tmp_path / f"ref_{i:05d}.csv", t * t_scale, ref, meas, scale))
    done = import_logs(logs, played["root"] / "plan", tmp_path / "data", COLUMNS, units, time_units)
    errors = []
    for d in done:
        assert abs(d.offset_s - OFFSET_S) < 0.5e-3  # measured: < 1e-9 s (mm), < 1e-6 s (10 nm counts)
        errors.append(d.run.measured - played["truth"][d.entry.index])
    err = np.concatenate(errors)
    # measured (mm, 7 runs, 21 s): max 6.3 µm (at the sharp corners of the time-law shapes), RMS 0.16 µm;
    # linear resampling ([plan_import] measured_interpolation) gives 7.7 / 0.24 µm
    assert np.abs(err).max() < 8e-6 and np.sqrt(np.mean(err**2)) < 0.25e-6


# --------------------------------------------------------------------------- refusals


def refused(capsys: pytest.CaptureFixture[str], argv: list[str], out: Path, *expected: str) -> str:
    """Run the CLI; exit status 2, one stderr line naming ``expected``, and nothing written in ``out``."""
    out.mkdir(exist_ok=True)
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    for text in expected:
        assert text in lines[0], lines[0]
    assert list(out.iterdir()) == []
    return lines[0]


def _argv(played: dict[str, Any], logs: list[Path], out: Path, columns: str = COLUMNS) -> list[str]:
    plan = str(played["root"] / "plan")
    argv = ["import", *map(str, logs), "--plan", plan, "-o", str(out), "--no-progress", "--columns", columns]
    return [*argv, "--units", "mm"]


def test_a_wrong_column_is_one_line(played: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    columns = COLUMNS.replace("meas_y=Ypos", "meas_y=Ymeas")
    line = refused(capsys, _argv(played, played["logs"], tmp_path / "d", columns), tmp_path / "d", "'Ymeas'")
    assert "time_s, Xcmd, Ycmd, Xpos, Ypos" in line


def test_a_log_of_no_plan_entry_is_one_line(
    played: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    t, ref, meas = played["raw"][1]
    named = write_log(tmp_path / "ref_00099.csv", t, ref, meas)
    refused(capsys, _argv(played, [played["logs"][0], named], tmp_path / "d"), tmp_path / "d", "matches no entry")
    # by content: a log of a reference of another plan
    other = write_plan(load_machine(), 0.05, 99, tmp_path / "other", config=small_config())
    r = other.reference(other.entries[0])
    t = np.r_[np.arange(0.0, 0.02, 1e-3), r.t + 0.02]
    r_log = np.vstack([np.repeat(r.r[:1], 20, 0), r.r])
    foreign = write_log(tmp_path / "stage_log_x.csv", t, r_log, r_log)
    refused(capsys, _argv(played, [foreign], tmp_path / "d"), tmp_path / "d", "matches no entry of plan")


def test_a_reference_not_matching_its_entry_is_one_line(
    played: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    t, ref, meas = played["raw"][2]
    bumped = ref.copy()
    middle = (t > 1.0) & (t < 1.2)
    bumped[middle, 0] += 50e-6 * np.sin(np.pi * (t[middle] - 1.0) / 0.2) ** 2
    log = write_log(tmp_path / "ref_00002_bump.csv", t, bumped, meas)
    line = refused(
        capsys, _argv(played, [played["logs"][0], log], tmp_path / "d"), tmp_path / "d", "differs from plan entry"
    )
    assert "ref_00002 by up to 50.0 µm (axis x" in line and "allowed 1 µm" in line


def test_nan_and_time_that_does_not_increase_are_one_line(
    played: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    t, ref, meas = played["raw"][0]
    nan = meas.copy()
    nan[100, 1] = np.nan
    log = write_log(tmp_path / "ref_00000.csv", t, ref, nan)
    refused(capsys, _argv(played, [log], tmp_path / "d"), tmp_path / "d", "column Ypos at data row 101")
    back = t.copy()
    back[50] = back[48]
    log = write_log(tmp_path / "ref_00000.csv", back, ref, meas)
    refused(capsys, _argv(played, [log], tmp_path / "d"), tmp_path / "d", "time does not increase at data row 51")


def test_two_logs_of_one_entry_and_a_short_log_are_one_line(
    played: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    t, ref, meas = played["raw"][0]
    twin = write_log(tmp_path / "ref_00000_take2.csv", t, ref, meas)
    refused(capsys, _argv(played, [played["logs"][0], twin], tmp_path / "d"), tmp_path / "d", "one log each")
    keep = t < 1.5
    short = write_log(tmp_path / "ref_00000_short.csv", t[keep], ref[keep], meas[keep])
    refused(capsys, _argv(played, [short], tmp_path / "d"), tmp_path / "d", "falls short by", "at the end")


def test_options_are_checked_before_any_work(played: dict[str, Any], tmp_path: Path, capsys: Any) -> None:
    argv = _argv(played, played["logs"], tmp_path / "d")
    refused(capsys, [*argv[:-2], "--units", "furlong"], tmp_path / "d", "--units", "counts:RESOLUTION")
    refused(capsys, [*argv, "--time-units", "min"], tmp_path / "d", "--time-units")
    refused(capsys, _argv(played, played["logs"], tmp_path / "d", "t=a,q=b"), tmp_path / "d", "--columns", "'q'")
    plan = str(played["root"] / "plan")
    refused(
        capsys,
        ["import", str(played["logs"][0]), "-o", str(tmp_path / "d" / "r.mcap"), "--units", "mm"],
        tmp_path / "d",
        "--units: only with --plan",
    )
    refused(
        capsys,
        ["import", str(tmp_path / "none.csv"), "--plan", plan, "-o", str(tmp_path / "d"), "--no-progress"],
        tmp_path / "d",
        "no such file",
    )


def test_a_data_set_grows_by_new_entries_only(played: dict[str, Any], tmp_path: Path) -> None:
    plan_dir = played["root"] / "plan"
    first = import_logs(played["logs"][:2], plan_dir, tmp_path / "d", COLUMNS, "mm")
    assert json.loads((tmp_path / "d" / "dataset.json").read_text())["complete"] is False
    import_logs(played["logs"][2:], plan_dir, tmp_path / "d", COLUMNS, "mm")
    manifest = json.loads((tmp_path / "d" / "dataset.json").read_text())
    assert manifest["complete"] is True and len(manifest["runs"]) == len(played["plan"].entries)
    before = sorted(p.name for p in (tmp_path / "d").iterdir())
    with pytest.raises(PrecompError, match="already in"):
        import_logs([first[0].log], plan_dir, tmp_path / "d", COLUMNS, "mm")
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == before


def test_option_parsers() -> None:
    cmap = parse_columns("t=time,meas_y=Y", ("x", "y"))
    assert cmap.t == "time" and cmap.ref == {"x": "ref_x_m", "y": "ref_y_m"} and cmap.meas["y"] == "Y"
    u = parse_units("counts:1e-8", "us")
    assert u.position_m == 1e-8 and u.quantum_m == 1e-8 and u.time_s == 1e-6
    for bad in ("t", "t=a,t=b", "ref_z=a", "t=a,ref_x=a"):
        with pytest.raises(PrecompError):
            parse_columns(bad, ("x", "y"))
    for bad in ("counts", "counts:-1", "inch"):
        with pytest.raises(PrecompError):
            parse_units(bad)


EXTERNAL = """[machine]
name = "my_stage"
kind = "external"
axes = ["x", "y"]
rate_hz = {rate}

[limits]
workspace_m = [[-0.1, 0.1], [-0.05, 0.05]]
velocity_m_s = 0.5
acceleration_m_s2 = 5.0
"""


def test_excite_on_an_external_machine_and_the_machines_it_refuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ext = tmp_path / "my.toml"
    ext.write_text(EXTERNAL.format(rate=400), encoding="utf-8")
    assert main(["excite", "--machine", str(ext), "--minutes", "0.1", "-o", str(tmp_path / "p"), "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["machine"] == "my_stage"
    plan = read_plan(tmp_path / "p")
    for e in plan.entries:
        r = plan.reference(e).r
        assert np.all(np.abs(r[:, 0]) <= 0.1) and np.all(np.abs(r[:, 1]) <= 0.05)
    argv = ["collect", "--machine", str(ext), "--minutes", "0.1", "--no-progress", "-o"]
    refused(capsys, [*argv, str(tmp_path / "c")], tmp_path / "c", "--machine", "cannot drive", "precomp excite")
    ext.write_text(EXTERNAL.format(rate=1000), encoding="utf-8")
    argv = ["excite", "--machine", str(ext), "--minutes", "0.1", "--no-progress", "-o"]
    refused(capsys, [*argv, str(tmp_path / "e")], tmp_path / "e", "--machine", "1000 Hz", "400 Hz")
    argv[2] = "ball_screw_feed_drive"
    refused(capsys, [*argv, str(tmp_path / "e")], tmp_path / "e", "--machine", "two-axis")


def test_collect_and_learn_refuse_a_simulated_machine_at_another_rate_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # learn used to collect and train at 400 Hz and only then refuse the models for a 1 kHz machine
    text = preset_path(DEFAULT_PRESET).read_text(encoding="utf-8")
    fast = tmp_path / "fast.toml"
    fast.write_text(text.replace('name = "xy_linear_motor"', 'name = "xy_1khz"\nrate_hz = 1000.0', 1), "utf-8")
    collect = ["collect", "--machine", str(fast), "--minutes", "0.1", "--no-progress", "-o", str(tmp_path / "c")]
    refused(capsys, collect, tmp_path / "c", "--machine", "1000 Hz", "400 Hz")
    learn = ["learn", "--machine", str(fast), "--minutes", "0.1", "--budget-min", "0.1", "--no-progress"]
    refused(capsys, [*learn, "-o", str(tmp_path / "m")], tmp_path / "m", "--machine", "1000 Hz", "400 Hz")
