"""The optimizer's glue: part → (per contour) stage 1 → stage 2 → a reference that passes the machine's limits.

``optimize_part`` is the one call behind ``precomp optimize``: for each contour of the part it poses a
:class:`~precomp.optimize.problem.ContourProblem` (validated once), fixes the time law on the LTI model
(stage 1), resamples the contour at the models' reference rate along it, refines the reference through the
per-axis ANNs (stage 2), and checks the result against the machine's limits. With ``run=True`` it also
executes the optimized reference and the same-time baseline on the machine and measures both (eq. 11).
Nothing that violates the machine's limits is returned as a usable reference: stage 2's answer is used when
it passes, else stage 1's input resampled at the reference rate when that passes, else the contour is an error.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from precomp.errors import PrecompError
from precomp.geometry import Contour, Part
from precomp.ident.bundle import ModelBundle
from precomp.metrics import ContourMetrics, l1_l2_linf
from precomp.optimize.beside import Stage2Beside
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import OptimizerSettings, default_settings
from precomp.optimize.stage1 import Stage1Error, solve_stage1
from precomp.optimize.stage2 import Stage2Start, predict, solve_stage2
from precomp.trajectory import Trajectory, assert_within_limits, baseline, check_limits

Progress = Callable[[str], None]


@dataclass
class ContourResult:
    """One contour's optimized reference with its predicted (and, if run, measured) metrics.

    ``phases``: where the time went (stage 1's build and IPOPT solve, s, and iterations; stage 2's seconds,
    iterations and windows). ``best_found`` is True when the result is not a full success (stage 1 or 2 did not
    meet the tolerance, or stage 2 fell back to stage 1's input): it is the best trajectory found and is
    flagged as such in files and JSON. ``improvement_pct`` compares measured with the same-time
    baseline: 100 · (baseline − optimized) / baseline per norm.
    """

    contour: str
    reference: Trajectory
    predicted: ContourMetrics
    solve_s: dict[str, float]
    tol_m: float
    best_found: bool = False
    message: str = ""
    lower_bound_m2: float = math.nan
    phases: dict[str, float] = field(default_factory=dict)
    measured: ContourMetrics | None = None
    baseline: ContourMetrics | None = None
    runs: dict[str, Any] = field(default_factory=dict)

    @property
    def time_s(self) -> float:
        """The optimized reference's duration, s."""
        return self.reference.duration_s

    @property
    def improvement_pct(self) -> dict[str, float] | None:
        """% improvement of measured over the same-time baseline in L1, L2, L∞ (None without ``run``)."""
        if self.measured is None or self.baseline is None:
            return None
        return self.measured.improvement_pct(self.baseline)

    def to_json(self) -> dict[str, Any]:
        """The issue's JSON shape for one contour (µm, s, %)."""

        def um(m: ContourMetrics | None) -> dict[str, float] | None:
            return None if m is None else m.norms_um()

        return {
            "contour": self.contour,
            "time_s": self.time_s,
            "predicted": um(self.predicted),
            "measured": um(self.measured),
            "baseline": um(self.baseline),
            "improvement_pct": self.improvement_pct,
            "best_found": self.best_found,
            "message": self.message,
            "phases": self.phases,
            **({} if math.isnan(self.lower_bound_m2) else {"lower_bound_m2": self.lower_bound_m2}),
        }


@dataclass
class OptimizeResult:
    """All contours of a part; ``success`` when every contour is a full success."""

    part: str
    contours: list[ContourResult]
    tol_m: float

    @property
    def success(self) -> bool:
        """True when no contour is only a best-found trajectory."""
        return not any(c.best_found for c in self.contours)

    @property
    def solve_s(self) -> dict[str, float]:
        """Solver seconds per stage, summed over contours."""
        return {k: float(sum(c.solve_s.get(k, 0.0) for c in self.contours)) for k in ("stage1", "stage2")}

    def to_json(self) -> dict[str, Any]:
        """``{"contours": [...], "solve_s": {"stage1", "stage2"}, "success"}``."""
        return {
            "part": self.part,
            "contours": [c.to_json() for c in self.contours],
            "solve_s": self.solve_s,
            "tol_um": self.tol_m * 1e6,
            "success": self.success,
        }


# --------------------------------------------------------------------------- one contour


def baseline_if_predicted_better(
    problem: ContourProblem, ref: Trajectory, predicted: ContourMetrics, anns: Sequence[Any]
) -> tuple[Trajectory, ContourMetrics] | None:
    """The same-time baseline and its predicted metrics, if the ANNs predict it a lower L2 than ``ref``'s.

    Slow time laws (low a_max) leave the plain constant-speed reference within a few µm, below what the
    models' error lets the optimization reach (letter r at a_max 0.1, 5.8 s: predicted L2 3.5 µm for the
    baseline against 8.9 µm optimized; measured 3.6 and 9.6 µm). precomp then returns the baseline rather than
    a reference it predicts to be worse. Only a baseline within the machine's limits is considered.
    """
    plain = baseline(problem.contour, (len(ref.r) - 1) / ref.rate_hz, ref.rate_hz)
    if len(plain.r) != len(ref.r) or check_limits(plain, problem.limits):
        return None
    gamma = predict(anns, plain.r)
    metrics = l1_l2_linf(Trajectory(gamma, rate_hz=ref.rate_hz), problem.contour)
    if metrics.l2_m >= predicted.l2_m:
        return None
    meta = {**ref.meta, "method": "precomp optimize: the same-time baseline (predicted better)"}
    return Trajectory(plain.r, rate_hz=ref.rate_hz, meta=meta), metrics


def _stage1(
    problem: ContourProblem,
    models: ModelBundle,
    settings: OptimizerSettings,
    progress: Progress | None,
    notes: list[str],
    on_commit: Callable[[Any], None] | None,
) -> Any:
    """Stage 1's result; where it failed with a best-found trajectory, that one, and the failure in ``notes``."""
    try:
        return solve_stage1(problem, models.lti, settings, progress=progress, on_commit=on_commit)
    except Stage1Error as exc:
        if exc.result is None:
            raise
        notes.append(f"stage 1: {exc}")
        return exc.result


def optimize_contour(
    problem: ContourProblem,
    models: ModelBundle,
    settings: OptimizerSettings | None = None,
    progress: Progress | None = None,
    lower_bound: bool = False,
) -> ContourResult:
    """Stage 1 then stage 2 for one contour; the returned reference passes the machine's limits (else PrecompError).

    ``lower_bound`` also solves stage 2's output-only QP (a diagnostic, ``ContourResult.lower_bound_m2``).
    """
    settings = settings if settings is not None else default_settings()
    contour, rate_hz, tol_m = problem.contour, problem.rate_hz, problem.tol_m
    notes: list[str] = []
    anns = models.sequence_models
    t0 = time.perf_counter()
    beside = Stage2Beside(problem, anns, settings.stage2) if Stage2Beside.wanted(settings.stage2) else None
    try:
        s1 = _stage1(problem, models, settings, progress, notes, None if beside is None else beside.offer)
    except BaseException:
        if beside is not None:
            beside.cancel()
        raise
    t1 = time.perf_counter()
    ahead = beside.finish() if beside is not None else []
    start = Stage2Start.from_stage1(problem, s1)

    def on_iter(iterations: int, done: int, total: int) -> None:
        if progress is not None:
            progress(f"stage 2: iteration {iterations}, window {min(done + 1, total)}/{total}")

    s2 = solve_stage2(problem, anns, start, settings, progress=on_iter, lower_bound=lower_bound, ahead=ahead)
    t2 = time.perf_counter()
    ref = Trajectory(s2.r, rate_hz=rate_hz, meta={"method": "precomp optimize", "contour": contour.name})
    remarks: list[str] = []
    if not s2.success:
        notes.append(f"stage 2: {s2.message}")
        ref = Trajectory(start.r0, rate_hz=rate_hz, meta={"method": "precomp optimize (stage 1 only)"})
    elif not s2.improved:  # stage 1's reference, within the limits: say so, it is not an error
        remarks.append(f"stage 2: {s2.message}")
    violations = check_limits(ref, problem.limits)
    if violations:
        raise PrecompError(f"{contour.name}: no trajectory within the machine's limits ({violations[0].describe()})")
    gamma = s2.gamma if s2.success else predict(anns, ref.r)
    predicted = l1_l2_linf(Trajectory(gamma, rate_hz=rate_hz), contour)
    plain = baseline_if_predicted_better(problem, ref, predicted, anns)
    if plain is not None:
        remarks.append(
            f"the same-time baseline is predicted better (L2 {plain[1].l2_m * 1e6:.1f} against "
            f"{predicted.l2_m * 1e6:.1f} µm): returned it"
        )
        ref, predicted = plain
    if predicted.linf_m > tol_m * 1.001:  # the tolerance is an exact penalty in stage 2, so it can be missed
        notes.append(f"predicted L∞ {predicted.linf_m * 1e6:.1f} µm exceeds the tolerance {tol_m * 1e6:.1f} µm")
    best_found = bool(notes) or not s1.success
    message = "; ".join(notes + remarks) if notes or remarks else "ok"
    ref = ref.with_meta(
        best_found=best_found,
        tol_m=tol_m,
        a_max_m_s2=problem.a_max_scalar,
        v_max_m_s=problem.v_max_scalar,
        message=message,
    )
    return ContourResult(
        contour=contour.name,
        reference=ref,
        predicted=predicted,
        solve_s={"stage1": t1 - t0, "stage2": t2 - t1},
        phases={
            "stage1_build_s": max(0.0, t1 - t0 - s1.solve_s),  # the initial guess and the NLP's construction
            "stage1_solve_s": s1.solve_s,
            "stage1_iterations": s1.iterations,
            "stage2_s": t2 - t1,
            "stage2_iterations": s2.iterations,
            "stage2_windows": s2.windows,
            "stage2_windows_beside": s2.windows_beside,
        },
        tol_m=tol_m,
        best_found=best_found,
        message=message,
        lower_bound_m2=s2.lower_bound,
    )


# --------------------------------------------------------------------------- a part


def optimize_part(
    part: Part,
    machine: Any,
    a_max: float,
    v_max: float | None = None,
    tol_m: float | None = None,
    models: ModelBundle | None = None,
    run: bool = False,
    seed: int = 0,
    contours: Sequence[int] | None = None,
    settings: OptimizerSettings | None = None,
    progress: Progress | None = None,
    lower_bound: bool = False,
) -> OptimizeResult:
    """Optimize every contour (or ``contours``) of ``part`` on ``machine`` for ``a_max`` (m/s²), ``v_max`` (m/s,
    default the machine's) and tolerance μ (m, default ``optimize.toml``'s).

    ``models`` default to the shipped ones, which must have been made for ``machine``; the reference rate is
    theirs. With ``run``, the optimized reference and the baseline of the same duration are run on the machine
    with ``seed`` and measured.
    """
    models = models if models is not None else ModelBundle.load(None, machine)
    chosen = range(len(part.contours)) if contours is None else contours
    for k in chosen:
        if not 0 <= k < len(part.contours):
            raise PrecompError(f"{part.name}: no contour {k} (it has {len(part.contours)})")
    problems = [
        ContourProblem.create(part.contours[k], machine.limits, a_max, v_max, tol_m, models.rate_hz) for k in chosen
    ]
    results = []
    for problem in problems:
        result = optimize_contour(problem, models, settings, progress, lower_bound)
        if run:
            _run_and_measure(result, problem.contour, machine, seed, progress)
        results.append(result)
    return OptimizeResult(part=part.name, contours=results, tol_m=problems[0].tol_m if problems else math.nan)


def _run_and_measure(
    result: ContourResult, contour: Contour, machine: Any, seed: int, progress: Progress | None
) -> None:
    """Run the optimized reference and the same-time baseline on ``machine``; store their metrics."""
    assert_within_limits(result.reference, machine.limits)
    if progress is not None:
        progress(f"{contour.name}: running the optimized reference and the baseline")
    opt = machine.run(result.reference, seed=seed)
    base_ref = baseline(contour, result.time_s, result.reference.rate_hz)
    base = machine.run(base_ref, seed=seed)
    result.measured = l1_l2_linf(opt.output, contour)
    result.baseline = l1_l2_linf(base.output, contour)
    result.runs = {"optimized": opt, "baseline": base}
