"""Why the model-based ILC does not reach the floor: noise against systematic error, the models' transfer, the loop.

Usage:
  python scripts/ilc_study.py transfer PART --amax A [--rounds R] [--update U] [options]
  python scripts/ilc_study.py loop PART --amax A [--trials 3] [--seed 0] [--update U] [options]
  python scripts/ilc_study.py draws PART --amax A [--draws 20] [options]
  python scripts/ilc_study.py response PART --amax A
  python scripts/ilc_study.py dither PART --amax A [--compare-machine FILE]
  python scripts/ilc_study.py repeat PART --amax A [--trials K] [--seed S] [--update U] [options]
  python scripts/ilc_study.py ideal PART --amax A [--seeds 10]
  python scripts/ilc_study.py floors PART --amax A [--draws 8] [--seeds 10]

``transfer`` (noise taken out): the part's first try r_0 (``optimize_contour``, cached in ``--cache``) is run with
``--seeds`` seeds (from 1000, the floor's); the mean output ȳ_0 carries only floor/√S of noise, so its contour error
is the first try's *systematic* error. One update is made from ȳ_0 (as if it were a trial), the new reference is run
on S fresh seeds (1000 + 1000 k on) and the mean output's error is compared with the error the update predicted;
``change_error_rel`` is |Δȳ − Δŷ| / |Δŷ|, the measured change of the mean output against the predicted change.
``--rounds R`` repeats this R times.

``loop``: ``precomp refine``'s loop (precomp.workflows.refine.refine, the same seeds; the first try from the cache,
which is what ``optimize_contour`` gives), plus the final reference run on 10 more seeds (5000 on):
``final_on_seeds`` has its mean single-run error ``per_run_mean``, the mean output's (``systematic``) and the floor.

``draws``: ``loop`` with ``precomp refine --seed`` 0 … D − 1 (``--draws D``): since the trials' seeds are a draw as much
as the final run's, how many draws meet issue 20's refine criteria (L2 ≤ 1.3 × the floor, L∞ ≥ 85 % better than the
same-time baseline) on the fresh seed (``met_fresh_seed``, what ``precomp refine`` reports) and on the mean of the
final reference's 10 more seeds (``met_ten_seeds``), with the medians of each figure.

``response``: how well the models predict the machine's response to a small change of the reference: r_0 plus a
1 µm band-limited random change, run with the same seed as r_0 (the same seed gives the same run-to-run variation,
so the difference is the response alone), against the ANNs' and the LTI model's predicted change.

``dither``: the machine's response to ± 1 µm band-limited changes of r_0 (same seed), split into its odd part
(½(Δy₊ − Δy₋), what a linear model can predict) and its even part (½(Δy₊ + Δy₋), the same whichever the sign),
RMS per µm of change; ``--compare-machine`` repeats it on another machine file (e.g. the same preset with
``[friction] enabled = false``) with the same reference. It also gives how the run-to-run noise (10 seeds' outputs
minus their mean) spreads its power over frequency.

``repeat``: the update alone, without run-to-run noise: K trials and updates from the first try, every run with
the same seed, so that what changes from trial to trial is only what the update did.

``ideal``: what a perfect ILC would measure, one run at a time: the output of each of the floor's runs of r_0
(``--seeds`` from ``[floor] first_seed``, refine's floor with the default 10) with its systematic error removed (the
run's deviation from the mean output, put back on the contour: the floor's own "perfect but noisy" outputs), each
against issue 20's thresholds, L2 ≤ 1.3 × the floor and L∞ ≥ 85 % better than the same-time baseline (seed 0, as
``precomp refine`` plays it). ``share_meeting`` is how many of these runs meet each, i.e. how often a final run on
a fresh seed could meet the criteria if the ILC had removed every systematic error; ``linf_t_s`` is when each
such run's worst sample comes (s from the start), ``scatter_um`` the runs' standard deviation there (the larger
axis). ``measured_linf_um`` is the same run as measured and ``systematic_linf_um`` the mean output's L∞: with
``--amax 3`` this says whether the first try's runs outside μ are its systematic error or the run-to-run scatter.

``floors``: how much the floor itself scatters with its seeds: the floor of r_0 (as ``precomp refine`` measures it,
each run approached) from ``--draws`` sets of ``--seeds`` seeds, set k from 1000 + 1000 k (set 0 is refine's own,
``[floor] first_seed``), with their mean, standard deviation, least and largest L2.

``--secant-gain SIGMA`` (gauss_newton, tried and not kept: docs/results/settings_history.md): from the second update
on, the Gauss-Newton step goes through diag(g) J instead of J, g the machine's local gain on the models' predicted
change between the last two trials, g = (G(m p) + λ²) / (G(p²) + λ²) per axis and sample (p = γ(r_k) − γ(r_{k−1}),
m = y_k − y_{k−1}, G a Gaussian smoothing of SIGMA samples, λ = ``--secant-lambda-um``), clipped to [0.25, 2].

``--step-schedule B1,B2,...`` (gauss_newton, tried and not kept: docs/results/refine.md): update k takes the step
B_k (the last one from then on) instead of ``[ilc] step``, e.g. 1, 1/2, 1/3, which with an exact model averages
the trials' noise. ``--start-memory-s S`` (tried and not kept): in the S seconds after each axis starts from rest
(its target slower than ``[stage2] start_rest_m_s`` before), blended in over 10 ms, the correction averages every
trial so far (memory 0) instead of the latest one, since the run-to-run variation is largest there.

``--start-step G`` (gauss_newton, tried and not kept at stop 31: docs/results/refine.md): in the 100 ms after each
axis starts from rest inside the contour (and 10 ms before; the contour's own start, which the approach loads, is
left out) only the share G of the step is taken, since there the runs scatter most (letter r's x breakaway at
1.62 s: 4.6 µm standard deviation at one sample against a median of 1.0 along the path). ``--tangential-weight W``
(gauss_newton, tried and not kept): the error e of the step is n nᵀe + W t tᵀe in stage 2's local frames (n the
normal, t the tangent), so that a lag along the path weighs W of an error across it.

``--response-fir HALF`` (gauss_newton, tried and not kept at stop 32: docs/optimization.md): from the second update on
the step goes through H J instead of J, H per axis the map from the models' predicted change between the last two
trials to the measured one, H v = h_m ⋆ (moving ⊙ v) + h_r ⋆ (resting ⊙ v) with two FIRs of lags −HALF..HALF fitted
by least squares and shrunk to the identity (``--response-lambda``); it prints the taps it fits.

``--influence-s S`` is ``refine.toml [trials] influence_s``, how long before each sample that breaks the tolerance or
a limit a rejected step is halved (``--ilc out_of_tolerance_step=0.5`` switches the whole step off).

Every run is played as ``precomp refine`` plays it, its approach first (``refine.toml [approach]``;
``--approach-m 0``: from rest at the contour's start, as before stop 30).

Updates (``--update``): ``gauss_newton`` and ``stage2`` (``--method ann`` with that ``[ilc] update``) and ``lti``.
Options change refine.toml's ``[ilc]`` / ``[lti]`` (``--step``, ``--lowpass``, ``--ilc KEY=VALUE``) and stage 2's
settings for ``stage2`` (``--solver``, ``--aim-band``, ``--smooth``, ``--max-iter``). Seeded and deterministic;
prints one JSON object (µm).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from precomp.cli._common import resolve_part
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.metrics import ContourMetrics, closest, deviation, l1_l2_linf
from precomp.optimize.ilc import lifted_response, path_speed, refine_settings
from precomp.optimize.pipeline import optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import default_settings
from precomp.optimize.stage2 import predict
from precomp.trajectory import Trajectory, baseline
from precomp.workflows import refine as wf

KINDS = {"update": str, "target": str, "memory": int, "lowpass_order": int}
SECANT_CLIP = (0.25, 2.0)


def secant_gains(models: Any, refs: list[np.ndarray], outs: list[np.ndarray], sigma: float, lam_m: float) -> Any:
    """Per axis (N,) the machine's local gain on the models' predicted change between the last two trials, or None
    before the second trial (``--secant-gain``)."""
    from scipy.ndimage import gaussian_filter1d

    if len(refs) < 2:
        return None
    p = predict(models, refs[-1]) - predict(models, refs[-2])
    m = outs[-1] - outs[-2]
    g = (gaussian_filter1d(m * p, sigma, axis=0) + lam_m**2) / (gaussian_filter1d(p * p, sigma, axis=0) + lam_m**2)
    return np.clip(g, *SECANT_CLIP)


def with_jacobian_map(ilc: Any, estimate: Any, apply: Any) -> None:
    """Patch ``ilc`` (an AnnILC, gauss_newton) so that each update first computes ``estimate(references, measured)``
    and its step goes through ``apply(estimate, a, J)`` in place of axis a's Jacobian J (None: J as it is)."""
    from precomp.optimize import ilc as ilc_mod

    plain_update, plain_jacobian = ilc.update, ilc_mod.dense_jacobian
    state: list[Any] = [None]

    def update(references: Any, measured: Any, progress: Any = None) -> Any:
        state[0] = estimate(list(references), list(measured))
        return plain_update(references, measured, progress)

    def jacobian(model: Any, r: np.ndarray) -> np.ndarray:
        J = plain_jacobian(model, r)
        base = getattr(model, "model", model)  # a CorrectedModel's own model
        if state[0] is None or not any(base is m for m in ilc.models):
            return J
        a = next(k for k, m in enumerate(ilc.models) if base is m)
        return apply(state[0], a, J)

    ilc.update, ilc_mod.dense_jacobian = update, jacobian


def with_secant_gain(ilc: Any, sigma: float, lam_m: float) -> None:
    """Patch ``ilc`` so that its step goes through diag(g) J (``--secant-gain``): each update computes g, and the
    package's Jacobian of axis a's corrected model is scaled by g_a."""
    with_jacobian_map(
        ilc,
        lambda refs, outs: secant_gains(ilc.models, refs, outs, sigma, lam_m),
        lambda g, a, J: g[:, a : a + 1] * J,
    )


def response_filters(
    models: Any, refs: list[np.ndarray], outs: list[np.ndarray], moving: np.ndarray, half: int, lam: float
) -> Any:
    """Per axis the (N × N) map H from the models' predicted change between the last two trials to the machine's
    measured one, or None before the second trial (``--response-fir``): H v = h_m ⋆ (moving ⊙ v) + h_r ⋆ (rest ⊙ v),
    two FIRs of lags −half..half fitted by least squares, shrunk to the identity by ``lam`` (relative to the
    regressors' energy)."""
    if len(refs) < 2:
        return None
    p = predict(models, refs[-1]) - predict(models, refs[-2])
    m = outs[-1] - outs[-2]
    n, lags = p.shape[0], range(-half, half + 1)
    out = []
    for a in range(p.shape[1]):
        parts = [p[:, a] * moving[:, a], p[:, a] * (1.0 - moving[:, a])]
        X = np.column_stack([np.eye(n, k=-lag) @ v for v in parts for lag in lags])
        h0 = np.array([1.0 if lag == 0 else 0.0 for _ in parts for lag in lags])
        G = X.T @ X
        reg = lam * np.trace(G) / G.shape[0]
        h = np.linalg.solve(G + reg * np.eye(G.shape[0]), X.T @ m[:, a] + reg * h0)
        fit0, fit = np.sum((m[:, a] - X @ h0) ** 2), np.sum((m[:, a] - X @ h) ** 2)
        k = len(lags)
        masks = (moving[:, a], 1.0 - moving[:, a])
        H = np.zeros((n, n))
        for i, (mask, lag) in enumerate((mask, lag) for mask in masks for lag in lags):
            H += h[i] * np.eye(n, k=-lag) * mask[None, :]
        print(
            f"response-fir axis {a}: taps moving {np.round(h[:k], 2).tolist()} rest {np.round(h[k:], 2).tolist()}, "
            f"residual {fit / max(fit0, 1e-30):.3f} of the identity's",
            file=sys.stderr,
        )
        out.append(H)
    return out


def with_response_fir(ilc: Any, half: int, lam: float) -> None:
    """Patch ``ilc`` so that from the second update its step goes through H_a J, H_a the :func:`response_filters`
    of axis a (``--response-fir``)."""
    with_jacobian_map(
        ilc,
        lambda refs, outs: response_filters(ilc.models, refs, outs, ilc.moving, half, lam),
        lambda H, a, J: H[a] @ J,
    )


def with_step_schedule(ilc: Any, steps: list[float]) -> None:
    """Patch ``ilc`` (an AnnILC) so that update k takes ``steps[k − 1]`` (the last one after the list's end)."""
    plain_update = ilc.update

    def update(references: Any, measured: Any, progress: Any = None) -> Any:
        ilc.settings = ilc.settings.with_ilc(step=steps[min(len(references), len(steps)) - 1])
        return plain_update(references, measured, progress)

    ilc.update = update


def with_start_step(ilc: Any, share: float, window_s: float = 0.1) -> None:
    """Patch ``ilc`` (an AnnILC, gauss_newton) so that it takes ``share`` of its step in :func:`start_windows` after
    the axis starts inside the contour (``--start-step``)."""
    w = start_windows(ilc.start.target, ilc.problem.rate_hz, window_s, skip_first=True)
    plain = ilc._gauss_newton

    def gauss_newton(corrected: Any, r_k: np.ndarray, latest_m: np.ndarray) -> np.ndarray:
        return r_k + (1.0 - (1.0 - share) * w) * (plain(corrected, r_k, latest_m) - r_k)

    ilc._gauss_newton = gauss_newton


def with_tangential_weight(ilc: Any, weight: float) -> None:
    """Patch ``ilc`` (an AnnILC, gauss_newton, target time_law) so that its error's component along the path weighs
    ``weight`` (``--tangential-weight``); the step is ``[ilc] step`` throughout."""
    from precomp.optimize.stage2 import normals

    n = normals(ilc.start.alpha)
    t = np.column_stack([n[:, 1], -n[:, 0]])

    def gauss_newton(corrected: Any, r_k: np.ndarray, latest_m: np.ndarray) -> np.ndarray:
        e = ilc.start.target - predict(corrected, r_k)
        e = n * np.sum(n * e, axis=1, keepdims=True) + weight * t * np.sum(t * e, axis=1, keepdims=True)
        return r_k + ilc.settings.ilc.step * ilc.q(ilc.direction(corrected, r_k, e))

    ilc._gauss_newton = gauss_newton


def start_windows(target_m: np.ndarray, rate_hz: float, window_s: float, skip_first: bool = False) -> np.ndarray:
    """(N, 2) weights in [0, 1]: one in the ``window_s`` after each axis of ``target_m`` starts from rest (and 10 ms
    before), blurred over 10 ms; with ``skip_first``, not at the contour's own start (a start in its first 50 ms)."""
    from scipy.ndimage import gaussian_filter1d

    rest = np.abs(np.gradient(target_m, axis=0) * rate_hz) < default_settings().stage2.start_rest_m_s
    w = np.zeros(target_m.shape)
    for a in range(target_m.shape[1]):
        for k in np.flatnonzero(rest[:-1, a] & ~rest[1:, a]) + 1:
            if skip_first and k < 0.05 * rate_hz:
                continue
            w[max(0, k - int(0.01 * rate_hz)) : k + int(window_s * rate_hz), a] = 1.0
        w[:, a] = np.clip(2.0 * gaussian_filter1d(w[:, a], 0.01 * rate_hz), 0.0, 1.0)
    return w


def with_start_memory(ilc: Any, window_s: float) -> None:
    """Patch ``ilc`` (an AnnILC) so that its correction averages every trial in :func:`start_windows`, the latest
    one elsewhere (``--start-memory-s``)."""
    from precomp.optimize.ilc import mean_residual

    w = start_windows(ilc.start.target, ilc.problem.rate_hz, window_s)

    def bias(references: Any, measured: Any) -> np.ndarray:
        latest = mean_residual(references[-1:], measured[-1:], ilc.models)
        every = mean_residual(references, measured, ilc.models)
        return ilc.q(latest + w * (every - latest))

    ilc.bias = bias


def _um(m: ContourMetrics) -> list[float]:
    return [round(m.l1_m * 1e6, 3), round(m.l2_m * 1e6, 3), round(m.linf_m * 1e6, 3)]


def _rms_um(v: np.ndarray) -> float:
    return round(float(np.sqrt(np.mean(v**2))) * 1e6, 3)


def _runs(s: SimpleNamespace, r: np.ndarray, seeds: list[int], machine: Any = None) -> np.ndarray:
    """The contour's output (seeds × N × axes, m) of ``r`` played as precomp refine plays it (its approach first)
    on ``machine`` (default the study's)."""
    machine = machine or s.machine
    program = s.approach.program(Trajectory(r, rate_hz=s.problem.rate_hz), machine.limits, check=False)
    return np.stack([wf.play(machine, program, seed) for seed in seeds])


def _band_change(rng: np.random.Generator, n: int, band_hz: tuple[float, float], rate: float) -> np.ndarray:
    """A random change of the reference (n, 2), m: white noise band-passed to ``band_hz`` (zero-phase), 1 µm RMS."""
    from scipy.signal import butter, sosfiltfilt

    sos = butter(2, list(band_hz), btype="band", fs=rate, output="sos")
    p = sosfiltfilt(sos, rng.standard_normal((n, 2)), axis=0)
    return p * (1e-6 / np.sqrt(np.mean(p**2)))


def _stats(outputs: np.ndarray, contour: Any) -> dict[str, list[float]]:
    """The mean output's contour error (systematic), each run's (averaged over the runs) and the floor, µm."""
    mean = outputs.mean(axis=0)
    on = contour.at(closest(mean, contour).progress_m)

    def avg(ms: list[ContourMetrics]) -> list[float]:
        return [round(float(np.mean([getattr(m, k) for m in ms])) * 1e6, 3) for k in ("l1_m", "l2_m", "linf_m")]

    return {
        "systematic": _um(l1_l2_linf(mean, contour)),
        "per_run_mean": avg([l1_l2_linf(y, contour) for y in outputs]),
        "floor": avg([l1_l2_linf(on + (y - mean), contour) for y in outputs]),
    }


def _setup(args: argparse.Namespace) -> SimpleNamespace:
    """Machine, models, problem, the cached first try, the settings and the updater the options ask for."""
    machine, models = ModelBundle.load_with_machine(args.models, args.machine)
    part = load_part(resolve_part(args.part), limits=machine.limits)
    problem = ContourProblem.create(part.contours[0], machine.limits, args.amax, None, None, models.rate_hz)
    cache = Path(args.cache) / f"{machine.name}_{models.folder.name}_{part.name}_a{args.amax:g}_r0.npy"
    if not cache.is_file():
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.save(cache, optimize_contour(problem, models).reference.r)
    r0 = np.load(cache)
    s2 = {k: v for k, v in (("solver", args.solver), ("aim_band_fraction", args.aim_band),
                            ("smooth_weight", args.smooth), ("max_iter", args.max_iter)) if v is not None}  # fmt: skip
    optimizer = default_settings().with_stage2(**s2) if s2 else default_settings()
    changes: dict[str, Any] = {k: KINDS.get(k, float)(v) for k, v in (kv.split("=", 1) for kv in args.ilc)}
    changes.update({k: v for k, v in (("step", args.step), ("lowpass_hz", args.lowpass)) if v is not None})
    settings = refine_settings()
    if args.update == "lti":
        settings = settings.with_lti(**changes) if changes else settings
    else:
        settings = settings.with_ilc(**{**changes, "update": args.update})
    if args.approach_m is not None:
        settings = settings.with_approach(distance_m=args.approach_m)
    if args.influence_s is not None:
        settings = settings.with_trials(influence_s=args.influence_s)
    method = "lti" if args.update == "lti" else "ann"
    start = wf.stage2_start(problem, models, optimizer, r0.shape[0])
    approach = wf.Approach.for_problem(problem, start.target, settings.approach)
    ilc = wf.updater(method, problem, models, start, settings, optimizer)
    if args.secant_gain:
        if method != "ann" or settings.ilc.update != "gauss_newton" or settings.ilc.target != "time_law":
            raise SystemExit("ilc_study.py: error: --secant-gain needs --update gauss_newton and [ilc] target time_law")
        with_secant_gain(ilc, args.secant_gain, args.secant_lambda_um * 1e-6)
        wf.updater = lambda *a, **k: ilc  # loop: refine's updater, made with the same arguments, is this one
    if args.response_fir is not None:
        if method != "ann" or settings.ilc.update != "gauss_newton":
            raise SystemExit("ilc_study.py: error: --response-fir needs --update gauss_newton")
        with_response_fir(ilc, args.response_fir, args.response_lambda)
        wf.updater = lambda *a, **k: ilc
    if args.start_step is not None or args.tangential_weight is not None:
        if method != "ann" or settings.ilc.update != "gauss_newton" or settings.ilc.target != "time_law":
            raise SystemExit("ilc_study.py: error: --start-step and --tangential-weight need --update gauss_newton")
        if args.tangential_weight is not None:
            with_tangential_weight(ilc, args.tangential_weight)
        if args.start_step is not None:
            with_start_step(ilc, args.start_step)
        wf.updater = lambda *a, **k: ilc
    if args.step_schedule or args.start_memory_s:
        if method != "ann" or settings.ilc.update != "gauss_newton":
            raise SystemExit("ilc_study.py: error: --step-schedule and --start-memory-s need --update gauss_newton")
        if args.step_schedule:
            with_step_schedule(ilc, [float(b) for b in args.step_schedule.split(",")])
        if args.start_memory_s:
            with_start_memory(ilc, args.start_memory_s)
        wf.updater = lambda *a, **k: ilc
    return SimpleNamespace(machine=machine, models=models, part=part.name, problem=problem, r0=r0, stage2=s2,
                           optimizer=optimizer, settings=settings, method=method, ilc=ilc,
                           approach=approach)  # fmt: skip


def _header(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    table = s.settings.lti if s.method == "lti" else s.settings.ilc
    return {"study": args.what, "part": s.part, "a_max": args.amax, "machine": s.machine.name,
            "models": str(s.models.folder), "method": s.method, "settings": vars(table),
            "stage2": s.stage2}  # fmt: skip


def transfer(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """Updates from nearly noise-free mean outputs: predicted against measured systematic error."""
    contour = s.problem.contour
    outs = _runs(s, s.r0, list(range(1000, 1000 + args.seeds)))
    predicted0 = _um(l1_l2_linf(predict(s.models.sequence_models, s.r0), contour))
    rounds: list[dict[str, Any]] = [{"round": 0, **_stats(outs, contour), "ann_predicted": predicted0}]
    refs, means = [s.r0], [outs.mean(axis=0)]
    for k in range(1, args.rounds + 1):
        t0 = time.perf_counter()
        step = s.ilc.update(refs, means)
        secs = time.perf_counter() - t0
        outs = _runs(s, step.r, list(range(1000 + 1000 * k, 1000 + 1000 * k + args.seeds)))
        y = outs.mean(axis=0)
        d_meas, d_pred = y - means[-1], step.predicted - means[-1]
        rounds.append({
            "round": k, "update_s": round(secs, 1), "alpha": step.alpha, "note": step.note,
            "predicted": _um(l1_l2_linf(step.predicted, contour)), **_stats(outs, contour),
            "dr_rms_um": _rms_um(step.r - refs[-1]),
            "dr_max_um": round(float(np.max(np.abs(step.r - refs[-1]))) * 1e6, 3),
            "change_rms_um": _rms_um(d_pred),
            "change_error_rel": round(float(np.linalg.norm(d_meas - d_pred) / max(np.linalg.norm(d_pred), 1e-30)), 3),
        })  # fmt: skip
        refs.append(step.r)
        means.append(y)
    return {"seeds": args.seeds, "rounds": rounds}


def loop(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """precomp refine's loop with the cached first try, and its final reference on 10 more seeds."""
    first = SimpleNamespace(reference=Trajectory(s.r0, rate_hz=s.problem.rate_hz), message="ok")
    wf.optimize_contour = lambda *a, **k: first  # the first try is deterministic: optimize_contour's, cached
    res = wf.refine(s.problem, s.machine, s.models, args.trials, s.method, args.seed, s.settings, s.optimizer,
                    part=s.part)  # fmt: skip
    out = res.to_json()
    outs = _runs(s, res.final_reference.r, list(range(5000, 5000 + args.seeds)))
    out["final_on_seeds"] = _stats(outs, s.problem.contour)
    keys = ("trial", "alpha", "note", "update_s", "predicted_next")
    out["details"] = [{k: t[k] for k in keys} for t in res.details()["trials"]]
    return out


def draws(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """``loop`` with refine's seed 0 … ``--draws`` − 1: how often issue 20's refine criteria hold on the fresh seed,
    and on the mean of the final reference's 10 more seeds (the trials' own seeds are a draw too)."""
    L2_X, LINF_PCT = 1.3, 85.0
    rows = []
    for seed in range(args.draws):
        out = loop(argparse.Namespace(**{**vars(args), "seed": seed}), s)
        fin, ten, fl = out["final"], out["final_on_seeds"], out["floor"]["l2_um"]
        base = out["baseline"]["linf_um"]
        rows.append({
            "seed": seed, "x_floor_l2": fin["x_floor"]["l2"], "linf_gain_pct": fin["improvement_pct"]["linf"],
            "linf_um": fin["measured"]["linf_um"], "baseline_linf_um": base,
            "ten_seeds_x_floor_l2": ten["per_run_mean"][1] / fl,
            "ten_seeds_linf_gain_pct": 100.0 * (1.0 - ten["per_run_mean"][2] / base),
            "systematic_l2_um": ten["systematic"][1], "final_floor_l2_x": ten["floor"][1] / fl,
        })  # fmt: skip

    def met(key_l2: str, key_linf: str) -> dict[str, int]:
        l2 = [r[key_l2] <= L2_X for r in rows]
        linf = [r[key_linf] >= LINF_PCT for r in rows]
        return {"l2": sum(l2), "linf": sum(linf), "both": sum(a and b for a, b in zip(l2, linf, strict=True))}

    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0] if k != "seed"}
    return {
        "draws": args.draws,
        "met_fresh_seed": met("x_floor_l2", "linf_gain_pct"),
        "met_ten_seeds": met("ten_seeds_x_floor_l2", "ten_seeds_linf_gain_pct"),
        "median": med,
        "rows": rows,
    }


def response(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """The machine's response to 1 µm band-limited changes of r_0 (same seed) against the models' predictions."""
    rate, n, anns = s.problem.rate_hz, s.r0.shape[0], s.models.sequence_models
    G = lifted_response(s.models.lti, n, rate)
    y0, g0 = _runs(s, s.r0, [1])[0], predict(anns, s.r0)
    rng = np.random.default_rng(5)
    bands = []
    for lo, hi in ((0.3, 3.0), (3.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0)):
        p = _band_change(rng, n, (lo, hi), rate)
        dy = _runs(s, s.r0 + p, [1])[0] - y0
        dg = predict(anns, s.r0 + p) - g0
        dl = (G @ p.T.reshape(-1)).reshape(2, -1).T
        bands.append({"band_hz": [lo, hi], "measured_um": _rms_um(dy), "ann_um": _rms_um(dg),
                      "ann_error_um": _rms_um(dy - dg), "lti_error_um": _rms_um(dy - dl)})  # fmt: skip
    return {"change_rms_um": 1.0, "bands": bands}


def repeat(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """``--trials`` updates from r_0, every run with seed ``--seed``: each trial's measured error, where its worst
    sample is (and how fast the target moves there) and the update's α."""
    rate = s.problem.rate_hz
    speed = path_speed(s.ilc.start.target, rate)
    refs, outs, trials = [s.r0], [], []
    for k in range(1, args.trials + 2):
        outs.append(_runs(s, refs[-1], [args.seed])[0])
        dev = deviation(outs[-1], s.problem.contour)
        worst = int(np.argmax(dev))
        where = {"sample": worst, "target_speed_mm_s": round(float(speed[worst]) * 1e3, 1)}
        trials.append({"trial": k, "measured": _um(l1_l2_linf(outs[-1], s.problem.contour)), "worst": where})
        if k <= args.trials:
            step = s.ilc.update(refs, outs)
            trials[-1]["alpha"] = step.alpha
            refs.append(step.r)
    return {"seed": args.seed, "trials": trials}


def ideal(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """Each floor run of r_0 without its systematic error against issue 20's L2 and L∞ thresholds, where its worst
    sample is, and the same runs as measured (systematic error included) against the tolerance."""
    contour, rate = s.problem.contour, s.problem.rate_hz
    seeds = wf.floor_seeds(s.settings, args.seeds)
    outs = _runs(s, s.r0, seeds)
    mean = outs.mean(axis=0)
    on = contour.at(closest(mean, contour).progress_m)
    perfect = [on + (y - mean) for y in outs]
    each = [l1_l2_linf(y, contour) for y in perfect]
    fl_l2 = float(np.mean([m.l2_m for m in each]))
    same_time = baseline(contour, Trajectory(s.r0, rate_hz=rate).duration_s, rate)
    base = l1_l2_linf(_runs(s, same_time.r, [0])[0], contour)
    l2_max, linf_max, tol = 1.3 * fl_l2, 0.15 * base.linf_m, s.problem.tol_m
    scatter = outs.std(axis=0).max(axis=1)  # per sample, the larger axis's run-to-run std
    runs = []
    for seed, m, y, measured in zip(seeds, each, perfect, outs, strict=True):
        worst = int(np.argmax(deviation(y, contour)))
        runs.append({"seed": seed, "l2_um": round(m.l2_m * 1e6, 3), "linf_um": round(m.linf_m * 1e6, 3),
                     "linf_t_s": round(worst / rate, 4), "scatter_um": round(float(scatter[worst]) * 1e6, 2),
                     "meets_l2": m.l2_m <= l2_max,
                     "meets_linf": m.linf_m <= linf_max,
                     "measured_linf_um": round(float(np.max(deviation(measured, contour))) * 1e6, 3)})  # fmt: skip
    n = len(runs)
    return {
        "floor_l2_um": round(fl_l2 * 1e6, 3), "baseline_linf_um": round(base.linf_m * 1e6, 3),
        "l2_max_um": round(l2_max * 1e6, 3), "linf_max_um": round(linf_max * 1e6, 3), "runs": runs,
        "share_meeting": {"l2": sum(r["meets_l2"] for r in runs) / n, "linf": sum(r["meets_linf"] for r in runs) / n,
                          "both": sum(r["meets_l2"] and r["meets_linf"] for r in runs) / n},
        "systematic_linf_um": round(float(np.max(deviation(mean, contour))) * 1e6, 3),
        "measured_share_within_tolerance": sum(r["measured_linf_um"] <= tol * 1e6 for r in runs) / n,
    }  # fmt: skip


def floors(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """The floor of r_0 from ``--draws`` sets of ``--seeds`` seeds (set k from 1000 + 1000 k; set 0 is refine's)."""
    sets = []
    for k in range(args.draws):
        first = 1000 + 1000 * k
        outs = _runs(s, s.r0, list(range(first, first + args.seeds)))
        sets.append({"first_seed": first, "floor": _stats(outs, s.problem.contour)["floor"]})
    l2 = np.array([f["floor"][1] for f in sets])
    return {"seeds": args.seeds, "sets": sets, "l2_um": {"mean": round(float(l2.mean()), 3),
            "std": round(float(l2.std(ddof=1)), 3) if l2.size > 1 else None, "min": float(l2.min()),
            "max": float(l2.max()), "refine_set": float(l2[0])}}  # fmt: skip


def dither(args: argparse.Namespace, s: SimpleNamespace) -> dict[str, Any]:
    """Odd and even parts of the response to ± 1 µm band-limited changes of r_0, per machine and band."""
    from precomp.machine import load_machine

    rate, n = s.problem.rate_hz, s.r0.shape[0]
    machines = [s.machine] + ([load_machine(args.compare_machine)] if args.compare_machine else [])
    out = []
    for machine in machines:
        y0 = _runs(s, s.r0, [1], machine)[0]
        rng = np.random.default_rng(3)
        for lo, hi in ((3.0, 10.0), (10.0, 40.0), (40.0, 80.0), (80.0, 150.0)):
            p = _band_change(rng, n, (lo, hi), rate)
            up, down = (_runs(s, s.r0 + sign * p, [1], machine)[0] - y0 for sign in (1.0, -1.0))
            out.append({"machine": machine.name, "band_hz": [lo, hi], "odd_per_um": _rms_um(0.5 * (up - down)),
                        "even_per_um": _rms_um(0.5 * (up + down))})  # fmt: skip
    outs = _runs(s, s.r0, list(range(1000, 1010)))
    power = np.abs(np.fft.rfft(outs - outs.mean(axis=0), axis=1)) ** 2
    freq = np.fft.rfftfreq(n, 1.0 / rate)
    edges = (0.0, 3.0, 10.0, 30.0, 60.0, 0.5 * rate)
    band = np.digitize(freq, edges[1:-1])  # bin j: edges[j] <= f < edges[j + 1], the last up to Nyquist
    shares = {f"{edges[j]:g}-{edges[j + 1]:g}": round(float(power[:, band == j].sum() / power.sum()), 3)
              for j in range(len(edges) - 1)}  # fmt: skip
    return {"change_rms_um": 1.0, "bands": out, "noise_power_share_by_band_hz": shares}


def main(argv: list[str] | None = None) -> int:
    """Parse, run the study, print JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=["transfer", "loop", "draws", "response", "dither", "repeat", "ideal", "floors"])
    p.add_argument("part")
    p.add_argument("--amax", type=float, required=True)
    p.add_argument("--seeds", type=int, default=10, help="seeds: transfer mean output, loop final check, ideal floor")
    p.add_argument("--rounds", type=int, default=1, help="transfer: updates")
    p.add_argument("--draws", type=int, default=20, help="draws: refine's seeds 0 to DRAWS - 1; floors: seed sets")
    p.add_argument("--trials", type=int, default=3, help="loop: as precomp refine --trials; repeat: updates")
    p.add_argument("--seed", type=int, default=0, help="loop: as precomp refine --seed; repeat: every run's")
    p.add_argument("--update", choices=["gauss_newton", "stage2", "lti"], default="gauss_newton")
    p.add_argument("--step", type=float, help="[ilc] / [lti] step")
    p.add_argument("--lowpass", type=float, help="[ilc] / [lti] lowpass_hz")
    p.add_argument("--ilc", action="append", default=[], metavar="KEY=VALUE", help="another [ilc] / [lti] key")
    p.add_argument("--solver", choices=["ipopt", "sqp"], help="stage2: [stage2] solver")
    p.add_argument("--aim-band", type=float, help="stage2: [stage2] aim_band_fraction")
    p.add_argument("--smooth", type=float, help="stage2: [stage2] smooth_weight")
    p.add_argument("--max-iter", type=int, help="stage2: [stage2] max_iter (IPOPT)")
    p.add_argument(
        "--secant-gain",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="gauss_newton: the step through the trials' secant gain, smoothed over SIGMA samples",
    )
    p.add_argument("--secant-lambda-um", type=float, default=1.0, help="--secant-gain: its shrinkage to 1, µm")
    p.add_argument(
        "--response-fir",
        type=int,
        metavar="HALF",
        help="gauss_newton: the step through the trials' "
        "measured response to the predicted change, two FIRs of lags -HALF..HALF (moving / resting axis)",
    )
    p.add_argument("--response-lambda", type=float, default=0.1, help="--response-fir: its shrinkage to the identity")
    p.add_argument("--step-schedule", metavar="B1,B2,...", help="gauss_newton: update k's step B_k")
    p.add_argument("--start-memory-s", type=float, default=0.0, help="gauss_newton: memory 0 after axis starts, s")
    p.add_argument("--start-step", type=float, help="gauss_newton: the step share after axis starts inside the contour")
    p.add_argument("--tangential-weight", type=float, help="gauss_newton: the weight of the error along the path")
    p.add_argument(
        "--influence-s", type=float, help="refine.toml [trials] influence_s, s: where a rejected step is halved"
    )
    p.add_argument("--approach-m", type=float, help="refine.toml [approach] distance_m (0: every run from rest)")
    p.add_argument("--models", help="the models' folder (default: the shipped models)")
    p.add_argument("--machine", help="a machine preset or file (default: the models' machine)")
    p.add_argument("--compare-machine", metavar="FILE", help="dither: a second machine file, run the same way")
    p.add_argument("--cache", default="/tmp/precomp_ilc_study", help="folder of the cached first tries")
    args = p.parse_args(argv)
    s = _setup(args)
    studies = {
        "transfer": transfer,
        "loop": loop,
        "draws": draws,
        "response": response,
        "dither": dither,
        "repeat": repeat,
        "ideal": ideal,
        "floors": floors,
    }
    body = studies[args.what](args, s)
    print(json.dumps({**_header(args, s), **body}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
