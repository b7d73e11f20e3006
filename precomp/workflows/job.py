"""A whole part as one program: every contour optimized as ``precomp optimize`` does, joined by travel moves.

:func:`optimize_job` is the call behind ``precomp optimize``: it orders the part's contours
(:func:`precomp.job.order_contours`), optimizes each on its own (:func:`precomp.optimize.pipeline.optimize_contour`,
unchanged), and assembles the program (:func:`precomp.job.assemble`: jerk-limited travel moves at the job's
a_max / v_max, a dwell at rest before each further contour, a tool flag). Predicted metrics come from each
contour's result; the job's are their sample-weighted combination (:func:`precomp.job.combine_metrics`).

With ``run`` the whole program runs once on the machine, its output is split by segments and each contour's part
is measured against its contour; the baseline job (each contour's same-time constant-speed baseline, joined by
moves and dwells planned the same way) runs the same way, and the improvement is computed per contour and for the
job. :func:`write_job` writes the program (``.csv``, ``.pvt.csv``, ``.npz``: :mod:`precomp.export`) or the run
log of the whole program (``.mcap``, with the part's SVG attached and the segments in the run's meta).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from precomp.errors import PrecompError
from precomp.export import program_format, write_program
from precomp.geometry import Part
from precomp.ident.bundle import ModelBundle
from precomp.job import JobSettings, Program, assemble, assert_program_within_limits, combine_metrics, job_config
from precomp.job import order_contours as _order
from precomp.logs import Run, write_run
from precomp.metrics import ContourMetrics, l1_l2_linf
from precomp.optimize.pipeline import OptimizeResult, optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import OptimizerSettings
from precomp.trajectory import baseline

Progress = Callable[[str], None]


@dataclass
class JobResult:
    """A part's program with per-contour results (``optimized.contours``, in the order traced) and the job's metrics.

    ``predicted`` / ``measured`` / ``baseline``: eq. (11) over every contour sample of the job (m); measured and
    baseline only with ``run``, from one run of the whole program and one of the baseline job (``runs``).
    """

    part: str
    optimized: OptimizeResult
    program: Program
    order: str
    predicted: ContourMetrics
    measured: ContourMetrics | None = None
    baseline: ContourMetrics | None = None
    baseline_program: Program | None = None
    runs: dict[str, Run] = field(default_factory=dict)
    run_s: float = 0.0  # wall time of running the program and the baseline job (``run``), s

    @property
    def contours(self) -> list:
        """The contours' results in the order traced."""
        return self.optimized.contours

    @property
    def success(self) -> bool:
        """True when no contour is only a best-found trajectory."""
        return self.optimized.success

    @property
    def tol_m(self) -> float:
        """The contour tolerance μ, m."""
        return self.optimized.tol_m

    @property
    def time_s(self) -> float:
        """The whole program's duration, s."""
        return self.program.time_s

    @property
    def improvement_pct(self) -> dict[str, float] | None:
        """% improvement of the job's measured norms over the baseline job's (None without ``run``)."""
        if self.measured is None or self.baseline is None:
            return None
        return self.measured.improvement_pct(self.baseline)

    def job_json(self) -> dict[str, Any]:
        """``{"time_s", "contours", "order", "predicted", "measured", "baseline", "improvement_pct", "moves_s",
        "dwell_s"}`` (µm, s, %); ``contours`` lists the part's contour indices in the order traced."""
        return {
            "time_s": self.time_s,
            "contours": self.program.contours,
            "order": self.order,
            "predicted": _um(self.predicted),
            "measured": _um(self.measured),
            "baseline": _um(self.baseline),
            "improvement_pct": self.improvement_pct,
            "moves_s": self.program.moves_s,
            "dwell_s": self.program.trajectory.meta.get("dwell_s"),
        }

    def to_json(self) -> dict[str, Any]:
        """``precomp optimize --json``: the per-contour report (``"contours"``, ``"solve_s"``, …) and ``"job"``."""
        return {**self.optimized.to_json(), "job": self.job_json()}


def _um(m: ContourMetrics | None) -> dict[str, float] | None:
    return None if m is None else m.norms_um()


# --------------------------------------------------------------------------- the job


def optimize_job(
    part: Part,
    machine: Any,
    a_max: float,
    v_max: float | None = None,
    tol_m: float | None = None,
    models: ModelBundle | None = None,
    order: str = "svg",
    run: bool = False,
    seed: int = 0,
    contours: Sequence[int] | None = None,
    settings: OptimizerSettings | None = None,
    progress: Progress | None = None,
    lower_bound: bool = False,
    job_settings: JobSettings | None = None,
) -> JobResult:
    """Optimize every contour (or ``contours``) of ``part`` for ``a_max`` (m/s²), ``v_max`` (m/s, default the
    machine's) and tolerance μ (m, default ``optimize.toml``'s), in ``order`` (``"svg"`` or ``"nearest"``), and
    join them into one program within the machine's limits.

    Travel moves run at a_max / v_max per axis (the output's limits hold for the whole job) with the machine's jerk
    limit where it has one (``machine.jerk_m_s3``), else a_max / ``jerk_time_s`` of ``job.toml``. With ``run``,
    the program and the baseline job are run on the machine with ``seed`` and measured.
    """
    cfg = job_settings if job_settings is not None else job_config()
    models = models if models is not None else ModelBundle.load(None, machine)
    chosen = _order(part, order, among=contours)
    problems = [
        ContourProblem.create(part.contours[k], machine.limits, a_max, v_max, tol_m, models.rate_hz) for k in chosen
    ]
    results = []
    for problem in problems:
        results.append(optimize_contour(problem, models, settings, progress, lower_bound))
    first = problems[0]
    program = _assemble(
        [r.reference for r in results], machine, first, chosen, cfg, check=True, meta=_program_meta(part, results)
    )
    predicted = combine_metrics([r.predicted for r in results], [r.reference.n for r in results], program.time_s)
    optimized = OptimizeResult(part=part.name, contours=results, tol_m=first.tol_m)
    job = JobResult(part=part.name, optimized=optimized, program=program, order=order, predicted=predicted)
    if run:
        run_job(job, [p.contour for p in problems], machine, first, cfg, seed, progress)
    return job


def _assemble(
    references: list,
    machine: Any,
    problem: ContourProblem,
    chosen: Sequence[int],
    cfg: JobSettings,
    check: bool,
    meta: dict[str, Any] | None = None,
) -> Program:
    """The program of ``references`` with moves at the problem's a_max / v_max and the machine's jerk (if any)."""
    program = assemble(
        references,
        machine.limits,
        problem.v_max_m_s,
        problem.a_max_m_s2,
        j_max_m_s3=getattr(machine, "jerk_m_s3", None),
        rate_hz=problem.rate_hz,
        contours=chosen,
        settings=cfg,
        check=check,
    )
    if not meta:
        return program
    traj = program.trajectory.with_meta(**meta)
    return Program(traj, program.tool, program.segments)


def _program_meta(part: Part, results: list) -> dict[str, Any]:
    """What a program file records: the part, flags, limits and each contour's reference meta."""
    first = results[0].reference.meta
    return {
        "part": part.name,
        "best_found": any(r.best_found for r in results),
        "tol_m": results[0].tol_m,
        "a_max_m_s2": first.get("a_max_m_s2"),
        "v_max_m_s": first.get("v_max_m_s"),
        "contour_meta": [r.reference.meta for r in results],
    }


def run_job(
    job: JobResult,
    contours: Sequence[Any],
    machine: Any,
    problem: ContourProblem,
    cfg: JobSettings,
    seed: int = 0,
    progress: Progress | None = None,
) -> None:
    """Run the program and the baseline job on ``machine``; store per-contour and job metrics in ``job``.

    ``contours``: the contours traced, in program order. The baseline job joins each contour's same-time baseline
    with moves and dwells planned like the program's; it is not limit-checked (a constant-speed baseline starts at
    speed), the machine's setpoint limiter shapes it as it does a stand-alone baseline.
    """
    if not getattr(machine, "can_run", True):
        raise PrecompError(f"{machine.name}: precomp cannot run references on this machine", option="run")
    assert_program_within_limits(job.program, machine.limits)
    if progress is not None:
        progress(f"{job.part}: running the program ({job.time_s:.2f} s) and the baseline job")
    rate = job.program.rate_hz
    plain = [baseline(c, r.time_s, rate) for c, r in zip(contours, job.contours, strict=True)]
    base_program = _assemble(plain, machine, problem, job.program.contours, cfg, check=False)
    t0 = time.perf_counter()
    opt = machine.run(job.program.trajectory, seed=seed)
    base = machine.run(base_program.trajectory, seed=seed)
    job.run_s = time.perf_counter() - t0
    measured, baselines = [], []
    for contour, result, seg, bseg in zip(
        contours, job.contours, job.program.contour_segments, base_program.contour_segments, strict=True
    ):
        o, b = split_run(opt, job.program, seg), split_run(base, base_program, bseg)
        result.measured = l1_l2_linf(o.output, contour)
        result.baseline = l1_l2_linf(b.output, contour)
        result.runs = {"optimized": o, "baseline": b}
        measured.append(result.measured)
        baselines.append(result.baseline)
    job.measured = combine_metrics(measured, [s.n for s in job.program.contour_segments], job.time_s)
    job.baseline = combine_metrics(baselines, [s.n for s in base_program.contour_segments], base_program.time_s)
    job.baseline_program = base_program
    job.runs = {"optimized": opt, "baseline": base}


def split_run(run: Run, program: Program, segment: Any) -> Run:
    """The part of ``run`` (of ``program``) during ``segment``, as a run of its own on the segment's grid."""
    a, b = segment.start, segment.stop
    return Run(program.piece(segment), run.measured[a:b], run.limiter[a:b], dict(run.meta))


# --------------------------------------------------------------------------- files


def write_job(job: JobResult, path: str | Path, machine: Any, part: Part | None = None) -> Path:
    """Write the program (``.csv``, ``.pvt.csv``, ``.npz``) or the run log of the whole program (``.mcap``: needs a
    run; the part's SVG attached, the segments and the report in the run's meta), checked against the machine's
    limits first; returns the path."""
    path = Path(path)
    if path.name.lower().endswith(".mcap"):
        run = job.runs.get("optimized")
        if run is None:
            raise PrecompError(
                f"{path}: an MCAP output is a run log of a run; run it, or write .csv or .npz", option="run"
            )
        assert_program_within_limits(job.program, machine.limits)
        source = run.source
        if part is not None and part.svg_bytes:
            source = (Path(part.source).name if part.source else f"{part.name}.svg", part.svg_bytes)
        meta = {
            **run.meta,
            "optimize": job.to_json(),
            "segments": [s.to_json() for s in job.program.segments],
        }
        return write_run(replace(run, meta=meta, source=source), path)
    program_format(path)
    return write_program(job.program, path, machine.limits)
