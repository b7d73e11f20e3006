"""The optimizer's glue: part → (per contour) stage 1 → stage 2 → a reference that passes the machine's limits.

``optimize_part`` is the one call behind ``precomp optimize``: for each contour of the part it
fixes the time law on the LTI model (stage 1), resamples the contour at 400 Hz along it, refines
the reference through the per-axis ANNs (stage 2), and checks the result against the machine's
limits. With ``run=True`` it also executes the optimized reference and the same-time baseline on
the machine and measures both (eq. 11). Nothing that violates the machine's limits is returned as
a usable reference: stage 2's answer is used when it passes, else stage 1's input resampled at
400 Hz when that passes, else the contour is an error.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from precomp.errors import PrecompError
from precomp.geometry import Contour, Part, load_part
from precomp.metrics import ContourMetrics, l1_l2_linf
from precomp.trajectory import Trajectory, assert_within_limits, baseline, check_limits

Progress = Callable[[str], None]


@dataclass
class ContourResult:
    """One contour's optimized reference with its predicted (and, if run, measured) metrics.

    ``best_found`` is True when the result is not a full success (stage 1 or 2 did not meet the
    tolerance, or stage 2 fell back to stage 1's input): it is the best trajectory found and is
    flagged as such in files and JSON. ``improvement_pct`` compares measured with the same-time
    baseline: 100 · (baseline − optimized) / baseline per norm.
    """

    contour: str
    reference: Trajectory
    predicted: ContourMetrics
    solve_s: dict[str, float]
    best_found: bool = False
    message: str = ""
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
        pairs = {
            "l1": (self.measured.l1_m, self.baseline.l1_m),
            "l2": (self.measured.l2_m, self.baseline.l2_m),
            "linf": (self.measured.linf_m, self.baseline.linf_m),
        }
        return {k: 100.0 * (b - m) / b for k, (m, b) in pairs.items()}

    def to_json(self) -> dict[str, Any]:
        """The issue's JSON shape for one contour (µm, s, %)."""

        def um(m: ContourMetrics | None) -> dict[str, float] | None:
            if m is None:
                return None
            d = m.to_um_dict()
            return {k: d[k] for k in ("l1_um", "l2_um", "linf_um")}

        return {
            "contour": self.contour,
            "time_s": self.time_s,
            "predicted": um(self.predicted),
            "measured": um(self.measured),
            "baseline": um(self.baseline),
            "improvement_pct": self.improvement_pct,
            "best_found": self.best_found,
            "message": self.message,
        }


@dataclass
class OptimizeResult:
    """All contours of a part; ``success`` when every contour is a full success."""

    part: str
    contours: list[ContourResult]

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
            "success": self.success,
        }


# --------------------------------------------------------------------------- models


def load_models(models_dir: str | Path | None, machine: Any) -> Any:
    """The LTI model and per-axis ANNs of ``models_dir`` (default: the shipped models), checked against ``machine``."""
    from precomp.ident.io import default_models_dir
    from precomp.ident.validate import Models

    folder = Path(models_dir) if models_dir is not None else default_models_dir()
    if not (folder / "metadata.json").is_file():
        raise PrecompError(f"{folder}: no models here (expected lti.json, ann_x.pt, ann_y.pt, metadata.json)")
    models = Models(folder, machine)
    if models.lti is None:
        raise PrecompError(f"{folder}: no lti.json (stage 1 needs the LTI model)")
    return models


# --------------------------------------------------------------------------- one contour


def _stage2_inputs(contour: Contour, s1: Any, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Target Ξ̄ (M, 2), initial guess r⁰ (M, 2) and tangent angles (M,) at ``rate_hz`` along stage 1's law."""
    from precomp.optimize.timelaw import resample

    t, s = resample(s1, contour, rate_hz)
    target = contour.at(np.minimum(s, contour.length))
    r0 = np.column_stack([np.interp(t, s1.t, s1.r[:, a]) for a in range(2)])
    alpha = contour.tangent_angle(np.minimum(s, contour.length))
    return target, r0, alpha


def baseline_if_predicted_better(
    contour: Contour, ref: Trajectory, predicted: ContourMetrics, anns: Sequence[Any], limits: Any
) -> tuple[Trajectory, ContourMetrics] | None:
    """The same-time baseline and its predicted metrics, if the ANNs predict it a lower L2 than ``ref``'s.

    Slow time laws (low a_max) leave the plain constant-speed reference within a few µm, below what the
    models' error lets the optimization reach (letter r at a_max 0.1, 5.8 s: predicted L2 3.5 µm for the
    baseline against 8.9 µm optimized; measured 3.6 and 9.6 µm). precomp then returns the baseline rather than
    a reference it predicts to be worse. Only a baseline within the machine's ``limits`` is considered.
    """
    from precomp.optimize.stage2 import predict

    plain = baseline(contour, (len(ref.r) - 1) / ref.rate_hz, ref.rate_hz)
    if len(plain.r) != len(ref.r) or check_limits(plain, limits):
        return None
    gamma = predict(anns, plain.r)
    metrics = l1_l2_linf(Trajectory(gamma, rate_hz=ref.rate_hz), contour)
    if metrics.l2_m >= predicted.l2_m:
        return None
    meta = {**ref.meta, "method": "precomp optimize: the same-time baseline (predicted better)"}
    return Trajectory(plain.r, rate_hz=ref.rate_hz, meta=meta), metrics


def optimize_contour(
    contour: Contour,
    models: Any,
    limits: Any,
    a_max: float,
    v_max: float,
    tol_m: float,
    rate_hz: float = 400.0,
    progress: Progress | None = None,
) -> ContourResult:
    """Stage 1 then stage 2 for one contour; the returned reference passes ``limits`` (else PrecompError)."""
    from precomp.optimize.stage1 import Stage1Error, solve_stage1
    from precomp.optimize.stage2 import predict, solve_stage2

    notes: list[str] = []
    t0 = time.perf_counter()
    try:
        s1 = solve_stage1(models.lti, contour, a_max, v_max, tol_m, limits, progress=progress)
    except Stage1Error as exc:
        if exc.result is None:
            raise
        s1 = exc.result
        notes.append(f"stage 1: {exc}")
    t1 = time.perf_counter()
    target, r0, alpha = _stage2_inputs(contour, s1, rate_hz)
    anns = tuple(models.ann[a] for a in models.axes)

    def on_iter(iterations: int, done: int, total: int) -> None:
        if progress is not None:
            progress(f"stage 2: iteration {iterations}, window {min(done + 1, total)}/{total}")

    s2 = solve_stage2(anns, target, r0, alpha, tol_m, a_max, v_max, limits, rate_hz, progress=on_iter, contours=contour)
    t2 = time.perf_counter()
    ref = Trajectory(s2.r, rate_hz=rate_hz, meta={"method": "precomp optimize", "contour": contour.name})
    remarks: list[str] = []
    if not s2.success:
        notes.append(f"stage 2: {s2.message}")
        ref = Trajectory(r0, rate_hz=rate_hz, meta={"method": "precomp optimize (stage 1 only)"})
    elif not s2.improved:  # stage 1's reference, within the limits: say so, it is not an error
        remarks.append(f"stage 2: {s2.message}")
    violations = check_limits(ref, limits)
    if violations:
        raise PrecompError(f"{contour.name}: no trajectory within the machine's limits ({violations[0].describe()})")
    gamma = s2.gamma if s2.success else predict(anns, ref.r)
    predicted = l1_l2_linf(Trajectory(gamma, rate_hz=rate_hz), contour)
    plain = baseline_if_predicted_better(contour, ref, predicted, anns, limits)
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
    ref = ref.with_meta(best_found=best_found, tol_m=tol_m, a_max_m_s2=a_max, v_max_m_s=v_max, message=message)
    return ContourResult(
        contour=contour.name,
        reference=ref,
        predicted=predicted,
        solve_s={"stage1": t1 - t0, "stage2": t2 - t1},
        best_found=best_found,
        message=message,
    )


# --------------------------------------------------------------------------- a part


def optimize_part(
    part: str | Path | Part,
    a_max: float,
    v_max: float | None = None,
    tol_m: float = 20e-6,
    models_dir: str | Path | None = None,
    machine: Any = None,
    run: bool = False,
    seed: int = 0,
    contours: Sequence[int] | None = None,
    origin_m: tuple[float, float] | None = None,
    rate_hz: float = 400.0,
    progress: Progress | None = None,
) -> OptimizeResult:
    """Optimize every contour (or ``contours``) of ``part`` for ``a_max`` (m/s²), ``v_max`` (m/s), tolerance μ (m).

    ``machine`` defaults to the embedded simulated stage; the models (default: shipped) must have been
    made for it. With ``run``, the optimized reference and the baseline of the same duration are run on
    the machine with ``seed`` and measured.
    """
    from precomp.machine import load_machine

    machine = machine if machine is not None else load_machine()
    limits = machine.limits
    if not (a_max > 0 and np.all(a_max <= limits.acceleration_m_s2)):
        raise PrecompError(f"--amax must be in (0, {limits.acceleration_m_s2.min():g}] m/s², got {a_max}")
    v_max = float(limits.velocity_m_s.min()) if v_max is None else float(v_max)
    if not (0 < v_max <= limits.velocity_m_s.min()):
        raise PrecompError(f"--vmax must be in (0, {limits.velocity_m_s.min():g}] m/s, got {v_max}")
    if not tol_m > 0:
        raise PrecompError(f"--tol-um must be positive, got {tol_m * 1e6:g}")
    part = part if isinstance(part, Part) else load_part(part, origin_m=origin_m, limits=limits)
    models = load_models(models_dir, machine)
    chosen = range(len(part.contours)) if contours is None else contours
    results = []
    for k in chosen:
        if not 0 <= k < len(part.contours):
            raise PrecompError(f"{part.name}: no contour {k} (it has {len(part.contours)})")
        contour = part.contours[k]
        result = optimize_contour(contour, models, limits, a_max, v_max, tol_m, rate_hz, progress)
        if run:
            _run_and_measure(result, contour, machine, seed, progress)
        results.append(result)
    return OptimizeResult(part=part.name, contours=results)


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


# --------------------------------------------------------------------------- files


def output_paths(path: str | Path, n_contours: int) -> list[Path]:
    """One file per contour: ``path`` itself for one contour, else ``stem_c<k>.suffix``."""
    p = Path(path)
    if n_contours == 1:
        return [p]
    return [p.with_name(f"{p.stem}_c{k}{p.suffix}") for k in range(n_contours)]


def write_result(result: OptimizeResult, path: str | Path, part: Part | None = None) -> list[Path]:
    """Write each contour's reference as CSV, NPZ (with metadata incl. ``best_found``) or MCAP (a run log if run)."""
    from precomp import trajectory

    suffix = Path(path).suffix.lower()
    if suffix not in (".csv", ".npz", ".mcap"):
        raise PrecompError(f"{path}: unknown output format {suffix!r} (use .csv, .npz or .mcap)")
    written = []
    for contour_result, out in zip(result.contours, output_paths(path, len(result.contours)), strict=True):
        if suffix == ".mcap":
            from dataclasses import replace

            from precomp.logs import write_run

            run = contour_result.runs.get("optimized")
            if run is None:
                raise PrecompError(f"{path}: an MCAP output is a run log; add --run, or write .csv or .npz")
            source = (Path(part.source).name, part.svg_bytes) if part is not None and part.svg_bytes else run.source
            write_run(replace(run, meta={**run.meta, "optimize": contour_result.to_json()}, source=source), out)
        else:
            trajectory.save(contour_result.reference, out)
        written.append(out)
    return written
