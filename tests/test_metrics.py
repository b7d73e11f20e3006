"""Contour deviation and eq. (11) norms on hand-computed cases, exactness against brute force, and speed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.metrics import ContourMetrics, build_index, closest, deviation, l1_l2_linf
from precomp.trajectory import Trajectory


def circle(radius_m: float, k: int, centre=(0.0, 0.0)) -> np.ndarray:
    """Closed polyline of k vertices on a circle, counter-clockwise from angle 0."""
    th = np.arange(k) * (2 * np.pi / k)
    return np.c_[centre[0] + radius_m * np.cos(th), centre[1] + radius_m * np.sin(th)]


class PolyContour:
    """Minimal stand-in for precomp.geometry.Contour: a closed polyline with .segments()."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = points

    def segments(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points, np.roll(self.points, -1, axis=0)


def brute_force(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance from each point to the closed polyline, every segment compared."""
    a, b = poly, np.roll(poly, -1, axis=0)
    d = b - a
    out = []
    for p in np.array_split(points, max(1, len(points) // 100)):
        rx, ry = p[:, :1] - a[:, 0], p[:, 1:] - a[:, 1]
        t = np.clip((rx * d[:, 0] + ry * d[:, 1]) / (d * d).sum(1), 0, 1)
        out.append(np.hypot(rx - t * d[:, 0], ry - t * d[:, 1]).min(axis=1))
    return np.concatenate(out)


def test_circle_traced_20um_outside_gives_20um_in_every_norm():
    radius = 0.02
    poly = circle(radius, 20000)  # chord sagitta R(1 - cos(pi/K)) = 0.25 nm
    rng = np.random.default_rng(1)
    phi = rng.uniform(0, 2 * np.pi, 5000)
    out = (radius + 20e-6) * np.c_[np.cos(phi), np.sin(phi)]
    m = l1_l2_linf(out, PolyContour(poly)).to_um_dict()
    for key in ("l1_um", "l2_um", "linf_um"):
        assert m[key] == pytest.approx(20.0, abs=0.01), key
    assert m["time_s"] is None


def test_progress_on_a_circle_is_the_arc_length_of_the_angle():
    radius = 0.02
    poly = circle(radius, 20000)
    phi = np.linspace(0.1, 2 * np.pi - 0.1, 50)
    out = (radius - 5e-6) * np.c_[np.cos(phi), np.sin(phi)]
    d, s = deviation(out, poly, return_progress=True)
    assert np.allclose(d, 5e-6, atol=1e-9)
    assert np.allclose(s, radius * phi, atol=1e-8)


def square(side_m: float) -> np.ndarray:
    return side_m * np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def test_square_corner_cut_by_a_45_degree_chord():
    side, d_corner = 0.01, 100e-6  # chord at 100 µm from the corner (10 mm, 10 mm)
    c = d_corner * math.sqrt(2)  # the chord cuts c off each edge
    # the output runs along the right edge up to y = side - c, then the chord to (side - c, side), then the top edge
    u = np.linspace(0.0, c, 201)  # position along the chord, measured from the top edge end
    chord = np.c_[side - c + u, side - u]
    right = np.c_[np.full(300, side), np.linspace(0.0, side - c, 300)]
    top = np.c_[np.linspace(side - c, 0.0, 300), np.full(300, side)]
    out = np.vstack([right, chord, top])
    # by hand: a chord point is u from the top edge and c - u from the right edge
    expected = np.concatenate([np.zeros(300), np.minimum(u, c - u), np.zeros(300)])
    dev = deviation(out, square(side))
    assert np.allclose(dev, expected, atol=1e-15)
    m = l1_l2_linf(out, square(side))
    assert m.linf_m == pytest.approx(d_corner / math.sqrt(2), rel=1e-12)  # at the chord's middle
    assert m.l1_m == pytest.approx(expected.mean(), rel=1e-12)
    assert m.l2_m == pytest.approx(math.sqrt(np.mean(expected**2)), rel=1e-12)


def test_points_inside_a_square_are_at_their_distance_to_the_nearest_edge():
    side = 0.01
    rng = np.random.default_rng(2)
    p = rng.uniform(0, side, (500, 2))
    expected = np.minimum.reduce([p[:, 0], p[:, 1], side - p[:, 0], side - p[:, 1]])
    assert np.allclose(deviation(p, square(side)), expected, atol=1e-15)


def test_points_exactly_on_segments_have_zero_deviation():
    rng = np.random.default_rng(3)
    poly = circle(0.03, 997) * rng.uniform(0.8, 1.2, (997, 1))  # irregular star-like polygon
    a, b = poly, np.roll(poly, -1, axis=0)
    seg = rng.integers(0, len(poly), 3000)
    t = rng.uniform(0, 1, (3000, 1))
    on = a[seg] + t * (b[seg] - a[seg])
    assert deviation(on, poly).max() < 1e-15
    assert deviation(poly, poly).max() == 0.0  # the vertices themselves


def test_exact_against_brute_force_with_very_uneven_segments():
    rng = np.random.default_rng(4)
    # a fine arc closed by one long straight segment, plus points near, inside and far outside
    arc = circle(0.02, 4000)[:3000]
    pts = np.vstack(
        [
            arc + rng.normal(0, 30e-6, arc.shape),
            rng.uniform(-0.03, 0.03, (1500, 2)),
            np.zeros((20, 2)),  # the centre: every segment of the arc is almost equally near
            rng.uniform(-1.0, 1.0, (200, 2)),
        ]
    )
    got = closest(pts, PolyContour(arc))
    assert np.allclose(got.distance_m, brute_force(pts, arc), rtol=0, atol=1e-15)


def test_nearest_of_several_contours_and_its_index():
    outer, hole = circle(0.03, 3000), circle(0.01, 1000)[::-1]
    rng = np.random.default_rng(5)
    r = rng.uniform(0.005, 0.035, 2000)
    phi = rng.uniform(0, 2 * np.pi, 2000)
    p = r[:, None] * np.c_[np.cos(phi), np.sin(phi)]
    got = closest(p, [PolyContour(outer), hole])
    both = np.c_[brute_force(p, outer), brute_force(p, hole)]
    assert np.allclose(got.distance_m, both.min(axis=1), atol=1e-15)
    decided = np.abs(both[:, 0] - both[:, 1]) > 1e-12
    assert np.array_equal(got.contour_index[decided], both.argmin(axis=1)[decided])


def test_index_can_be_reused_and_segment_arrays_are_accepted():
    poly = circle(0.02, 500)
    p = np.random.default_rng(6).uniform(-0.03, 0.03, (300, 2))
    index = build_index((poly, np.roll(poly, -1, axis=0)))
    assert np.array_equal(closest(p, index).distance_m, deviation(p, poly))


def test_metrics_of_a_trajectory_take_its_duration():
    poly = square(0.01)
    traj = Trajectory(np.c_[np.linspace(0, 0.01, 401), np.full(401, 0.0 - 3e-6)], rate_hz=400)
    m = l1_l2_linf(traj, poly)
    assert isinstance(m, ContourMetrics)
    assert m.time_s == pytest.approx(1.0)
    assert m.to_um_dict() == pytest.approx({"time_s": 1.0, "l1_um": 3.0, "l2_um": 3.0, "linf_um": 3.0})


@pytest.mark.parametrize(
    "points",
    [np.array([[0.0, np.nan]]), np.zeros((3, 3)), np.zeros((0, 2))],
    ids=["nan", "three-columns", "empty"],
)
def test_bad_points_are_user_errors(points):
    with pytest.raises(PrecompError):
        deviation(points, square(0.01))


def test_bad_geometry_is_a_user_error():
    with pytest.raises(PrecompError):
        deviation(np.zeros((2, 2)), [])
    with pytest.raises(PrecompError):
        deviation(np.zeros((2, 2)), "not a contour")


def test_100k_samples_against_10k_segments_under_one_second():
    poly = circle(0.05, 10000)
    rng = np.random.default_rng(7)
    phi = rng.uniform(0, 2 * np.pi, 100_000)
    out = (0.05 + rng.normal(0, 50e-6, phi.size))[:, None] * np.c_[np.cos(phi), np.sin(phi)]
    deviation(out[:10], poly)  # imports out of the timing
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        deviation(out, poly)  # index build included
        times.append(time.perf_counter() - t0)
    assert float(np.median(times)) < 1.0, times
