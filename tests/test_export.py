"""precomp.export: program files (CSV, PVT, NPZ) round trip exactly, are limit-checked, and play like the program."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from precomp import trajectory
from precomp.errors import LimitViolation, PrecompError
from precomp.export import pvt_velocity, read_program, write_program
from precomp.geometry import Contour
from precomp.job import Program, assemble
from precomp.metrics import l1_l2_linf
from precomp.trajectory import Limits, Trajectory

RATE = 400.0
LIMITS = Limits.from_values([-0.19, 0.19], 1.5, 40.0)
PVT_HEADER = "t_s,x_m,vx_m_s,y_m,vy_m_s,tool\n"
CIRCLES = (((0.0, 0.0), 0.004, 0.5), ((0.03, 0.02), 0.003, 0.4))


def circle(centre: tuple[float, float], radius: float) -> Contour:
    phi = np.linspace(0.0, 2 * math.pi, 4000, endpoint=False)
    return Contour(np.c_[centre[0] + radius * np.cos(phi), centre[1] + radius * np.sin(phi)], name="circle")


def lap(centre: tuple[float, float], radius: float, time_s: float) -> Trajectory:
    """One lap from rest to rest (raised-cosine progress) starting at angle 0."""
    t = np.arange(round(time_s * RATE) + 1) / RATE
    theta = math.pi * (1 - np.cos(math.pi * t / time_s))
    return Trajectory(np.c_[centre[0] + radius * np.cos(theta), centre[1] + radius * np.sin(theta)], rate_hz=RATE)


@pytest.fixture(scope="module")
def program() -> Program:
    """Two circles joined by a move and a dwell: about 1.4 s."""
    return assemble([lap(*c) for c in CIRCLES], LIMITS, 1.5, 1.0, dwell_s=0.1)


@pytest.mark.parametrize("name", ["job.csv", "job.pvt.csv", "job.npz"])
def test_a_program_reads_back_exactly(program, tmp_path, name):
    path = write_program(program, tmp_path / name, LIMITS)
    back = read_program(path)
    assert np.array_equal(back.trajectory.r, program.trajectory.r)
    assert np.array_equal(back.tool, program.tool)
    assert back.segments == program.segments
    assert back.rate_hz == pytest.approx(RATE, rel=1e-12)
    # precomp run reads the same positions (the tool and velocity columns aside)
    assert np.array_equal(trajectory.load(path).r, program.trajectory.r)


def test_the_csv_and_pvt_columns(program, tmp_path):
    csv = write_program(program, tmp_path / "job.csv", LIMITS).read_text().splitlines()
    assert csv[0] == "t_s,x_m,y_m,tool" and len(csv) == program.trajectory.n + 1
    pvt = write_program(program, tmp_path / "job.pvt.csv", LIMITS)
    assert pvt.read_text().splitlines()[0] == "t_s,x_m,vx_m_s,y_m,vy_m_s,tool"
    table = np.loadtxt(pvt, delimiter=",", skiprows=1)
    r = program.trajectory.r
    assert np.array_equal(table[[0, -1]][:, [2, 4]], np.zeros((2, 2)))  # at rest at both ends
    k = 100
    assert table[k, 2] == pytest.approx((r[k + 1, 0] - r[k - 1, 0]) * RATE / 2, rel=1e-12)
    assert np.array_equal(pvt_velocity(r, RATE)[:, 1], table[:, 4])


def test_a_program_beyond_the_limits_is_refused_and_nothing_is_written(program, tmp_path):
    tight = Limits.from_values([-0.19, 0.19], 1.5, 0.2)  # the circles need ~0.5 m/s²
    for name in ("job.csv", "job.pvt.csv", "job.npz"):
        with pytest.raises(LimitViolation, match="in contour 0: acceleration limit exceeded"):
            write_program(program, tmp_path / name, tight)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(PrecompError, match="unknown program format"):
        write_program(program, tmp_path / "job.txt", LIMITS)


def _write(path, text: str):
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("name", "text", "needle"),
    [
        ("a.csv", "t_s,x_m,y_m\n0,0,0\n0.0025,0,0\n", "missing column(s) tool"),
        ("b.csv", "t_s,x_m,y_m,tool\n0,0,0,1\n0.0025,nan,0,1\n", "NaN"),
        ("c.csv", "t_s,x_m,y_m,tool\n0,0,0,1\n0.0025,0,0,1\n0.01,0,0,1\n", "non-uniform time"),
        ("d.csv", "t_s,x_m,y_m,tool\n0,0,0,1\n0.0025,0,0,0.5\n", "tool column must hold 0 or 1"),
        ("e.pvt.csv", PVT_HEADER + "0,0,0,0,0,1\n0.0025,0.001,5,0,0,1\n0.005,0.002,0,0,0,1\n", "vx_m_s"),
        ("f.npz", "not a zip", "not a precomp program NPZ"),
        ("g.csv", "", "not a numeric CSV"),
    ],
)
def test_a_malformed_program_file_is_one_error_line(tmp_path, name, text, needle):
    path = _write(tmp_path / name, text)
    with pytest.raises(PrecompError) as info:
        read_program(path)
    message = str(info.value)
    assert needle in message and "\n" not in message


def test_an_npz_without_the_program_arrays_is_refused(tmp_path):
    path = tmp_path / "ref.npz"
    np.savez(path, t=np.arange(3) / RATE, r=np.zeros((3, 2)), meta=json.dumps({}))
    with pytest.raises(PrecompError, match="no array tool, segments"):
        read_program(path)
    bad = tmp_path / "bad.npz"
    np.savez(bad, t=np.arange(3) / RATE, r=np.zeros((3, 2)), tool=np.ones(3, bool), meta="{}", segments="[1]")
    with pytest.raises(PrecompError, match="segment must be an object"):
        read_program(bad)


def test_trajectory_load_reads_the_tool_column_and_refuses_bad_flags(tmp_path):
    good = _write(tmp_path / "j.csv", "t_s,x_m,y_m,tool\n0,0.001,0,1\n0.0025,0.002,0,0\n")
    assert trajectory.load(good).r[:, 0].tolist() == [0.001, 0.002]
    bad = _write(tmp_path / "k.csv", "t_s,x_m,y_m,tool\n0,0.001,0,1\n0.0025,0.002,0,3\n")
    with pytest.raises(PrecompError, match="tool column must hold 0 or 1"):
        trajectory.load(bad)


def test_exports_played_on_the_stage_measure_as_the_program_does(program, tmp_path, stage):
    contours = [circle(c, r) for c, r, _ in CIRCLES]
    segments = program.contour_segments

    def measure(traj: Trajectory) -> list[np.ndarray]:
        run = stage.run(traj, seed=4)
        out = []
        for contour, seg in zip(contours, segments, strict=True):
            m = l1_l2_linf(run.measured[seg.start : seg.stop], contour)
            out.append(np.array([m.l1_m, m.l2_m, m.linf_m]))
        return out

    internal = measure(program.trajectory)
    assert all(m[2] < 100e-6 for m in internal)  # the stage follows the circles
    for name in ("job.csv", "job.pvt.csv"):
        played = measure(trajectory.load(write_program(program, tmp_path / name, LIMITS)))
        for got, want in zip(played, internal, strict=True):
            assert np.abs(got - want).max() < 0.1e-6, name
