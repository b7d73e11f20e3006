"""Stage 2 (eq. 9–10): refinement of r through per-axis sequence models, and the output-only QP."""

from __future__ import annotations

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.optimize.qp import solve_output_qp
from precomp.optimize.settings import default_settings
from precomp.optimize.stage2 import (
    SequenceModel,
    Stage2Start,
    _constraint_function,
    _Constraints,
    _WindowModel,
    penalised,
    predict,
    solve_stage2,
    start_directions,
    target_deviation,
)
from precomp.trajectory import Limits, Trajectory, check_limits

from . import toy

TOL = 20e-6
LIMITS = Limits.from_values([-0.19, 0.19], 1.5, 40.0)
FREQ_HZ = 10.0  # toy closed-loop bandwidth: its memory (~0.1 s) fits a short history


def small_config(**changes):
    """The package's [stage2] settings with ``changes``."""
    return default_settings().with_stage2(**changes).stage2


def stage2(models, target, r0, alpha, tol=TOL, a_max=2.0, v_max=0.5, limits=LIMITS, config=None, lower_bound=True):
    """Stage 2 on the toy target's contour problem, from ``r0``."""
    problem = toy.target_problem(target, limits, a_max, v_max, tol)
    start = Stage2Start(target, r0, alpha)
    return solve_stage2(problem, models, start, config or small_config(), lower_bound=lower_bound)


@pytest.fixture(scope="module")
def ann():
    """A small LeakyReLU MLP (precomp.ident.ann.AxisModel) trained on the toy nonlinear axis."""
    pytest.importorskip("torch")
    from precomp.ident.ann import AxisModel

    series = []
    for k in range(6):
        r = toy.excitation(3000, seed=k, amplitude_m=0.005, corner_hz=3.0)
        series.append((r, toy.toy_axis(r, freq_hz=FREQ_HZ)))
    model = AxisModel(
        hidden=(32, 16),
        history=40,
        epochs=8,
        batch_size=1024,
        patience=4,
        seed=0,
        device="cpu",
        threads=1,
        progress=False,
    )
    return model.fit_series(series)


@pytest.fixture(scope="module")
def fir():
    return toy.FIRModel.of_toy_axis(history=40, freq_hz=FREQ_HZ)


@pytest.fixture(scope="module")
def corner():
    return toy.corner_target(side_m=0.005, speed_m_s=0.02, radius_m=3e-4, dwell_s=0.1)


def test_models_satisfy_the_protocol(ann, fir):
    assert isinstance(ann, SequenceModel)
    assert isinstance(fir, SequenceModel)


@pytest.mark.parametrize("which", ["ann", "fir"])
@pytest.mark.parametrize("prefix", [0, 30])
def test_constraint_jacobian_matches_finite_differences(which, prefix, ann, fir, corner):
    """The Jacobian IPOPT gets (through the casadi Callback) equals central differences of g."""
    import casadi as ca
    import scipy.sparse as sps

    model = ann if which == "ann" else fir
    target, _ = corner
    rng = np.random.default_rng(1)
    r = target + 1e-4 * rng.standard_normal(target.shape)
    L = 60
    wm = _WindowModel((model, model), r[:prefix], r[prefix : prefix + L].copy(), target[prefix : prefix + L])
    nx = 5 * L
    A = sps.random(7, nx, density=0.05, random_state=0, format="csr")
    con = _Constraints(wm, A, nx)
    G = _constraint_function(con)
    xs = ca.MX.sym("x", nx)
    jac_fun = ca.Function("j", [xs], [ca.jacobian(G(xs), xs)])
    x0 = rng.standard_normal(nx)  # µm
    J = np.asarray(ca.DM(jac_fun(x0)).full())
    h = 1e-3  # µm: small against the distance to the networks' kinks
    fd = np.empty_like(J)
    for k in range(nx):
        dx = np.zeros(nx)
        dx[k] = h
        fd[:, k] = (con.g(x0 + dx) - con.g(x0 - dx)) / (2 * h)
    assert np.abs(J).max() > 0.1
    np.testing.assert_allclose(J, fd, atol=2e-4 * np.abs(fd).max())


def _run(models, target, alpha, r0=None, **cfg):
    return stage2(models, target, target.copy() if r0 is None else r0, alpha, config=small_config(**cfg))


def test_reduces_predicted_error_on_a_corner(ann, corner):
    target, alpha = corner
    res = _run((ann, ann), target, alpha)
    gamma0 = predict((ann, ann), target)
    l2_0 = np.sqrt(np.mean(target_deviation(gamma0, target) ** 2))
    assert res.success and res.improved, res.message
    assert res.l2_m() < 0.2 * l2_0  # tracking the raw target at 20 mm/s lags by ~hundreds of µm
    assert res.cost_final < 0.05 * res.cost_initial
    # the reported numbers are those of the returned r
    np.testing.assert_allclose(res.gamma, predict((ann, ann), res.r))
    # stage 2 counts its slack beyond the aim band, aim_band_fraction · μ
    band = np.full(len(alpha), TOL * small_config().aim_band_fraction)
    cost, slack = penalised(res.gamma, target, np.column_stack([-np.sin(alpha), np.cos(alpha)]), band)
    assert cost == pytest.approx(res.cost_final)
    assert slack == pytest.approx(res.slack_sum, abs=1e-12)
    assert not check_limits(Trajectory(res.r), LIMITS)
    # the output-only QP bounds what any reference can do
    assert res.lower_bound <= res.objective_final * (1 + 1e-6)


def test_never_worse_than_the_initial_guess(ann, corner):
    target, alpha = corner
    # stopped early: whatever IPOPT reached, the answer is no worse than the start
    early = _run((ann, ann), target, alpha, max_iter=2)
    assert early.cost_final <= early.cost_initial
    assert early.objective_final <= early.objective_initial
    # started from an (almost) optimal reference: it must not get worse either
    again = _run((ann, ann), target, alpha, r0=early.r, max_iter=3)
    assert again.objective_final <= again.objective_initial
    assert again.cost_initial == pytest.approx(early.cost_final)
    assert not again.improved or again.objective_final < again.objective_initial


def test_smoothness_weight_keeps_the_correction_smooth(ann, corner):
    """smooth_weight penalises Σ‖Δ²δr‖²: a larger weight gives a smoother correction, still an improvement."""
    target, alpha = corner

    def roughness(res):
        return float(np.sum(np.diff(res.r - target, n=2, axis=0) ** 2))

    rough = _run((ann, ann), target, alpha, smooth_weight=0.0)
    smooth = _run((ann, ann), target, alpha, smooth_weight=100.0)
    assert smooth.improved and smooth.objective_final < smooth.objective_initial
    assert roughness(smooth) < 0.5 * roughness(rough)
    with pytest.raises(PrecompError, match="smooth_weight"):
        small_config(smooth_weight=-1.0)


def test_end_samples_bind_the_tangential_error_too(ann, corner):
    """With end_samples, the first and last samples are held within μ along the path as well."""
    target, alpha = corner
    # a start far ahead along the path: only the tangential bound pulls it back
    res = _run((ann, ann), target, alpha, end_samples=3)
    err = res.gamma - target
    tangential = np.abs(np.cos(alpha) * err[:, 0] + np.sin(alpha) * err[:, 1])
    normal = np.column_stack([-np.sin(alpha), np.cos(alpha)])
    assert np.all(tangential[[0, 1, 2, -3, -2, -1]] <= TOL * 1.01 + res.slack_sum)
    band = np.full(len(alpha), TOL * small_config().aim_band_fraction)
    _, slack = penalised(res.gamma, target, normal, band, end_samples=3)
    assert slack == pytest.approx(res.slack_sum, abs=1e-12)


def test_aim_band_fraction_penalises_beyond_that_share_of_the_tolerance(fir, corner):
    """aim_band_fraction f: the slack is counted beyond f·μ, and the worst normal deviation follows it down."""
    target, alpha = corner
    normal = np.column_stack([-np.sin(alpha), np.cos(alpha)])

    def worst(res):
        return float(np.max(np.abs(np.sum((res.gamma - target) * normal, axis=1))))

    full = _run((fir, fir), target, alpha, aim_band_fraction=1.0)
    quarter = _run((fir, fir), target, alpha, aim_band_fraction=0.25)
    _, slack = penalised(quarter.gamma, target, normal, np.full(len(alpha), 0.25 * TOL))
    assert quarter.improved and slack == pytest.approx(quarter.slack_sum, abs=1e-12)
    # within μ the optimum reaches ~0.5 μ at the corner; with a quarter of μ the quarter holds
    assert worst(quarter) < 0.25 * TOL * 1.05 < 0.4 * TOL < worst(full)
    with pytest.raises(PrecompError, match="aim_band_fraction"):
        small_config(aim_band_fraction=0.0)


def test_start_directions_mark_the_rest_before_each_start():
    """The steps where an axis rests and starts within the lead get the sign of its coming move, no others."""
    rate = 400.0
    rest, rise, hold, fall = np.zeros(30), np.linspace(0, 1e-3, 20)[1:], np.full(10, 1e-3), np.linspace(1e-3, 0, 20)[1:]
    x = np.concatenate([rest, rise, hold, fall])
    sign = start_directions(x, rate, 1e-3, 0.05)  # 0.05 s = 20 steps
    expected = np.zeros(x.size - 1)
    expected[9:29] = 1.0  # the 20 resting steps before the rise (step 29 is the rise's first)
    expected[48:58] = -1.0  # the hold is shorter than the lead: all of it
    np.testing.assert_array_equal(sign, expected)
    assert not start_directions(x, rate, 1e-3, 0.0).any()  # 0 turns it off
    assert not start_directions(np.zeros(50), rate, 1e-3, 0.05).any()  # never starts


def test_no_pull_back_before_an_axis_starts(fir, corner):
    """start_lead_s: stage 2's reference does not step an axis against its coming move while it waits to start;
    without it the toy's optimum pulls y back by several µm there."""
    target, alpha = corner

    def pull_back_um(res):
        worst = 0.0
        for a in (0, 1):
            sign = start_directions(target[:, a], 400.0, 1e-3, 0.05)
            worst = max(worst, float(np.max(-sign * np.diff(res.r[:, a]))) * 1e6)
        return worst

    free = _run((fir, fir), target, alpha, start_lead_s=0.0)
    held = _run((fir, fir), target, alpha, start_lead_s=0.05, start_rest_m_s=1e-3)
    assert free.improved and held.improved
    assert pull_back_um(free) > 2.0
    assert pull_back_um(held) < 1e-3  # the QP's tolerance
    assert held.l2_m() < 2 * free.l2_m()
    with pytest.raises(PrecompError, match="start_lead_s"):
        small_config(start_lead_s=-0.01)


def test_limits_of_the_machine_hold_strictly(fir, corner):
    """With a machine whose acceleration limit binds, r still passes check_limits."""
    target, alpha = corner
    tight = Limits.from_values([-0.19, 0.19], 1.5, 4.0)
    cfg = small_config(smooth_weight=0.0)  # unsmoothed, the free answer needs the most acceleration
    free = stage2((fir, fir), target, target.copy(), alpha, config=cfg, lower_bound=False)
    acc = np.abs(np.diff(np.vstack([free.r[:1], free.r, free.r[-1:]]), 2, axis=0)).max() * 400**2
    assert acc > 4.0  # the unconstrained answer would break the tight limit
    res = stage2((fir, fir), target, target.copy(), alpha, limits=tight, config=cfg, lower_bound=False)
    assert res.success, res.message
    assert not check_limits(Trajectory(res.r), tight)
    assert res.cost_final < 0.1 * res.cost_initial


def test_output_bounds_give_way_where_the_initial_guess_exceeds_them(fir, corner):
    """relax_output_bounds: |Δ²γ| ≤ max(a_max, (1 + margin) × the initial guess's own) per sample, a looser
    problem than the plain a_max bound (convex with the linear FIR model, so its optimum is no worse)."""
    target, alpha = corner
    a_max, dt = 0.2, 1 / 400
    acc0 = np.abs(np.diff(predict((fir, fir), target), 2, axis=0)) / dt**2
    assert acc0.max() > 2 * a_max  # the start's output breaks a_max at the corner
    res = {}
    for relax in (False, True):
        cfg = small_config(relax_output_bounds=relax, relax_output_margin=1.0, output_bound_slack_um=1e-3)
        res[relax] = stage2((fir, fir), target, target.copy(), alpha, a_max=a_max, config=cfg, lower_bound=False)
    loose = res[True]
    assert loose.improved and loose.success, loose.message
    acc = np.abs(np.diff(loose.gamma, 2, axis=0)) / dt**2
    slack = cfg.output_bound_slack_um * 1e-6 / dt**2  # what an admissible best iterate may exceed them by, m/s²
    assert np.all(acc <= np.maximum(a_max, 2.0 * acc0) * (1 + 1e-6) + slack)
    assert acc.max() > a_max * 1.01 + slack  # it uses the room
    assert loose.objective_final <= res[False].objective_final * (1 + 1e-3)


def test_initial_guess_outside_the_limits_is_flagged(fir, corner):
    """If nothing better that is within limits is found, the answer says so instead of pretending."""
    target, alpha = corner
    r0 = target.copy()
    r0[len(r0) // 2 :, 0] += 0.002  # a 2 mm step: far beyond 40 m/s² at 400 Hz
    res = stage2((fir, fir), target, r0, alpha, config=small_config(max_iter=1), lower_bound=False)
    if res.success:
        assert not check_limits(Trajectory(res.r), LIMITS)
    else:
        assert "limit" in res.message


def test_windows_agree_with_the_full_horizon(fir):
    # a sharp corner at speed: the output bounds make it unreachable, so the optimum has a real cost
    target, alpha = toy.corner_target(side_m=0.006, speed_m_s=0.03, radius_m=1e-5, dwell_s=0.1)
    # smooth_weight 0: with it, each window penalises its change to its own warm start (a different problem);
    # plain output bounds: relaxed ones follow each window's own warm start too
    plain = {"smooth_weight": 0.0, "relax_output_bounds": False}
    full = _run((fir, fir), target, alpha, **plain)
    win = _run(
        (fir, fir),
        target,
        alpha,
        full_horizon_max_samples=100,
        window_samples=120,
        overlap_samples=60,
        **plain,
    )
    assert win.windows >= 3 and full.windows == 1
    assert win.success and full.success
    assert full.lower_bound > 0
    assert full.lower_bound <= full.objective_final and win.lower_bound <= win.objective_final
    assert win.objective_final == pytest.approx(full.objective_final, rel=0.02)
    assert win.l2_m() == pytest.approx(full.l2_m(), rel=0.05)


def test_output_qp_is_a_lower_bound_and_respects_its_bounds():
    # a sharp corner at speed: the raw target breaks a_max, so the best output must cut it
    target, alpha = toy.corner_target(side_m=0.004, speed_m_s=0.05, radius_m=1e-5, dwell_s=0.05)
    pos = np.array([[-0.19, 0.19], [-0.19, 0.19]])
    qp = solve_output_qp(target, alpha, TOL, 0.5, 2.0, pos, 400.0, 1000.0)
    assert qp.objective > 0
    acc = np.abs(np.diff(qp.gamma, 2, axis=0)).max() * 400**2
    assert acc <= 2.0 * (1 + 1e-5)
    raw = np.abs(np.diff(target, 2, axis=0)).max() * 400**2
    assert raw > 2.0
    # any output within the bounds costs at least as much, e.g. the target smoothed to within them
    from scipy.ndimage import uniform_filter1d

    smooth = target.copy()
    for _ in range(50):
        smooth = uniform_filter1d(smooth, 9, axis=0, mode="nearest")
        if np.abs(np.diff(smooth, 2, axis=0)).max() * 400**2 <= 2.0:
            break
    assert np.abs(np.diff(smooth, 2, axis=0)).max() * 400**2 <= 2.0
    nrm = np.column_stack([-np.sin(alpha), np.cos(alpha)])
    cost, slack = penalised(smooth, target, nrm, np.full(len(alpha), TOL))
    assert qp.objective <= cost + 1e-3 * slack


def test_bad_input_and_configuration_are_refused(fir, corner):
    target, alpha = corner
    with pytest.raises(PrecompError, match="unknown"):
        small_config(not_a_setting=1)
    with pytest.raises(PrecompError, match="overlap"):
        small_config(window_samples=100, overlap_samples=100)
    with pytest.raises(PrecompError, match="shape"):
        stage2((fir, fir), target, target[:-1], alpha)
    with pytest.raises(PrecompError, match="tolerance"):
        stage2((fir, fir), target, target, alpha, tol=0.0)


@pytest.mark.parametrize("which", ["fir", "ann"])
def test_sqp_backend_reaches_the_interior_points_objective(which, fir, ann, corner):
    """solver = "sqp" (Gauss-Newton steps through OSQP, each checked on the true model): an improvement within
    the machine's limits, at an objective no worse than IPOPT's by more than 2 %, in fewer iterations."""
    target, alpha = corner
    models = (fir, fir) if which == "fir" else (ann, ann)
    interior = _run(models, target, alpha, solver="ipopt")
    sqp = _run(models, target, alpha, solver="sqp")
    assert sqp.success and sqp.improved, sqp.message
    assert not check_limits(Trajectory(sqp.r), LIMITS)
    assert sqp.objective_final <= interior.objective_final * 1.02
    assert sqp.iterations < interior.iterations
    np.testing.assert_allclose(sqp.gamma, predict(models, sqp.r))
    with pytest.raises(PrecompError, match="solver"):
        small_config(solver="newton")


def test_sqp_with_the_band_cut_reaches_the_full_bands_objective(fir):
    """sqp_band_samples: the QPs see only the 10 most recent inputs of the models' 40-sample history; the rest
    enters as the adjoint correction, so the SQP still ends near the full problem's objective (within 10 %;
    without the correction 3.1× it). On the shipped networks the cut is measured by Table 3
    (docs/optimization.md)."""
    # a sharp corner at speed: the raw target breaks a_max, so the optimum keeps a cost well above zero
    target, alpha = toy.corner_target(side_m=0.004, speed_m_s=0.05, radius_m=1e-5, dwell_s=0.05)
    models = (fir, fir)
    full = _run(models, target, alpha, solver="sqp", sqp_band_samples=0)
    cut = _run(models, target, alpha, solver="sqp", sqp_band_samples=10)
    assert full.objective_final > 1e-3 * full.objective_initial
    assert cut.success and cut.improved, cut.message
    assert not check_limits(Trajectory(cut.r), LIMITS)
    assert cut.objective_final <= full.objective_final * 1.1
    with pytest.raises(PrecompError, match="sqp_band_samples"):
        small_config(sqp_band_samples=-1)


def test_the_axes_on_two_threads_give_the_same_reference(ann, corner):
    """axis_threads = 2 runs the two networks side by side: the same numbers as one after the other."""
    target, alpha = corner
    one = _run((ann, ann), target, alpha, axis_threads=1)
    two = _run((ann, ann), target, alpha, axis_threads=2)
    np.testing.assert_array_equal(one.r, two.r)
    assert one.iterations == two.iterations
    with pytest.raises(PrecompError, match="axis_threads"):
        small_config(axis_threads=0)
