"""precomp.job: contour order, jerk-limited travel moves, programs within the limits at every sample, job metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from precomp.errors import LimitViolation, PrecompError
from precomp.geometry import Contour, Part
from precomp.job import (
    CONFIG_PATH,
    JobSettings,
    Program,
    Segment,
    assemble,
    combine_metrics,
    job_config,
    move_jerk,
    order_contours,
    travel_move,
)
from precomp.metrics import ContourMetrics
from precomp.trajectory import Limits, Trajectory, check_limits, derivatives

RATE = 400.0
LIMITS = Limits.from_values([-0.19, 0.19], 1.5, 40.0)


def square(x: float, y: float, side: float = 0.004, name: str = "sq") -> Contour:
    pts = np.array([[x, y], [x + side, y], [x + side, y + side], [x, y + side]])
    return Contour(pts, name=name)


def circle_reference(centre: tuple[float, float], radius: float, time_s: float = 0.5) -> Trajectory:
    """One lap of a circle from rest to rest (raised-cosine progress), starting at angle 0; |a| < 1 m/s² here."""
    t = np.arange(round(time_s * RATE) + 1) / RATE
    theta = math.pi * (1 - np.cos(math.pi * t / time_s))
    return Trajectory(np.c_[centre[0] + radius * np.cos(theta), centre[1] + radius * np.sin(theta)], rate_hz=RATE)


# --------------------------------------------------------------------------- order


def test_svg_order_is_the_parts_order_and_nearest_is_greedy():
    starts = [(0.0, 0.0), (0.05, 0.0), (0.01, 0.0), (0.04, 0.0)]
    part = Part([square(x, y, name=f"p#{i}") for i, (x, y) in enumerate(starts)], name="p")
    assert order_contours(part, "svg") == [0, 1, 2, 3]
    assert order_contours(part, "nearest") == [0, 2, 3, 1]
    assert order_contours(part, "nearest", start_m=(0.06, 0.0)) == [1, 3, 2, 0]
    assert order_contours(part, "nearest", among=[1, 0, 3]) == [1, 3, 0]
    assert order_contours(part, "svg", among=[3, 1]) == [3, 1]
    with pytest.raises(PrecompError, match="order"):
        order_contours(part, "random")
    with pytest.raises(PrecompError, match="no contour 7"):
        order_contours(part, "nearest", among=[0, 7])


# --------------------------------------------------------------------------- moves


def _single_axis_time(d: float, v: float, a: float, j: float) -> float:
    """Rest-to-rest time-optimal duration of a 1-D jerk-limited move of length d (the textbook cases)."""
    if v * j >= a * a:  # the acceleration limit is reached on the way to v
        d_full = v * (v / a + a / j)
        if d >= d_full:
            return d / v + v / a + a / j
        if d >= 2 * a**3 / j**2:  # a reached, v not: solve d = vp (vp/a + a/j) for the peak speed vp
            vp = (-(a * a / j) + math.sqrt((a * a / j) ** 2 + 4 * a * d)) / 2
            return 2 * (vp / a + a / j)
    return 4 * (d / (2 * j)) ** (1 / 3)  # neither: jerk up, down, down, up


@pytest.mark.parametrize("distance", [0.2, 0.02, 0.0005])
def test_a_travel_move_is_rest_to_rest_within_the_limits_and_time_optimal(distance):
    v, a, j = 1.0, 2.0, 100.0
    p0, p1 = np.array([-0.1, -0.02]), np.array([-0.1 + distance, -0.02])
    r = travel_move(p0, p1, v, a, j, RATE, margin=1.0)
    assert np.array_equal(r[0], p0) and np.array_equal(r[-1], p1)
    traj = Trajectory(r, rate_hz=RATE)
    assert check_limits(traj, Limits.from_values([-0.19, 0.19], v, a)) == []
    vel, acc = derivatives(traj)
    assert abs(vel[1]).max() < 1e-3 * v and abs(vel[-2]).max() < 1e-3 * v  # starts and stops at rest
    jerk = np.diff(acc, axis=0) * RATE
    assert np.abs(jerk).max() <= j * (1 + 1e-6)  # a third difference is a weighted mean of the jerk
    moved = (len(r) - 1) / RATE
    bound = _single_axis_time(distance, v, a, j)
    assert bound - 1e-9 <= moved < bound + 1 / RATE  # time-optimal to within the sample period


def test_a_diagonal_move_is_a_straight_line_and_no_slower_than_its_slowest_axis():
    p0, p1 = np.array([0.0, 0.0]), np.array([0.03, 0.01])
    v, a, j = np.array([1.0, 0.5]), np.array([2.0, 1.0]), np.array([100.0, 50.0])
    r = travel_move(p0, p1, v, a, j, RATE)
    d = (r - p0) @ np.array([-0.01, 0.03]) / math.hypot(0.03, 0.01)
    assert np.abs(d).max() < 1e-12  # phase-synchronised: on the line p0 → p1
    slowest = max(_single_axis_time(0.03, 1.0, 2.0, 100.0), _single_axis_time(0.01, 0.5, 1.0, 50.0))
    assert (len(r) - 1) / RATE >= slowest - 1e-9
    assert check_limits(Trajectory(r, rate_hz=RATE), Limits.from_values([-0.19, 0.19], v, a)) == []


def test_a_move_to_the_same_point_is_one_sample_and_bad_limits_are_refused():
    assert travel_move([0.01, 0.02], [0.01, 0.02], 1.0, 1.0, 10.0, RATE).shape == (1, 2)
    with pytest.raises(PrecompError, match="acceleration limit must be positive"):
        travel_move([0, 0], [0.01, 0], 1.0, 0.0, 10.0, RATE)


def test_the_jerk_is_the_machines_where_given_else_a_max_over_the_jerk_time():
    cfg = job_config()
    assert move_jerk([1.0, 2.0]) == pytest.approx(np.array([1.0, 2.0]) / cfg.moves.jerk_time_s)
    assert move_jerk([1.0, 2.0], np.array([7.0, 8.0])).tolist() == [7.0, 8.0]


# --------------------------------------------------------------------------- programs


def test_a_program_of_two_contours_passes_the_limits_at_every_sample_with_the_tool_off_between():
    refs = [circle_reference((0.0, 0.0), 0.004), circle_reference((0.03, 0.02), 0.003, 0.4)]
    program = assemble(refs, LIMITS, 1.5, 1.0, dwell_s=0.1, contours=[3, 1])
    assert check_limits(program.trajectory, LIMITS) == []
    kinds = [s.kind for s in program.segments]
    assert kinds == ["contour", "move", "dwell", "contour"]
    assert program.contours == [3, 1]
    contour_a, move, dwell, contour_b = program.segments
    assert np.array_equal(program.trajectory.r[contour_a.start : contour_a.stop], refs[0].r)
    assert np.array_equal(program.trajectory.r[contour_b.start : contour_b.stop], refs[1].r)
    assert program.tool[contour_a.start : contour_a.stop].all() and program.tool[contour_b.start :].all()
    assert not program.tool[move.start : dwell.stop].any()
    assert dwell.n == 1 + round(0.1 * RATE)
    assert np.all(program.trajectory.r[dwell.start : dwell.stop] == refs[1].r[0])
    tracing = (refs[0].n - 1 + refs[1].n - 1) / RATE
    assert program.tracing_s == pytest.approx(tracing)
    assert program.time_s == pytest.approx(tracing + program.moves_s)
    # the move keeps to a_max = 1 m/s² (the job's limit), not only to the machine's 40 m/s²
    _, acc = derivatives(program.piece(move))
    assert np.abs(acc).max() <= 1.0 * (1 + 1e-9)


def test_a_one_contour_part_is_a_program_without_moves():
    ref = circle_reference((0.0, 0.0), 0.004)
    program = assemble([ref], LIMITS, 1.5, 1.0)
    assert [s.kind for s in program.segments] == ["contour"]
    assert program.moves_s == pytest.approx(0.0, abs=1e-12) and program.tool.all()


def test_a_program_may_start_elsewhere_and_move_to_its_first_contour():
    ref = circle_reference((0.0, 0.0), 0.004)
    start = ref.r[0] + np.array([-0.0005, 0.0005])
    program = assemble([ref], LIMITS, 1.5, 1.0, dwell_s=0.05, start_m=start)
    move, dwell, contour = program.segments
    assert [s.kind for s in program.segments] == ["move", "dwell", "contour"] and program.contours == [0]
    assert np.array_equal(program.trajectory.r[0], start) and np.array_equal(
        program.trajectory.r[contour.start :], ref.r
    )
    assert dwell.n == 1 + round(0.05 * RATE) and np.all(program.trajectory.r[dwell.start : dwell.stop] == ref.r[0])
    assert not program.tool[: contour.start].any() and check_limits(program.trajectory, LIMITS) == []
    assert [s.kind for s in assemble([ref], LIMITS, 1.5, 1.0, start_m=ref.r[0]).segments] == ["dwell", "contour"]


def test_coincident_contour_ends_get_one_sample_at_rest_between_them():
    lap = circle_reference((0.0, 0.0), 0.004)
    ref = Trajectory(np.vstack([lap.r[:-1], lap.r[:1]]), rate_hz=RATE)  # ends exactly where it starts
    program = assemble([ref, ref], LIMITS, 1.5, 1.0, dwell_s=0.0)
    assert [(s.kind, s.n) for s in program.segments] == [("contour", ref.n), ("dwell", 1), ("contour", ref.n)]
    assert check_limits(program.trajectory, LIMITS) == []


def test_a_program_that_breaks_a_limit_says_where_and_by_how_much():
    ok = circle_reference((0.0, 0.0), 0.004)
    fast = circle_reference((0.03, 0.0), 0.004, time_s=0.05)  # ~600 m/s²: far over the machine's 40
    with pytest.raises(LimitViolation, match=r"in contour 1: acceleration limit exceeded .* over"):
        assemble([ok, fast], LIMITS, 1.5, 1.0)
    program = assemble([ok, fast], LIMITS, 1.5, 1.0, check=False)  # the baseline job: the limiter shapes it
    assert check_limits(program.trajectory, LIMITS)


def test_program_segments_must_tile_the_samples():
    traj = Trajectory(np.zeros((5, 2)), rate_hz=RATE)
    with pytest.raises(PrecompError, match="does not follow"):
        Program(traj, np.ones(5, bool), (Segment("contour", 0, 0, 2), Segment("move", 1, 3, 5)))
    with pytest.raises(PrecompError, match="segments end"):
        Program(traj, np.ones(5, bool), (Segment("contour", 0, 0, 4),))
    with pytest.raises(PrecompError, match="kind"):
        Program(traj, np.ones(5, bool), (Segment("jump", 0, 0, 5),))
    with pytest.raises(PrecompError, match="tool"):
        Program(traj, np.full(5, 2), (Segment("contour", 0, 0, 5),))


# --------------------------------------------------------------------------- metrics and settings


def test_job_metrics_are_sample_weighted_over_every_contour_sample():
    a = np.array([1.0, 3.0, 2.0]) * 1e-6
    b = np.array([4.0]) * 1e-6

    def norms(d: np.ndarray) -> ContourMetrics:
        return ContourMetrics(float(d.mean()), float(np.sqrt(np.mean(d * d))), float(d.max()), None)

    got = combine_metrics([norms(a), norms(b)], [3, 1], 2.0)
    want = norms(np.concatenate([a, b]))
    assert got.l1_m == pytest.approx(want.l1_m) and got.l2_m == pytest.approx(want.l2_m)
    assert got.linf_m == want.linf_m and got.time_s == 2.0


def test_job_settings_load_and_refuse_bad_values(tmp_path):
    cfg = JobSettings.load(CONFIG_PATH)
    assert cfg.with_dwell(0.0).dwell.before_contour_s == 0.0
    with pytest.raises(PrecompError, match="before_contour_s"):
        cfg.with_dwell(-1.0)
    bad = tmp_path / "job.toml"
    bad.write_text(CONFIG_PATH.read_text().replace("limit_margin = 0.999", "limit_margin = 1.5"))
    with pytest.raises(PrecompError, match="limit_margin"):
        JobSettings.load(bad)
