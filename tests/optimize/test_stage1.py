"""Stage 1 (minimum-time contouring on the LTI model) and the kinematic time law.

A toy closed loop (per axis a 2nd-order loop, 20/25 Hz, ζ = 0.7, DC gain 1) stands in for the
identified model; a rounded square (10 mm, corner radius 1.5 mm) for a part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.geometry import Contour
from precomp.metrics import deviation
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import default_settings
from precomp.optimize.stage1 import (
    Stage1Error,
    corner_arc_lengths,
    held_drift,
    modal_realization,
    n_points_for,
    paper_acceleration,
    simulate_foh,
    snap_to_corners,
    solve_stage1,
    solve_stage1_receding,
)
from precomp.timelaw import discrete_kinematics, kinematic_time_law, resample
from precomp.trajectory import Limits

MU = 20e-6
ROOMY = Limits.from_values([-0.19, 0.19], 1.5, 40.0)  # a workspace and limits that never bind on the toy parts


def solve(
    lti, contour, a_max, v_max, tol_m=MU, limits=ROOMY, n_points=None, config=None, progress=None, receding=False
):
    """Stage 1 on the contour problem (contour, limits, a_max, v_max, μ) with ``config`` changes to [stage1]."""
    problem = ContourProblem.create(contour, limits, a_max, v_max, tol_m)
    settings = default_settings().with_stage1(**(config or {}))
    fn = solve_stage1_receding if receding else solve_stage1
    return fn(problem, lti, settings, n_points=n_points, progress=progress)


@dataclass
class ToyLTI:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray


def toy_lti(f_hz: tuple[float, float] = (20.0, 25.0), zeta: float = 0.7, dc: float = 1.0) -> ToyLTI:
    """Two decoupled 2nd-order closed loops, states (x, ẋ, y, ẏ), SI."""
    A = np.zeros((4, 4))
    B = np.zeros((4, 2))
    C = np.zeros((2, 4))
    for i, f in enumerate(f_hz):
        w = 2 * np.pi * f
        A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = [[0.0, 1.0], [-w * w, -2 * zeta * w]]
        B[2 * i + 1, i] = w * w * dc
        C[i, 2 * i] = 1.0
    return ToyLTI(A, B, C, np.zeros((2, 2)))


def rounded_square(side: float = 0.01, rc: float = 0.0015, per_corner: int = 60) -> Contour:
    """Counter-clockwise rounded square centred at the origin, in m."""
    h = side / 2 - rc
    pts = []
    for cx, cy, a0 in ((h, -h, -np.pi / 2), (h, h, 0.0), (-h, h, np.pi / 2), (-h, -h, np.pi)):
        th = np.linspace(a0, a0 + np.pi / 2, per_corner)
        pts.append(np.column_stack([cx + rc * np.cos(th), cy + rc * np.sin(th)]))
    return Contour(np.vstack(pts), name="rounded_square")


@pytest.fixture(scope="module")
def square() -> Contour:
    return rounded_square()


@pytest.fixture(scope="module")
def solved(square: Contour):
    return solve(toy_lti(), square, a_max=1.0, v_max=1.5, tol_m=MU)


def fine_output(res, lti: ToyLTI, sub: int = 8) -> np.ndarray:
    """Exact model output for the stage-1 input, linear between the points, at ``sub`` times the resolution."""
    n = res.n_points
    tf = np.interp(np.arange((n - 1) * sub + 1) / sub, np.arange(n), res.t)
    rf = np.column_stack([np.interp(tf, res.t, res.r[:, i]) for i in range(2)])
    _, g = simulate_foh(lti.A, lti.B, lti.C, lti.D, tf, rf, res.z[0])
    return g


# --------------------------------------------------------------------------- time law


def test_time_law_straight_line_is_bang_bang() -> None:
    """Rest to rest along x over 10 mm: the fastest law is 2·sqrt(ℓ/a), and the discrete limits hold."""
    length, a = 0.01, 2.0
    s = np.linspace(0.0, length, 401)
    xy = np.column_stack([s, np.zeros_like(s)])
    law = kinematic_time_law(s, xy, a_max=a, v_max=1.5)
    v, acc = discrete_kinematics(xy, law.dtau)
    assert np.all(np.abs(acc) <= a * (1 + 1e-9))
    assert np.all(np.abs(v) <= 1.5)
    ideal = 2.0 * np.sqrt(length / a)
    assert ideal <= law.total_s <= 1.05 * ideal
    assert law.speed[0] == 0.0 and law.speed[-1] == 0.0


def test_time_law_velocity_limit_binds() -> None:
    """A long line with a low v_max cruises at v_max: T ≈ ℓ/v + v/a."""
    length, a, vmax = 0.1, 5.0, 0.1
    s = np.linspace(0.0, length, 801)
    xy = np.column_stack([s, np.zeros_like(s)])
    law = kinematic_time_law(s, xy, a_max=a, v_max=vmax)
    v, _ = discrete_kinematics(xy, law.dtau)
    assert np.max(np.abs(v)) <= vmax
    assert np.max(np.abs(v)) > 0.95 * vmax
    ideal = length / vmax + vmax / a
    assert ideal <= law.total_s <= 1.05 * ideal


def test_time_law_is_feasible_on_a_curved_contour(square: Contour) -> None:
    """The initial guess: within the component-wise limits with the discrete operators stage 1 uses."""
    s = np.linspace(0.0, square.length, 300)
    xy = square.at(s)
    for a, vmax in ((1.0, 1.5), (3.0, 0.05)):
        law = kinematic_time_law(s, xy, a_max=a, v_max=vmax)
        v, acc = discrete_kinematics(xy, law.dtau)
        assert np.all(law.dtau > 0)
        assert np.max(np.abs(acc)) <= a * (1 + 1e-9)
        assert np.max(np.abs(v)) <= vmax * (1 + 1e-9)
        # not absurdly slow: curvature-limited speed sqrt(a·R) somewhere reached
        assert np.max(np.hypot(*v.T)) > 0.5 * min(np.sqrt(a * 0.0015), vmax)


def test_time_law_rejects_bad_limits(square: Contour) -> None:
    s = np.linspace(0.0, square.length, 50)
    with pytest.raises(PrecompError, match="a_max"):
        kinematic_time_law(s, square.at(s), a_max=0.0, v_max=1.0)


# --------------------------------------------------------------------------- stage 1


def test_stage1_respects_the_tolerance(solved, square: Contour) -> None:
    res = solved
    cfg = default_settings().stage1
    assert res.success and res.status == "Solve_Succeeded"
    assert res.n_points == n_points_for(square.length, MU, cfg)
    assert res.s[0] == 0.0 and res.s[-1] == pytest.approx(square.length)
    assert np.allclose(res.t, np.concatenate([[0.0], np.cumsum(res.dtau)]))
    assert res.T_s == pytest.approx(res.t[-1])
    # predicted error at the points within the planning band, and the exact model between them within μ
    band = cfg.plan_band_fraction * MU
    assert 0 < cfg.plan_band_fraction <= 1 and np.allclose(res.mu_m, band)
    assert np.max(np.abs(res.deviation)) <= band * (1 + 1e-3)
    assert res.model_error_m < 1e-6
    lti = toy_lti()
    g = fine_output(res, lti)
    assert np.max(deviation(g, [square])) <= MU * 1.05
    # the band is used (the time-optimal solution sits on its edge somewhere)
    assert np.max(np.abs(res.deviation)) > 0.9 * band


def test_stage1_plan_band_fraction_narrows_the_band(square: Contour) -> None:
    """A narrower planning band keeps the output closer to the contour and costs time; the points stay the same
    (spaced from μ); out-of-range fractions are refused."""
    lti = toy_lti()
    full = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, config={"plan_band_fraction": 1.0})
    half = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, config={"plan_band_fraction": 0.5})
    assert full.n_points == half.n_points
    assert np.max(np.abs(full.deviation)) > 0.9 * MU
    assert np.max(np.abs(half.deviation)) <= 0.5 * MU * (1 + 1e-3)
    assert half.T_s > full.T_s
    for bad in (0.0, 1.5):
        with pytest.raises(PrecompError, match="plan_band_fraction"):
            default_settings().with_stage1(plan_band_fraction=bad)


def test_stage1_starts_at_rest_and_settles_within_tolerance(solved) -> None:
    lti = toy_lti()
    model = (lti.A, lti.B, lti.C, lti.D)
    zdot = lti.A @ solved.z[0] + lti.B @ solved.r[0]
    assert np.max(np.abs(zdot)) < 1e-6 * np.max(np.abs(lti.B @ solved.r[0]))
    # the gamma at the first/last point is on the contour's start
    assert np.allclose(solved.gamma[0], solved.xy[0], atol=MU)
    assert np.allclose(solved.gamma[-1], solved.xy[0], atol=MU)
    # input held after the end: the output comes to rest within μ of the last point and stays there on
    # the way (checked exactly on a fine grid, not only at the NLP's settle samples)
    times = np.linspace(0.0, 0.5, 2001)
    drift = held_drift(model, solved.z[-1], solved.r[-1], times)
    assert np.max(np.abs(drift - solved.xy[-1])) <= MU * 1.01
    steady = held_drift(model, solved.z[-1], solved.r[-1], np.array([50.0]))[0]
    assert np.max(np.abs(steady - solved.xy[-1])) <= MU * 1.01
    assert np.max(np.abs(drift[-1] - steady)) < 1e-3 * MU


def test_stage1_end_condition_rest_stops_all_states(square: Contour) -> None:
    lti = toy_lti()
    res = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=120, config={"end_condition": "rest"})
    zdot = lti.A @ res.z[-1] + lti.B @ res.r[-1]
    assert np.max(np.abs(zdot)) < 1e-6 * np.max(np.abs(lti.B @ res.r[-1]))


def test_stage1_slow_mode_near_a_zero_settles_quickly() -> None:
    """A slow pole almost cancelled by a zero (as in the identified model): 'settle' converges and ends no
    slower than the kinematic law; the output drift after the end stays within μ."""
    base = toy_lti()
    # per axis: the 2nd-order loop in series with (s + 0.97 p)/(0.97 (s + p)), p = 2π·6 rad/s (DC gain 1)
    p = 2 * np.pi * 6.0
    A = np.zeros((6, 6))
    B = np.zeros((6, 2))
    C = np.zeros((2, 6))
    A[:4, :4], C[:, :4] = base.A, base.C
    for i in range(2):
        A[4 + i, 4 + i] = -p
        B[4 + i, i] = 1.0
        # u_loop = (1/0.97) r + (p (0.97 - 1)/0.97) w with w' = -p w + r: gain (s + 0.97p)/(0.97 (s + p))
        B[:4, i] = base.B[:, i] / 0.97
        A[:4, 4 + i] = base.B[:, i] * p * (0.97 - 1) / 0.97
    lti = ToyLTI(A, B, C, np.zeros((2, 2)))
    model = (A, B, C, lti.D)
    square = rounded_square()
    res = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=120)
    assert res.success and res.T_s <= res.guess_T_s * (1 + 1e-6)
    assert res.iterations < 100
    drift = held_drift(model, res.z[-1], res.r[-1], np.linspace(0.0, 1.0, 2001))
    assert np.max(np.abs(drift - res.xy[-1])) <= MU * 1.01


def test_stage1_output_respects_velocity_and_acceleration(square: Contour) -> None:
    lti = toy_lti()
    a_max, v_max = 2.0, 0.06
    res = solve(lti, square, a_max=a_max, v_max=v_max, tol_m=MU, n_points=160)
    _, g = simulate_foh(lti.A, lti.B, lti.C, lti.D, res.t, res.r, res.z[0])
    v, acc = discrete_kinematics(g, res.dtau)
    assert np.max(np.abs(v)) <= v_max * (1 + 1e-6)
    assert np.max(np.abs(acc)) <= a_max * (1 + 1e-6)
    assert np.max(np.abs(v)) > 0.99 * v_max  # the velocity limit is active
    assert np.max(np.abs(acc)) > 0.99 * a_max


def test_stage1_time_decreases_with_a_max(square: Contour) -> None:
    lti = toy_lti()
    times = [solve(lti, square, a_max=a, v_max=1.5, tol_m=MU, n_points=160).T_s for a in (0.5, 1.0, 3.0)]
    assert times[0] > times[1] > times[2]
    # and it beats or matches its own kinematic initial guess
    res = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=160)
    assert res.T_s <= res.guess_T_s * (1 + 1e-6)


def test_stage1_infeasible_tolerance_raises_with_best_iterate(square: Contour) -> None:
    """DC gain 0.98 and a workspace 50 µm beyond the contour: at rest at x = 5 mm the output sits ≥ 50 µm
    inside it, so μ = 20 µm is infeasible (and μ = 300 µm is not)."""
    lti = toy_lti(dc=0.98)
    limits = Limits.from_values([-0.00505, 0.00505], 1.5, 40.0)
    with pytest.raises(PrecompError, match="tolerance") as info:
        solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, limits=limits, n_points=80)
    err = info.value
    assert isinstance(err, Stage1Error)
    best = err.result
    assert best is not None and not best.success
    assert best.r.shape == (80, 2) and best.t.shape == (80,)
    assert np.max(np.abs(best.deviation)) > MU
    ok = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=300e-6, limits=limits, n_points=80)
    assert ok.success
    assert np.all(ok.r >= -0.00505 - 1e-9) and np.all(ok.r <= 0.00505 + 1e-9)


def test_stage1_refuses_limits_above_the_machine(square: Contour) -> None:
    limits = Limits.from_values([-0.19, 0.19], 1.5, 40.0)
    with pytest.raises(PrecompError, match="acceleration limit"):
        solve(toy_lti(), square, a_max=50.0, v_max=1.0, limits=limits)
    with pytest.raises(PrecompError, match="velocity limit"):
        solve(toy_lti(), square, a_max=1.0, v_max=2.0, limits=limits)
    with pytest.raises(PrecompError, match="tolerance"):
        solve(toy_lti(), square, a_max=1.0, v_max=1.0, tol_m=0.0)
    with pytest.raises(PrecompError, match="unknown setting"):
        solve(toy_lti(), square, a_max=1.0, v_max=1.0, config={"no_such_option": 1})


def test_stage1_receding_horizon_close_to_one_shot(square: Contour) -> None:
    lti = toy_lti()
    n = 200
    one = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=n)
    messages: list[str] = []
    rh = solve(
        lti,
        square,
        a_max=1.0,
        v_max=1.5,
        n_points=n,
        config={"horizon_points": 90, "overlap_points": 30},
        progress=messages.append,
        receding=True,
    )
    assert rh.success and rh.windows >= 3
    assert sum("window" in m for m in messages) == rh.windows
    assert abs(rh.T_s - one.T_s) <= 0.05 * one.T_s
    # the stitched trajectory is one consistent trajectory of the model
    assert rh.model_error_m < 1e-6
    assert np.max(np.abs(rh.deviation)) <= MU * (1 + 1e-3)
    v, acc = discrete_kinematics(rh.gamma, rh.dtau)
    assert np.max(np.abs(acc)) <= 1.0 * (1 + 1e-6)
    assert np.max(np.abs(v)) <= 1.5


def test_resample_follows_the_time_law(solved, square: Contour) -> None:
    t, s = resample(solved, square, rate_hz=400.0)
    assert t[0] == 0.0 and np.allclose(np.diff(t), 1 / 400.0)
    assert t[-1] >= solved.T_s and t[-1] - solved.T_s < 1 / 400.0
    assert s[0] == 0.0 and s[-1] == pytest.approx(square.length)
    assert np.all(np.diff(s) >= 0)
    # at stage 1's own times the progress is stage 1's arc length
    assert np.allclose(np.interp(solved.t, t, s), solved.s, atol=square.length * 1e-3)
    with pytest.raises(PrecompError, match="long"):
        resample(solved, rounded_square(side=0.02))


def test_stage1_retries_other_initial_guesses_and_keeps_the_fastest(square: Contour) -> None:
    """With retry_slower_than below 1 every attempt counts as 'slow': all guess states run, the best is kept."""
    lti = toy_lti()
    single = {}
    defaults = default_settings().stage1
    for state in (defaults.guess_state, *defaults.retry_guess_states):
        cfg = {"guess_state": state, "retry_guess_states": []}
        if state != defaults.guess_state:  # retries change the barrier strategy too
            cfg |= {"mu_strategy": defaults.retry_mu_strategy, "mu_init": 0.1}
        single[state] = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=120, config=cfg)
        assert single[state].success
    messages: list[str] = []
    res = solve(
        lti,
        square,
        a_max=1.0,
        v_max=1.5,
        tol_m=MU,
        n_points=120,
        config={"retry_slower_than": 0.1},
        progress=messages.append,
    )
    assert res.meta["attempts"] == 3
    assert res.T_s == pytest.approx(min(r.T_s for r in single.values()), rel=1e-9)
    assert res.iterations == sum(r.iterations for r in single.values())
    assert sum("retrying" in m for m in messages) == 2
    assert any("IPOPT iteration" in m for m in messages)


def test_stage1_paper_operator_bounds_turning_only(square: Contour) -> None:
    """The paper's (8j) operator, (γ_{k+1} - 2γ_k + γ_{k-1}) / (Δτ_{k-1} Δτ_k), holds at a_max, but on points
    equally spaced in arc length it does not see speeding up along the path: faster than the chord operator,
    whose (true) accelerations it then exceeds."""
    lti = toy_lti()
    chord = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=120)
    paper = solve(lti, square, a_max=1.0, v_max=1.5, tol_m=MU, n_points=120, config={"acceleration_operator": "paper"})
    assert paper.success and paper.meta["acceleration_operator"] == "paper"
    assert np.max(paper_acceleration(paper.gamma, paper.dtau)) <= 1.0 * (1 + 1e-6)
    assert paper.T_s < 0.9 * chord.T_s
    assert np.max(np.abs(paper.acceleration)) > 1.5


def test_points_snap_to_sharp_corners() -> None:
    """The point nearest each sharp corner is moved onto it; smooth turns and the start point stay put."""
    sq = Contour(np.array([[0.0, 0.0], [0.01, 0.0], [0.01, 0.01], [0.0, 0.01]]), name="sq")
    corners = corner_arc_lengths(sq, 20.0)
    np.testing.assert_allclose(corners, [0.0, 0.01, 0.02, 0.03])
    s = np.linspace(0.0, sq.length, 28)  # spacing 1.48 mm: no point lies on the corners at 10, 20, 30 mm
    snapped = snap_to_corners(s, corners)
    for c in corners[1:]:
        assert np.min(np.abs(snapped - c)) < 1e-15  # a point on every corner
    assert snapped[0] == 0.0 and snapped[-1] == sq.length and np.all(np.diff(snapped) > 0)
    assert np.count_nonzero(snapped != s) == 3  # only the three nearest points moved
    # a fine circle turns by 360/200 = 1.8° per vertex: no corners
    phi = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    assert corner_arc_lengths(Contour(0.01 * np.column_stack([np.cos(phi), np.sin(phi)]), name="c"), 20.0).size == 0


def test_rk4_forms_match_the_exact_response() -> None:
    """Both RK4 forms used in the NLP (whole-matrix, and repeated squaring for many sub-steps) reproduce the
    exact first-order-hold response of a two-axis loop over steps of different lengths."""
    import casadi as ca

    from precomp.optimize.stage1 import _foh_matrices, _rk4_squaring_function, _rk4_vectorised

    model = toy_lti()
    A, B = np.asarray(model.A), np.asarray(model.B)
    rng = np.random.default_rng(3)
    K = 7
    z, r0, r1 = rng.normal(size=(4, K)), rng.normal(size=(2, K)), rng.normal(size=(2, K))
    h = np.linspace(1e-4, 4e-3, K)
    phi, P, Q = _foh_matrices(A, B, h)
    exact = np.stack([phi[k] @ z[:, k] + P[k] @ r0[:, k] + Q[k] @ r1[:, k] for k in range(K)], axis=1)
    vec = np.asarray(ca.evalf(_rk4_vectorised(A, B, 3, ca.DM(z), ca.DM(r0), ca.DM(r1), ca.DM(h.reshape(1, -1)))))
    sq = np.asarray(_rk4_squaring_function(A, B, 24).map(K)(z, r0, r1, h.reshape(1, -1)))
    scale = np.max(np.abs(exact))
    assert np.max(np.abs(vec - exact)) < 1e-4 * scale  # RK4 truncation at h·ω up to 0.6
    assert np.max(np.abs(sq - exact)) < 1e-7 * scale
    # 8x more sub-steps: RK4's h^4 error shrinks by ~8^4
    assert np.max(np.abs(sq - exact)) < np.max(np.abs(vec - exact)) / 500
    assert not np.allclose(vec, z)  # the steps do move the state


def _frequency_response(A, B, C, D, f_hz: np.ndarray) -> np.ndarray:
    """C (sI − A)⁻¹ B + D at s = 2πj f, (F, 2, 2)."""
    eye = np.eye(A.shape[0])
    return np.stack([C @ np.linalg.solve(2j * np.pi * f * eye - A, B) + D for f in f_hz])


def coupled(lti: ToyLTI, seed: int = 0) -> ToyLTI:
    """The same model in other states: z' = S z for a random S, so that every matrix is dense."""
    S = np.random.default_rng(seed).normal(size=lti.A.shape) + 3 * np.eye(lti.A.shape[0])
    Si = np.linalg.inv(S)
    return ToyLTI(S @ lti.A @ Si, S @ lti.B, lti.C @ Si, lti.D)


@pytest.mark.parametrize(
    "poles",
    [
        [-20 + 90j, -20 - 90j, -300, -270, -170 + 400j, -170 - 400j, -55 + 80j, -55 - 80j],
        [-50.0, -50.0, -50.0, -120 + 30j, -120 - 30j],  # a repeated real pole: one cluster, one block
    ],
)
def test_modal_realization_keeps_the_model_and_makes_a_block_diagonal(poles: list[complex]) -> None:
    """The input-output behaviour is the model's to rounding, A has no entries outside its blocks, and X maps the
    new states back (A_m = X⁻¹ A X)."""
    rng = np.random.default_rng(1)
    n = len(poles)
    lam = np.diag(np.real(poles)).astype(float)
    i = 0
    while i < n:  # the real form of each complex pair
        if np.imag(poles[i]) != 0:
            re, im = np.real(poles[i]), np.imag(poles[i])
            lam[i : i + 2, i : i + 2] = [[re, im], [-im, re]]
            i += 2
        else:
            if i + 1 < n and poles[i + 1] == poles[i]:
                lam[i, i + 1] = 1.0  # a Jordan chain: not diagonalisable
            i += 1
    model = coupled(ToyLTI(lam, rng.normal(size=(n, 2)), rng.normal(size=(2, n)), rng.normal(size=(2, 2))))
    (A, B, C, D), X = modal_realization(model.A, model.B, model.C, model.D)
    f = np.array([0.0, 1.0, 10.0, 50.0, 200.0])
    want = _frequency_response(model.A, model.B, model.C, model.D, f)
    assert np.max(np.abs(_frequency_response(A, B, C, D, f) - want)) < 1e-9 * np.max(np.abs(want))
    assert np.allclose(X @ A, model.A @ X, atol=1e-9 * np.abs(model.A).max())
    assert np.count_nonzero(A) <= 3 * n  # blocks of 1 and 2 (or the cluster of 3) on the diagonal, nothing else
    assert np.count_nonzero(model.A) == n * n


def test_stage1_does_not_depend_on_the_model_s_states(square: Contour, solved) -> None:
    """The toy loop given in dense coordinates: the same time law and input, and the result's states are the given
    model's (its exact response from them is the planned output)."""
    dense = coupled(toy_lti(), seed=4)
    res = solve(dense, square, a_max=1.0, v_max=1.5, tol_m=MU)
    assert res.T_s == pytest.approx(solved.T_s, rel=1e-6)
    assert np.max(np.abs(res.r - solved.r)) < 1e-3 * MU
    _, g = simulate_foh(dense.A, dense.B, dense.C, dense.D, res.t, res.r, res.z[0])
    assert np.max(np.abs(g - res.gamma)) < 0.05 * MU
    assert not np.allclose(res.z, solved.z)  # they are the dense model's states, not the toy's


def test_modal_realization_within_a_bound_it_cannot_meet_is_the_model_as_it_is() -> None:
    """A condition bound below 1, which no transformation meets: the model comes back as it is, X = I."""
    model = coupled(toy_lti(), seed=2)
    (A, B, C, D), X = modal_realization(model.A, model.B, model.C, model.D, max_condition=0.5)
    f = np.array([0.0, 5.0, 40.0])
    want = _frequency_response(model.A, model.B, model.C, model.D, f)
    assert np.max(np.abs(_frequency_response(A, B, C, D, f) - want)) < 1e-9 * np.max(np.abs(want))
    assert np.allclose(X @ A, model.A @ X)
    assert np.array_equal(X, np.eye(4)) and np.array_equal(A, model.A)
