"""Options and output paths are checked before anything is computed: one error line naming the flag, exit 2, at once.

Each case runs ``precomp.cli.main`` in this process and times it: a refusal must come before any solve, run,
collection or training (well under a second here; the time limit leaves room for a loaded machine), and leave
no file behind.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from precomp.cli import main

LIMIT_S = 2.0  # a refusal is immediate; what it must not do takes from seconds (a run) to minutes (a solve)


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    """A reference CSV, a foreign-log CSV, a part SVG and a plain file, in a fresh folder (the working folder)."""
    t = np.arange(401) / 400.0
    ref = tmp_path / "ref.csv"
    np.savetxt(ref, np.c_[t, 0.001 * t, 0 * t], delimiter=",", header="t_s,x_m,y_m", comments="", fmt="%.9g")
    log = tmp_path / "log.csv"
    header = "t_s,ref_x_m,ref_y_m,meas_x_m,meas_y_m"
    np.savetxt(log, np.c_[t, t * 0, t * 0, t * 0, t * 0], delimiter=",", header=header, comments="", fmt="%.9g")
    part = tmp_path / "p.svg"
    part.write_text(
        '<svg xmlns="http://www.w3.org/2000/svg" width="60mm" height="60mm" viewBox="0 0 60 60">'
        '<circle cx="30" cy="30" r="20"/></svg>',
        encoding="utf-8",
    )
    plain = tmp_path / "afile"
    plain.write_text("not a folder\n", encoding="utf-8")
    return {"ref": ref, "log": log, "part": part, "file": plain, "dir": tmp_path}


def refused(capsys, argv: list[str], flag: str, *needles: str, limit_s: float = LIMIT_S) -> str:
    """``main(argv)``: exit 2, one stderr line ``precomp: error: FLAG: ...`` with ``needles``, within ``limit_s``."""
    t0 = time.perf_counter()
    status = main([str(a) for a in argv])
    elapsed = time.perf_counter() - t0
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert status == 2, captured.err
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"precomp: error: {flag}: "), lines[0]
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert captured.out == ""
    assert elapsed < limit_s, f"refused only after {elapsed:.1f} s: {lines[0]}"
    return lines[0]


def listing(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


# --------------------------------------------------------------------------- output paths


def test_unknown_suffixes_are_refused_before_solving(files, capsys):
    d = files["dir"]
    before = listing(d)
    refused(capsys, ["optimize", files["part"], "--amax", "1", "-o", d / "out.txt"], "-o", "'.txt'", ".csv")
    refused(capsys, ["optimize", files["part"], "--amax", "1", "--plot", d / "x.mcap"], "--plot", ".png")
    refused(capsys, ["baseline", files["part"], "--time", "1", "-o", d / "r.mcap"], "-o", ".csv, .npz")
    refused(capsys, ["run", files["ref"], "-o", d / "run.csv"], "-o", ".mcap")
    refused(capsys, ["identify", files["ref"], "-o", d / "lti.txt"], "-o", ".json")
    assert listing(d) == before


def test_an_input_is_never_an_output(files, capsys, monkeypatch):
    d = files["dir"]
    before = {p: p.read_bytes() for p in d.iterdir()}
    refused(capsys, ["run", files["ref"], "-o", files["ref"]], "-o", "also an input")
    refused(capsys, ["import", files["log"], "-o", files["log"]], "-o", "also an input")
    refused(capsys, ["evaluate", files["ref"], "--geometry", files["part"], "--plot", files["part"]], "--plot", "input")
    refused(capsys, ["optimize", files["part"], "--amax", "1", "--plot", files["part"]], "--plot", "also an input")
    monkeypatch.chdir(d)  # the same file by another name
    refused(capsys, ["run", "./ref.csv", "-o", Path("..") / d.name / "ref.csv"], "-o", "also an input")
    assert {p: p.read_bytes() for p in d.iterdir()} == before


def test_output_folders_and_parents_must_be_folders(files, capsys):
    plain = files["file"]
    refused(capsys, ["collect", "-o", plain, "--minutes", "1"], "-o", "is a file, not a folder")
    refused(capsys, ["sweep", "letter_r", "--amax", "1", "-o", plain], "-o", "is a file, not a folder")
    refused(capsys, ["train", files["dir"], "-o", plain], "-o", "is a file, not a folder")
    refused(capsys, ["baseline", files["part"], "--time", "1", "-o", plain / "r.csv"], "-o", "is a file")
    refused(capsys, ["baseline", files["part"], "--time", "1", "-o", files["dir"]], "-o", "is a folder")
    assert plain.read_text(encoding="utf-8") == "not a folder\n"


def test_outputs_in_pseudo_filesystems_are_refused(files, capsys):
    refused(capsys, ["baseline", files["part"], "--time", "1", "-o", "/proc/r.csv"], "-o", "/proc")
    refused(capsys, ["collect", "-o", "/sys/data", "--minutes", "1"], "-o", "/sys")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_a_folder_without_write_permission_is_refused(files, capsys):
    locked = files["dir"] / "locked"
    locked.mkdir(mode=0o500)
    try:
        refused(capsys, ["baseline", files["part"], "--time", "1", "-o", locked / "r.csv"], "-o", "cannot write")
    finally:
        locked.chmod(0o700)


def test_the_program_file_of_a_part_with_two_contours_is_checked_before_solving(files, capsys):
    """A part of two contours is one program, one file: a folder in its way is found before solving."""
    frame = files["dir"] / "frame.svg"
    frame.write_text(
        '<svg xmlns="http://www.w3.org/2000/svg" width="60mm" height="60mm" viewBox="0 0 60 60">'
        '<path d="M 10 10 L 50 10 L 50 50 L 10 50 Z M 20 20 L 20 40 L 40 40 L 40 20 Z"/></svg>',
        encoding="utf-8",
    )
    (files["dir"] / "out.pvt.csv").mkdir()
    argv = ["optimize", frame, "--amax", "1", "-o", files["dir"] / "out.pvt.csv"]
    refused(capsys, argv, "-o", "is a folder", limit_s=5.0)  # the part and machine are loaded first


# --------------------------------------------------------------------------- numbers


@pytest.mark.parametrize(
    ("argv", "flag", "needle"),
    [
        (["optimize", "PART", "--amax", "1", "--seed", "-1"], "--seed", "from 0 to 4294967295"),
        (["optimize", "PART", "--amax", "1", "--seed", str(2**40)], "--seed", "from 0"),
        (["optimize", "PART", "--amax", "0"], "--amax", "positive"),
        (["optimize", "PART", "--amax", "nan"], "--amax", "positive"),
        (["optimize", "PART", "--amax", "1", "--vmax", "inf"], "--vmax", "positive"),
        (["optimize", "PART", "--amax", "1", "--tol-um", "-5"], "--tol-um", "positive"),
        (["optimize", "PART", "--amax", "1", "--contour", "-1"], "--contour", "at least 0"),
        (["optimize", "PART", "--amax", "1", "--models", "DIR/nothing"], "--models", "no such model folder"),
        (["run", "REF", "-o", "DIR/r.mcap", "--seed", "-1"], "--seed", "from 0"),
        (["baseline", "PART", "--time", "0", "-o", "DIR/r.csv"], "--time", "positive"),
        (["baseline", "PART", "--time", "1", "--rate-hz", "-400", "-o", "DIR/r.csv"], "--rate-hz", "positive"),
        (["baseline", "PART", "--time", "1", "--contour", "-2", "-o", "DIR/r.csv"], "--contour", "at least 0"),
        (["evaluate", "REF", "--geometry", "PART", "--tol-um", "0"], "--tol-um", "positive"),
        (["collect", "-o", "DIR/d", "--minutes", "-1"], "--minutes", "positive"),
        (["collect", "-o", "DIR/d", "--minutes", "1", "--workers", "0"], "--workers", "at least 1"),
        (["collect", "-o", "DIR/d", "--minutes", "1", "--seed", "-4"], "--seed", "from 0"),
        (["train", "DIR", "-o", "DIR/m", "--lr", "nan"], "--lr", "positive"),
        (["train", "DIR", "-o", "DIR/m", "--lr", "-0.1"], "--lr", "positive"),
        (["train", "DIR", "-o", "DIR/m", "--batch-size", "0"], "--batch-size", "at least 1"),
        (["train", "DIR", "-o", "DIR/m", "--epochs", "0"], "--epochs", "at least 1"),
        (["train", "DIR", "-o", "DIR/m", "--max-time-s", "-1"], "--max-time-s", ">= 0"),
        (["train", "DIR", "-o", "DIR/m", "--threads", "-1"], "--threads", "at least 0"),
        (["train", "DIR", "-o", "DIR/m", "--workers", "0"], "--workers", "at least 1"),
        (["train", "DIR", "-o", "DIR/m", "--generations", "0"], "--generations", "at least 1"),
        (["train", "DIR", "-o", "DIR/m", "--seed", "-1"], "--seed", "from 0"),
        (["train", "DIR", "-o", "DIR/m", "--axes", ","], "--axes", "axis names"),
        (["train", "DIR", "-o", "DIR/m", "--generation-settings", "DIR/g.toml"], "--generation-settings", ">= 2"),
        (
            ["train", "DIR", "-o", "DIR/m", "--generations", "2", "--generation-settings", "DIR/g.toml"],
            "--generation-settings",
            "no such configuration file",
        ),
        (["identify", "DIR", "-o", "DIR/lti.json", "--order", "0"], "--order", "at least 1"),
        (["sweep", "letter_r", "--amax", "1", "-o", "DIR/s", "--workers", "0"], "--workers", "at least 1"),
        (["sweep", "letter_r", "--amax", "1", "-o", "DIR/s", "--tol-um", "0"], "--tol-um", "positive"),
        (["sweep", "letter_r", "--amax", "1", "-o", "DIR/s", "--seed", "-1"], "--seed", "from 0"),
        (["feedforward", "run", "--seed", "-1"], "--seed", "from 0"),
        (["feedforward", "run", "--velocity-mm-s", "nan"], "--velocity-mm-s", "finite"),
    ],
)
def test_numbers_that_cannot_work_are_refused_at_once(files, capsys, argv, flag, needle):
    names = {"PART": files["part"], "REF": files["ref"], "DIR": files["dir"]}
    args = [str(names.get(a, a)) for a in argv]
    args = [a.replace("DIR", str(files["dir"])) if a.startswith("DIR/") else a for a in args]
    before = listing(files["dir"])
    refused(capsys, args, flag, needle)
    assert listing(files["dir"]) == before


def test_a_generation_settings_file_is_read_like_the_package_one(files, capsys):
    """``train --generation-settings``: a copy of generations.toml with a value that cannot work is refused in one
    line naming the flag and the key, before any data is read; a good copy passes on to the data (here: none)."""
    from precomp.workflows.generations import CONFIG_PATH

    text = CONFIG_PATH.read_text(encoding="utf-8")
    bad, good = files["dir"] / "bad.toml", files["dir"] / "good.toml"
    assert "rectilinear_fraction = 0.5" in text
    bad.write_text(text.replace("rectilinear_fraction = 0.5", "rectilinear_fraction = 1.5"), encoding="utf-8")
    good.write_text(text.replace("rectilinear_fraction = 0.5", "rectilinear_fraction = 0.0"), encoding="utf-8")
    argv = ["train", files["dir"] / "empty", "-o", files["dir"] / "m", "--generations", "2"]
    (files["dir"] / "empty").mkdir()
    refused(capsys, [*argv, "--generation-settings", bad], "--generation-settings", "rectilinear_fraction")
    assert main([str(a) for a in [*argv, "--generation-settings", good]]) == 2
    err = capsys.readouterr().err
    assert "--generation-settings" not in err and "empty" in err  # refused for the data, not the settings
    assert not (files["dir"] / "m").exists()


# --------------------------------------------------------------------------- sizes that cannot fit


def test_samples_beyond_the_limit_are_refused_with_the_limit_and_a_way_around(files, capsys):
    out = files["dir"] / "r.csv"
    line = refused(capsys, ["baseline", files["part"], "--time", "1e6", "-o", out], "--time", "4e+08 samples")
    assert "1e+07" in line and "lower --time or --rate-hz" in line
    refused(capsys, ["baseline", files["part"], "--time", "1", "--rate-hz", "1e9", "-o", out], "--time", "1e+07")
    refused(capsys, ["baseline", files["part"], "--time", "1e308", "-o", out], "--time", "lower --time")
    assert not out.exists()


def test_collections_beyond_the_limit_are_refused(files, capsys):
    line = refused(capsys, ["collect", "-o", files["dir"] / "d", "--minutes", "1e9"], "--minutes", "10000")
    assert "collect 10000 or fewer" in line
    assert not (files["dir"] / "d").exists()


def test_a_sweep_of_too_many_amax_values_is_refused(files, capsys):
    argv = ["sweep", "letter_r", "--amax", "1:2:1000000000", "-o", files["dir"] / "s"]
    refused(capsys, argv, "--amax", "more than the 1000")
    assert not (files["dir"] / "s").exists()


def test_a_reference_too_long_for_one_run_is_refused_before_running(files, capsys):
    from precomp.cli._common import MAX_RUN_SAMPLES
    from precomp.trajectory import Trajectory, save

    big = files["dir"] / "big.npz"
    save(Trajectory(np.zeros((MAX_RUN_SAMPLES + 1, 2)), rate_hz=400.0), big)
    line = refused(capsys, ["run", big, "-o", files["dir"] / "run.mcap"], str(big), "split it into shorter runs")
    assert "5000 s at 400 Hz" in line
    assert not (files["dir"] / "run.mcap").exists()
