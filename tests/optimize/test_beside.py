"""Stage 2's windows solved beside stage 1's receding horizon (precomp.optimize.beside)."""

from __future__ import annotations

import numpy as np
import pytest

from precomp.geometry import Contour
from precomp.optimize.settings import default_settings
from precomp.optimize.stage2 import Stage2Start, WindowResult

pytest.importorskip("torch")


def _circle(radius_m: float = 0.01, points: int = 400) -> Contour:
    th = np.linspace(0.0, 2 * np.pi, points, endpoint=False)
    return Contour(radius_m * np.column_stack([np.cos(th), np.sin(th)]), name="circle")


def test_stage2_beside_stage1_gives_the_same_reference() -> None:
    """Small windows on both stages: windows solved on the second thread while stage 1 goes on, and a reference
    bit for bit the one of the stages one after the other."""
    from precomp.ident.bundle import ModelBundle
    from precomp.optimize.pipeline import optimize_contour
    from precomp.optimize.problem import ContourProblem

    machine, models = ModelBundle.load_with_machine(None)
    problem = ContourProblem.create(_circle(), machine.limits, 1.0, tol_m=20e-6, rate_hz=models.rate_hz)
    small = (
        default_settings()
        .with_stage1(full_horizon_max_points=300, horizon_points=300, overlap_points=60)
        .with_stage2(full_horizon_max_samples=100, window_samples=100, overlap_samples=40, sqp_max_iter=3)
    )
    on = optimize_contour(problem, models, small.with_stage2(beside_stage1=True))
    off = optimize_contour(problem, models, small.with_stage2(beside_stage1=False))
    assert on.phases["stage2_windows"] >= 3
    assert on.phases["stage2_windows_beside"] >= 1 and off.phases["stage2_windows_beside"] == 0
    np.testing.assert_array_equal(on.reference.r, off.reference.r)
    assert on.phases["stage2_iterations"] == off.phases["stage2_iterations"]


def test_a_window_is_taken_only_where_it_read_the_same_start() -> None:
    rng = np.random.default_rng(0)
    target = np.cumsum(rng.normal(0, 1e-5, (50, 2)), axis=0)
    start = Stage2Start(target, target + 1e-6, np.zeros(50))
    done = WindowResult(
        0, 20, 22, np.zeros((20, 2)), "Solve_Succeeded", 3, Stage2Start(target[:22], target[:22] + 1e-6, np.zeros(22))
    )
    assert done.read(start, 0, 20, 22)
    assert not done.read(start, 0, 20, 21) and not done.read(start, 10, 30, 32)
    moved = target.copy()
    moved[21, 0] += 1e-12  # the last sample it read, moved by a picometre (a stage-1 backtrack would)
    assert not done.read(Stage2Start(moved, target + 1e-6, np.zeros(50)), 0, 20, 22)
    moved[30, 0] += 1.0  # beyond what it read: no matter
    assert not done.read(Stage2Start(moved, target + 1e-6, np.zeros(50)), 0, 20, 22)
    moved[21, 0] -= 1e-12
    assert done.read(Stage2Start(moved, target + 1e-6, np.zeros(50)), 0, 20, 22)
    assert not done.read(Stage2Start(target[:21], target[:21], np.zeros(21)), 0, 20, 22)  # a shorter start
