"""A machine is a file: bundled and external machine files, their checks, ``precomp machine new|show``,
``--machine`` on the commands, and the models' machine as the default."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from precomp.cli import main
from precomp.errors import LimitViolation, PrecompError
from precomp.ident.bundle import ModelBundle
from precomp.ident.io import machine_of_models
from precomp.machine import ExternalMachine, load_machine
from precomp.machine.presets import (
    DEFAULT_PRESET,
    TEMPLATE,
    bundled_presets,
    check_preset,
    load_preset,
    preset_hash,
    preset_path,
)
from precomp.trajectory import Trajectory

EXTERNAL = tomllib.loads(TEMPLATE.read_text(encoding="utf-8"))


def one_error_line(capsys, argv: list[str]) -> str:
    """``main(argv)`` exits 2 with exactly one ``precomp: error:`` line on stderr; returns it."""
    status = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and err[0].startswith("precomp: error: "), err
    return err[0]


@pytest.mark.parametrize("name", bundled_presets())
def test_every_bundled_machine_file_loads_and_keeps_its_name(name: str) -> None:
    preset = load_preset(name)
    assert preset["machine"]["name"] == name


def test_a_second_simulated_xy_machine_is_bundled_and_differs() -> None:
    xy = [n for n in bundled_presets() if load_preset(n)["machine"]["kind"] == "simulated_stage"]
    assert len(xy) >= 2
    assert len({preset_hash(load_preset(n)) for n in xy}) == len(xy)


@pytest.mark.parametrize(
    "name", [n for n in bundled_presets() if load_preset(n)["machine"]["kind"] == "simulated_stage"]
)
def test_every_simulated_xy_machine_tracks_a_circle_within_its_limits(name: str) -> None:
    machine = load_machine(name)
    t = np.arange(0.0, 1.0, 1 / 400.0)
    ramp = np.clip(np.minimum(t, 1.0 - t) / 0.25, 0, 1)
    ramp = ramp * ramp * (3 - 2 * ramp)  # smoothstep in and out of a 10 mm circle at 2 Hz, from rest to rest
    phase = 2 * np.pi * 2.0 * t
    ref = Trajectory(np.column_stack([0.01 * np.sin(phase) * ramp, 0.01 * (1 - np.cos(phase)) * ramp]), 400.0)
    assert machine.check(ref) == []
    run = machine.run(ref, seed=1)
    assert not run.limiter.any()
    # the output lags the streamed reference by a few samples (the setpoint delay and the loop): the best-aligned
    # error says it follows, and not perfectly
    error = min(np.abs(run.measured[k:] - ref.r[: ref.n - k]).max() for k in range(6))
    assert 1e-7 < error < 0.5e-3, f"{name}: {error * 1e6:.1f} µm"  # of a 10 mm circle at 0.13 m/s
    assert np.array_equal(machine.run(ref, seed=1).measured, run.measured)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda p: p.pop("machine"), "no [machine] table"),
        (lambda p: p["machine"].update(kind="robot"), "kind 'robot' is not known"),
        (lambda p: p["machine"].update(axes=["x", "x"]), "distinct axis names"),
        (lambda p: p["machine"].update(rate_hz=-1.0), "rate_hz: must be positive"),
        (lambda p: p["limits"].update(workspace_m=[[0.1, -0.1], [-0.1, 0.1]]), "min < max"),
        (lambda p: p["limits"].update(velocity_m_s=[0.5, "fast"]), "velocity_m_s: expected"),
        (lambda p: p["limits"].update(acceleration_m_s2=0.0), "acceleration_m_s2: must be positive"),
        (lambda p: p["limits"].update(jerk_m_s3=float("nan")), "jerk_m_s3: expected finite"),
        (lambda p: p["motor"].update(pitch=0.004), "[motor] pitch: unknown key"),
    ],
)
def test_a_malformed_machine_file_is_refused_in_one_line(change, needle: str) -> None:
    preset = json.loads(json.dumps(EXTERNAL))
    change(preset)
    with pytest.raises(PrecompError, match=None) as info:
        check_preset(preset, "my.toml")
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_a_simulated_file_missing_a_table_is_one_line(tmp_path: Path) -> None:
    text = preset_path(DEFAULT_PRESET).read_text(encoding="utf-8")
    broken = tmp_path / "broken.toml"
    broken.write_text(text.replace("[friction]", "[friktion]"), encoding="utf-8")
    with pytest.raises(PrecompError, match="not a valid simulated_stage description .*friction"):
        load_machine(broken)


def test_an_external_machine_is_described_not_driven() -> None:
    machine = load_machine(dict(EXTERNAL))
    assert isinstance(machine, ExternalMachine) and not machine.can_run
    assert machine.rate_hz == 400.0
    np.testing.assert_allclose(machine.jerk_m_s3, [2000.0, 2000.0])
    assert machine.motor == {"magnet_pitch_m": [0.004, 0.004], "pole_pair_period_m": [0.024, 0.024]}
    t = np.arange(200) / 400.0
    ref = Trajectory(np.column_stack([0.01 * t, 0 * t]), rate_hz=400.0)
    assert machine.check(ref) == []
    with pytest.raises(PrecompError, match="external machine: precomp cannot run it"):
        machine.run(ref)
    with pytest.raises(LimitViolation, match="takes references at 400 Hz"):
        machine.check(Trajectory(ref.r, rate_hz=1000.0))
    with pytest.raises(LimitViolation, match="position limit"):
        machine.check(Trajectory(ref.r + 0.2, rate_hz=400.0))


def test_machine_new_writes_a_template_that_loads_and_never_overwrites(tmp_path: Path, capsys) -> None:
    out = tmp_path / "my_stage.toml"
    assert main(["machine", "new", str(out)]) == 0
    preset = load_preset(out)
    assert preset["machine"] == {**EXTERNAL["machine"], "name": "my_stage"}
    assert "#" in out.read_text()  # commented
    before = out.read_bytes()
    assert "exists" in one_error_line(capsys, ["machine", "new", out])
    assert out.read_bytes() == before


def test_machine_new_from_a_bundled_machine_renames_it(tmp_path: Path) -> None:
    out = tmp_path / "copy.toml"
    assert main(["machine", "new", str(out), "--from", "xy_linear_motor", "--name", "our_stage"]) == 0
    copy, original = load_preset(out), load_preset("xy_linear_motor")
    assert copy["machine"]["name"] == "our_stage"
    assert {k: v for k, v in copy.items() if k != "machine"} == {k: v for k, v in original.items() if k != "machine"}
    assert preset_hash(copy) != preset_hash(original)


def test_machine_show_prints_what_precomp_uses(tmp_path: Path, capsys) -> None:
    assert main(["machine", "show", "xy_heavy_gantry", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "xy_heavy_gantry" and info["can_run"] and info["rate_hz"] == 400.0
    assert info["limits"]["x"]["workspace_mm"] == [-250.0, 250.0]
    assert info["hash"] == preset_hash(load_preset("xy_heavy_gantry"))
    out = tmp_path / "m.toml"
    main(["machine", "new", str(out)])
    capsys.readouterr()
    assert main(["machine", "show", str(out)]) == 0
    text = capsys.readouterr().out
    assert "kind external" in text and "jerk 2000 m/s³" in text and "cannot drive it" in text
    assert "unknown machine 'nope'" in one_error_line(capsys, ["machine", "show", "nope"])


def test_the_shipped_models_default_to_their_machine_and_refuse_another() -> None:
    machine, models = ModelBundle.load_with_machine(None)
    assert machine.name == "xy_linear_motor" and models.machine == "xy_linear_motor"
    with pytest.raises(PrecompError) as info:
        ModelBundle.load_with_machine(None, "xy_heavy_gantry")
    message = str(info.value)
    assert "xy_linear_motor" in message and "xy_heavy_gantry" in message and "\n" not in message


def test_models_carry_their_machine_file_when_it_is_not_bundled() -> None:
    own = {**EXTERNAL, "machine": {**EXTERNAL["machine"], "name": "lab_stage"}}
    meta = {"machine": "lab_stage", "preset_hash": preset_hash(own), "machine_file": own}
    assert machine_of_models(meta, "metadata.json") == own
    with pytest.raises(PrecompError, match="lab_stage .* not bundled .* --machine FILE.toml"):
        machine_of_models({"machine": "lab_stage", "preset_hash": "0" * 16}, "metadata.json")


def test_optimize_refuses_another_machines_models_in_one_line(capsys) -> None:
    line = one_error_line(capsys, ["optimize", "letter_r.svg", "--amax", "1", "--machine", "xy_heavy_gantry"])
    assert "xy_linear_motor" in line and "xy_heavy_gantry" in line


def test_run_refuses_an_external_machine_and_writes_nothing(tmp_path: Path, capsys) -> None:
    machine_file = tmp_path / "ext.toml"
    main(["machine", "new", str(machine_file)])
    t = np.arange(401) / 400.0
    ref = tmp_path / "ref.csv"
    np.savetxt(ref, np.c_[t, 0.001 * t, 0 * t], delimiter=",", header="t_s,x_m,y_m", comments="", fmt="%.9g")
    capsys.readouterr()
    out = tmp_path / "run.mcap"
    line = one_error_line(capsys, ["run", ref, "-o", out, "--machine", machine_file])
    assert "external machine" in line and not out.exists()


def test_baseline_checks_the_named_machines_workspace(tmp_path: Path, capsys) -> None:
    # 220 mm off centre: inside the gantry's 250 mm, outside the default machine's 190 mm
    args = ["baseline", "letter_r.svg", "--time", "2", "--origin", "220,0"]
    assert main([*args, "-o", str(tmp_path / "a.csv"), "--machine", "xy_heavy_gantry"]) == 0
    capsys.readouterr()
    line = one_error_line(capsys, [*args, "-o", tmp_path / "b.csv"])
    assert "workspace" in line or "outside" in line


def test_sweep_refuses_another_machines_models_before_any_cell(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sweep"
    line = one_error_line(capsys, ["sweep", "letter_r", "--amax", "1", "-o", out, "--machine", "xy_heavy_gantry"])
    assert line.startswith("precomp: error: --machine: ") and "xy_linear_motor" in line and not out.exists()


def test_a_part_on_a_one_axis_machine_is_one_line(tmp_path: Path, capsys) -> None:
    argv = ["baseline", "letter_r.svg", "--time", "1", "-o", tmp_path / "b.csv", "--machine", "ball_screw_feed_drive"]
    assert "an XY machine" in one_error_line(capsys, argv) and not (tmp_path / "b.csv").exists()


def _off_centre_machine(tmp_path: Path) -> Path:
    """The default machine file with its workspace moved to x 0..300 mm, y 0..200 mm (a workspace like many
    real stages', which does not hold the origin)."""
    text = preset_path(DEFAULT_PRESET).read_text(encoding="utf-8")
    text = text.replace('name = "xy_linear_motor"', 'name = "xy_off_centre"')
    text = text.replace("workspace_m = [[-0.19, 0.19], [-0.19, 0.19]]", "workspace_m = [[0.0, 0.3], [0.0, 0.2]]")
    text = text.replace("track_end_m = [[-0.21, 0.21], [-0.21, 0.21]]", "track_end_m = [[-0.02, 0.32], [-0.02, 0.22]]")
    assert "xy_off_centre" in text and "[[0.0, 0.3], [0.0, 0.2]]" in text
    path = tmp_path / "xy_off_centre.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_a_part_goes_to_the_workspace_centre_and_its_run_is_measured_there(tmp_path: Path, capsys) -> None:
    machine = _off_centre_machine(tmp_path)
    ref, run = tmp_path / "b.csv", tmp_path / "b.mcap"
    assert main(["baseline", "letter_r.svg", "--time", "2", "-o", str(ref), "--machine", str(machine)]) == 0
    xy = np.loadtxt(ref, delimiter=",", skiprows=1)[:, 1:3]
    centre = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    assert np.allclose(centre, [0.15, 0.10], atol=2e-3)  # the letter's box centre, not the start point's
    assert main(["run", str(ref), "-o", str(run), "--machine", str(machine)]) == 0
    capsys.readouterr()
    # evaluate places the part on the machine the log records: the same place as the baseline
    assert main(["evaluate", str(run), "--geometry", "letter_r.svg", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["linf_um"] < 200.0
    # placed on the default machine's centre instead, the run is ~180 mm away
    assert main(["evaluate", str(run), "--geometry", "letter_r.svg", "--json", "--machine", "xy_linear_motor"]) == 0
    assert json.loads(capsys.readouterr().out)["l2_um"] > 1e5


def test_a_negative_origin_is_taken_as_the_pair_it_is(tmp_path: Path, capsys) -> None:
    ref = tmp_path / "b.csv"
    assert main(["baseline", "letter_r.svg", "--time", "2", "-o", str(ref), "--origin", "-50,20"]) == 0
    xy = np.loadtxt(ref, delimiter=",", skiprows=1)[:, 1:3]
    assert np.allclose(0.5 * (xy.min(axis=0) + xy.max(axis=0)), [-0.05, 0.02], atol=2e-3)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(["baseline", "letter_r.svg", "--time", "2", "-o", str(ref), "--origin", "-50"])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 2 and len(err) == 1 and "--origin" in err[0] and "X,Y" in err[0], err


def test_the_check_machine_is_the_file_its_zoo_rows_were_measured_on() -> None:
    path = Path(__file__).resolve().parents[2] / "scripts" / "check_machines" / "xy_probe_mid.toml"
    machine = load_machine(str(path))
    assert machine.name == "xy_probe_mid" and machine.preset_hash == "7ad9d2b7e60cb846"  # docs/results/zoo.md
    assert machine.name not in bundled_presets()
