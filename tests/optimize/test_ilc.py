"""Iterative learning control (precomp.optimize.ilc): on a known linear plant with additive noise the model-based
updates (Gauss-Newton, stage 2 again) and the lifted LTI one reach the noise floor within a few trials, the default
(robust) update learns, every reference stays within the limits, and the corrected model keeps stage 2's fast
paths."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from precomp.errors import PrecompError
from precomp.ident.lti import LTIModel
from precomp.metrics import l1_l2_linf
from precomp.optimize.ilc import (
    AnnILC,
    CorrectedModel,
    LiftedILC,
    RefineSettings,
    Rejection,
    RobustnessFilter,
    backtrack,
    gauss_newton_step,
    influence_window,
    lifted_response,
    lowpass,
    refine_settings,
)
from precomp.optimize.settings import default_settings
from precomp.optimize.stage2 import Stage2Start, _has_band_jacobian, predict, solve_stage2
from precomp.trajectory import Limits, Trajectory, check_limits
from precomp.workflows.refine import floor

from . import toy

TOL = 20e-6
LIMITS = Limits.from_values([-0.19, 0.19], 1.5, 40.0)
RATE = 400.0
MODEL_HZ, PLANT_HZ, ZETA = 10.0, 9.7, 0.6  # the models' bandwidth; the plant's, 3 % slower: what ILC must learn
NOISE_M = 0.4e-6  # RMS of the plant's additive run-to-run noise per axis
TRIALS = 4  # a few trials
# stage 2 with a light smoothness penalty: with the package's (1) stage 2's own optimum on this sharp toy corner is
# ~1.2 µm even through the exact plant, above the noise floor the test is about
OPTIMIZER = default_settings().with_stage2(smooth_weight=0.01)


def second_order(freq_hz: float, zeta: float) -> LTIModel:
    """Both axes as y'' = ω²(r − y) − 2ζω y' (the toy axis without friction), uncoupled."""
    w = 2 * math.pi * freq_hz
    a = np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]])
    A = np.kron(np.eye(2), a)
    B = np.kron(np.eye(2), np.array([[0.0], [w * w]]))
    C = np.kron(np.eye(2), np.array([[1.0, 0.0]]))
    return LTIModel(A, B, C, np.zeros((2, 2)), 1.0 / RATE, axes=("x", "y"))


class Plant:
    """A known linear plant (the toy axis's linear part at PLANT_HZ) with smooth additive noise: a machine."""

    limits = LIMITS

    def __init__(self) -> None:
        self.fir = toy.FIRModel.of_toy_axis(history=60, rate_hz=RATE, freq_hz=PLANT_HZ, damping=ZETA)

    def run(self, reference: Trajectory, seed: int = 0) -> SimpleNamespace:
        rng = np.random.default_rng(seed)
        n = lowpass(rng.standard_normal(reference.r.shape), RATE, 15.0, 2)
        noise = n / np.sqrt(np.mean(n * n)) * NOISE_M
        return SimpleNamespace(measured=predict([self.fir, self.fir], reference.r) + noise)


@pytest.fixture(scope="module")
def setup():
    """The corner problem, the model, the plant and the first try (stage 2 through the model)."""
    target, alpha = toy.corner_target(side_m=0.004, speed_m_s=0.02, radius_m=3e-4, dwell_s=0.1)
    problem = toy.target_problem(target, LIMITS, 2.0, 0.5, TOL)
    model = toy.FIRModel.of_toy_axis(history=60, rate_hz=RATE, freq_hz=MODEL_HZ, damping=ZETA)
    start = Stage2Start(target, target, alpha)
    first = solve_stage2(problem, (model, model), start, OPTIMIZER)
    assert first.success
    return SimpleNamespace(problem=problem, model=model, start=start, r0=first.r, plant=Plant())


def trials(setup, ilc, k: int = 3) -> tuple[list[np.ndarray], list[float]]:
    """k trials (seed j for trial j) and the final run (seed 100): the references and the measured L2s (m)."""
    refs, outs, l2 = [setup.r0.copy()], [], []
    for j in range(1, k + 1):
        y = setup.plant.run(Trajectory(refs[-1], rate_hz=RATE), seed=j).measured
        outs.append(y)
        l2.append(l1_l2_linf(y, setup.problem.contour).l2_m)
        refs.append(ilc.update(refs, outs).r)
    y = setup.plant.run(Trajectory(refs[-1], rate_hz=RATE), seed=100).measured
    l2.append(l1_l2_linf(y, setup.problem.contour).l2_m)
    return refs, l2


def noise_floor(setup, r: np.ndarray) -> float:
    return floor(setup.plant, Trajectory(r, rate_hz=RATE), setup.problem.contour, list(range(200, 210))).l2_m


# the Gauss-Newton update tuned for a model that is nearly exact (the plant is 3 % slower): a small input weight and
# no robustness filter (refine.toml's defaults are robust to the simulated stage's far larger model error instead)
EXACT_GN = refine_settings().with_ilc(update="gauss_newton", target="contour", step=1.0, memory=0, weight_input=1e-4,
                                      lowpass_hz=0.0)  # fmt: skip


@pytest.mark.parametrize(
    "settings",
    [EXACT_GN, refine_settings().with_ilc(update="stage2", step=1.0, memory=0, lowpass_hz=40.0)],
    ids=["gauss_newton", "stage2"],
)
def test_model_based_ilc_reaches_the_noise_floor_within_the_limits(setup, settings) -> None:
    ilc = AnnILC(setup.problem, (setup.model, setup.model), setup.start, settings, optimizer=OPTIMIZER)
    refs, l2 = trials(setup, ilc, TRIALS)
    fl = noise_floor(setup, refs[-1])
    assert l2[0] > 4 * fl  # the model's error is well above the floor on the first try
    assert l2[-1] <= 1.3 * fl, (l2, fl)  # measured 1.10 (gauss_newton)
    for r in refs:
        assert check_limits(Trajectory(r, rate_hz=RATE), LIMITS) == []


def test_the_default_update_learns_on_the_linear_plant_within_the_limits(setup) -> None:
    """refine.toml's update (step 0.5 on the latest trial, the robustness filter at 40 Hz, 100 Hz where the target
    is slower than 0.02 m/s: most of this slow toy): a third of the first try's error after 4 trials (measured 4.9 →
    1.6 × the floor, 1.6 with the corner filter off too), every reference within the limits."""
    ilc = AnnILC(setup.problem, (setup.model, setup.model), setup.start, optimizer=OPTIMIZER)
    assert ilc.q.weight.max() == 1.0  # the package's corner filter is on where the toy is slow
    refs, l2 = trials(setup, ilc, TRIALS)
    assert l2[-1] < 0.5 * l2[0] and l2[-1] < l2[1], l2
    for r in refs:
        assert check_limits(Trajectory(r, rate_hz=RATE), LIMITS) == []


def test_lifted_lti_ilc_reaches_the_noise_floor_within_the_limits(setup) -> None:
    ilc = LiftedILC(setup.problem, second_order(MODEL_HZ, ZETA), setup.r0.shape[0])
    refs, l2 = trials(setup, ilc, 2 * TRIALS)  # [lti] step 0.5: half the error per trial, so twice the trials
    fl = noise_floor(setup, refs[-1])
    assert l2[0] > 4 * fl
    assert l2[-1] <= 1.5 * fl, (l2, fl)  # measured 1.43: the lifted law leaves a residual the ANN path does not
    for r in refs:
        assert check_limits(Trajectory(r, rate_hz=RATE), LIMITS) == []


def test_a_step_that_breaks_the_limits_is_halved_where_it_does_or_dropped() -> None:
    """A step refused at sample 60 of 200 is halved there (twice, to 1/4: the first share under 0.3) over the window
    before it, and kept whole far from it; one refused everywhere leaves the previous reference."""
    n = 200
    r_old, r_new = np.zeros((n, 2)), np.ones((n, 2))

    def window(samples: np.ndarray) -> np.ndarray:
        return influence_window(samples, n, RATE, 0.05)

    def near_60(r: np.ndarray) -> Rejection | None:
        return Rejection("too far", np.array([60])) if r[60].max() > 0.3 else None

    r, share, note = backtrack(r_old, r_new, near_60, 4, window, RATE)
    assert share[60] == 0.25 and np.allclose(r[:, 0], share) and np.allclose(r[:, 1], share)
    assert share[:20].min() == 1.0 and share[90:].min() == 1.0  # 20 samples (50 ms) before, 10 ms after: untouched
    assert share[45:62].max() == 0.25 and "too far" in note
    span = note.split(" at ")[1].split(" s ")[0].split("-")  # where it was cut, s: around sample 60 (0.150 s)
    assert float(span[0]) < 0.1 < 0.15 < float(span[1]) < 0.2, note
    r, share, note = backtrack(r_old, r_new, lambda r: Rejection("never", np.array([5])), 2, window, RATE)
    assert np.all(share == 0) and np.all(r == 0) and "previous reference" in note
    r, share, note = backtrack(r_old, r_new, lambda r: None, 2, window, RATE)
    assert np.all(share == 1) and np.all(r == 1) and note == ""


def test_the_influence_window_covers_the_span_before_each_sample() -> None:
    w = influence_window(np.array([100, 300]), 400, RATE, 0.05)  # 20 samples before, 4 after, blurred over 4
    assert w[80:105].min() == 1.0 and w[280:305].min() == 1.0
    assert w[:60].max() < 1e-3 and w[125:260].max() < 1e-3 and w[330:].max() < 1e-3
    assert np.all(np.abs(np.diff(w)) < 0.2)  # no jump: a step weighted by it stays smooth
    assert not influence_window(np.array([], dtype=int), 400, RATE, 0.05).any()


def test_the_update_takes_the_whole_step_where_the_trial_left_the_tolerance(setup) -> None:
    """The Gauss-Newton step with [ilc] step 0.5 and out_of_tolerance_step 1: where the latest trial's output
    leaves μ the change of the reference is twice what it is with out_of_tolerance_step 0.5 on an axis whose target
    moves there, the same on an axis at rest and everywhere else."""
    n = setup.r0.shape[0]
    y = setup.plant.run(Trajectory(setup.r0, rate_hz=RATE), seed=1).measured
    out = y.copy()
    base = refine_settings().with_ilc(step=0.5, out_of_tolerance_step=0.5)
    boost = base.with_ilc(out_of_tolerance_step=1.0)
    ilcs = [
        AnnILC(setup.problem, (setup.model, setup.model), setup.start, s, optimizer=OPTIMIZER) for s in (base, boost)
    ]
    moving = ilcs[0].moving
    j = int(np.flatnonzero((moving[:, 0] == 1.0) & (moving[:, 1] == 0.0))[0]) + 30  # x moves, y rests
    assert moving[j - 25 : j + 5, 0].min() == 1.0 and moving[j - 25 : j + 5, 1].max() == 0.0
    out[j : j + 3] += 3 * TOL  # three samples far outside μ
    steps = []
    for ilc in ilcs:
        b = ilc.bias([setup.r0], [y])
        corrected = tuple(CorrectedModel(setup.model, b[:, a]) for a in range(2))
        steps.append(ilc._gauss_newton(corrected, setup.r0, out) - setup.r0)
    inside = slice(j - 10, j + 3)  # 25 ms before the samples to the samples themselves
    np.testing.assert_allclose(steps[1][inside, 0], 2 * steps[0][inside, 0], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(steps[1][inside, 1], steps[0][inside, 1], rtol=1e-9, atol=1e-15)  # y at rest
    far = np.r_[0 : max(0, j - 60), j + 60 : n]
    np.testing.assert_allclose(steps[1][far], steps[0][far], rtol=0, atol=0)
    assert np.abs(steps[0][inside, 0]).max() > 0  # there is a step to double


def test_the_corrected_model_adds_its_bias_and_keeps_the_models_jacobian(setup) -> None:
    n = setup.r0.shape[0]
    bias = np.linspace(0, 1e-6, n)
    cm = CorrectedModel(setup.model, bias)
    r = setup.r0[:, 0]
    assert np.allclose(cm.predict(r), setup.model.predict(r) + bias)
    assert np.array_equal(cm.jacobian(r), setup.model.jacobian(r))
    assert cm.history == setup.model.history and not _has_band_jacobian(cm)  # the FIR model has no band form
    with pytest.raises(PrecompError, match="samples"):
        cm.predict(r[:-1])


def test_the_corrected_model_keeps_the_band_fast_path() -> None:
    class Band:
        history, lag = 3, 1

        def predict(self, r):
            return 2 * r

        def jacobian(self, r, dense=True):
            return "band" if not dense else "dense"

        def windows(self, r):
            return np.zeros((len(r), 3))

        def jacobian_windows(self, w):
            return np.ones(len(w)), np.zeros((len(w), 3))

    cm = CorrectedModel(Band(), np.full(4, 0.5))
    assert _has_band_jacobian(cm) and cm.jacobian(np.zeros(4), dense=False) == "band"
    y, _ = cm.jacobian_windows(cm.windows(np.zeros(4)))
    assert np.allclose(y, 1.5)


def test_the_lifted_response_is_the_models_simulation() -> None:
    lti = second_order(MODEL_HZ, ZETA)
    r = np.cumsum(np.random.default_rng(0).standard_normal((120, 2)) * 1e-4, axis=0) + 0.01
    G = lifted_response(lti, 120, RATE)
    assert np.allclose((G @ r.T.reshape(-1)).reshape(2, -1).T, lti.simulate(r, RATE), atol=1e-12)


def test_the_settings_are_checked() -> None:
    assert isinstance(refine_settings(), RefineSettings)
    with pytest.raises(PrecompError, match="step"):
        refine_settings().with_ilc(step=0.0)
    with pytest.raises(PrecompError, match="no_such_key"):
        refine_settings().with_lti(no_such_key=1.0)
    with pytest.raises(PrecompError, match="update"):
        refine_settings().with_ilc(update="newton")
    with pytest.raises(PrecompError, match="target"):
        refine_settings().with_ilc(target="nearest")
    with pytest.raises(PrecompError, match="corner_lowpass_hz"):
        refine_settings().with_ilc(lowpass_hz=40.0, corner_lowpass_hz=20.0)
    with pytest.raises(PrecompError, match="corner_speed_m_s"):
        refine_settings().with_ilc(corner_speed_m_s=-0.01)
    with pytest.raises(PrecompError, match="out_of_tolerance_step"):
        refine_settings().with_ilc(out_of_tolerance_step=0.0)


def test_the_robustness_filter_raises_its_cutoff_only_where_the_target_is_slow() -> None:
    """A path at 0.1 m/s with a 0.2 s stop in the middle: away from the stop Q is the 40 Hz low-pass, within it the
    120 Hz one (which passes a 70-80 Hz signal that 40 Hz removes); with the corner cut-off 0 Q is 40 Hz alone."""
    n = 800
    speed = np.full(n, 0.1)
    speed[350:430] = 0.0
    target = np.column_stack([np.cumsum(speed) / RATE, np.zeros(n)])
    t = np.arange(n) / RATE
    x = np.column_stack([np.sin(2 * np.pi * 80.0 * t), np.cos(2 * np.pi * 70.0 * t)]) * 1e-6
    plain = lowpass(x, RATE, 40.0, 2)
    q = RobustnessFilter(target, RATE, 40.0, 2, corner_cutoff_hz=120.0, corner_speed_m_s=0.02)
    out = q(x)
    assert q.weight[360:420].min() == 1.0 and q.weight[:300].max() == 0.0 and q.weight[480:].max() == 0.0
    np.testing.assert_allclose(out[:300], plain[:300], atol=1e-15)
    np.testing.assert_allclose(out[370:410], lowpass(x, RATE, 120.0, 2)[370:410], atol=1e-15)
    assert np.std(out[370:410]) > 5 * np.std(plain[370:410])  # the 70-80 Hz signal passes only in the stop
    np.testing.assert_allclose(q(x[:, 0]), out[:, 0], atol=1e-15)  # one axis as (N,)
    off = RobustnessFilter(target, RATE, 40.0, 2, corner_cutoff_hz=0.0, corner_speed_m_s=0.02)
    np.testing.assert_array_equal(off(x), plain)


def test_the_gauss_newton_step_inverts_a_known_response() -> None:
    """With no weight the step is J⁻¹ e; a weight shortens it."""
    J = np.tril(np.full((6, 6), 0.3)) + 0.7 * np.eye(6)
    e = np.linspace(-1.0, 2.0, 6)
    assert np.allclose(J @ gauss_newton_step(J, e, 0.0), e)
    assert np.linalg.norm(gauss_newton_step(J, e, 0.1)) < np.linalg.norm(gauss_newton_step(J, e, 0.0))
