"""``precomp optimize``: the two-stage reference optimization for a part."""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from pathlib import Path
from typing import Any

from precomp.cli import _common as check
from precomp.cli._common import PLOT_SUFFIXES, print_json, resolve_part
from precomp.errors import PrecompError
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.ident.validate import baseline_errors_um, saved_report
from precomp.job import ORDERS
from precomp.workflows.job import JobResult, optimize_job, write_job


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``optimize`` to the ``precomp`` parser."""
    p = sub.add_parser(
        "optimize",
        help="optimized reference for a part (stage 1 on the LTI model, stage 2 through the ANNs)",
        description=(
            "For each contour of the part: stage 1 fixes a minimum-time law on the LTI model within the tolerance "
            "(eq. 8), stage 2 refines the 400 Hz reference through the per-axis ANNs (eq. 10), aiming within a "
            "share of the tolerance (optimize.toml [stage2] aim_band_fraction). Writes the optimized "
            "reference (never one that breaks the machine's limits) and prints the predicted L1/L2/L-inf and the "
            "time. The contours become one program (--order), joined by jerk-limited travel moves with the tool "
            "off; -o writes the whole program. --run runs it and the baseline job of the same contour times on the "
            "simulated stage and reports each contour and the job."
        ),
    )
    check.add_problem_options(p)
    p.add_argument(
        "-o",
        "--output",
        metavar="OUT.csv|.pvt.csv|.npz|.mcap",
        help="where to write the program (t_s,x_m,y_m,tool; .pvt.csv: position-velocity-time; .mcap: the run)",
    )
    p.add_argument(
        "--order",
        choices=ORDERS,
        default="svg",
        help="order of the contours: the SVG's (default) or nearest neighbour from the first contour",
    )
    p.add_argument("--run", action="store_true", help="run the result and the same-time baseline on the machine")
    p.add_argument("--seed", type=int, default=0, help="seed of the machine's runs (default 0)")
    check.add_origin_option(p)
    p.add_argument("--contour", type=int, action="append", metavar="K", help="optimize only contour K (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results")
    p.add_argument("--plot", metavar="FILE.png", help="draw the paper's Fig. 8 and Fig. 10 for the result")
    p.add_argument(
        "--lower-bound",
        action="store_true",
        help="also solve stage 2's output-only QP, a lower bound of its objective (a diagnostic, in --json)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--verbose", action="store_true", help="also print where the time went (in --json: timing_s)")
    p.set_defaults(func=cmd_optimize)


def cmd_optimize(args: argparse.Namespace) -> int:
    """Optimize, write, print; exit 1 when only a best-found (flagged) trajectory could be made."""
    clock = _Clock()
    source = resolve_part(args.part)
    _check_options(args, source)
    import casadi  # noqa: F401 - imported here to time it: stage 1 needs it (torch comes with the models)

    clock.lap("import_s")
    machine, models = ModelBundle.load_with_machine(args.models, args.machine)
    if args.run and not machine.can_run:
        raise PrecompError(f"--run: {machine.name} is an external machine; write -o FILE.pvt.csv and play it there")
    clock.lap("models_s")
    part = load_part(source, origin_m=args.origin, limits=machine.limits)
    clock.lap("part_s")
    # The libraries' objects live until exit: out of the collector's sight, every full collection of the solve no
    # longer walks them (letter r at a_max 1: 0.48 s of collection after the imports, 0.25 s frozen).
    gc.freeze()
    progress = None if args.quiet else _Progress()
    result = optimize_job(
        part,
        machine,
        a_max=args.amax,
        v_max=args.vmax,
        tol_m=None if args.tol_um is None else args.tol_um * 1e-6,
        models=models,
        run=args.run,
        seed=args.seed,
        contours=args.contour,
        order=args.order,
        progress=progress,
        lower_bound=args.lower_bound,
    )
    if progress is not None:
        progress.close()
    clock.lap("optimize_s")
    clock.laps["optimize_s"] -= result.run_s
    clock.laps["run_s"] = result.run_s
    written = [write_job(result, args.output, machine, part)] if args.output else []
    clock.lap("write_s")
    if args.plot:
        from precomp.plots import plot_optimization  # matplotlib: only when asked

        plot_optimization(result.optimized, part, args.plot, tol_um=result.tol_m * 1e6)
    timing = clock.report(result)
    errors = _model_errors(models.folder, args.amax)
    if args.json:
        print_json({**result.to_json(), "models_error": errors, "timing_s": timing})
    else:
        _print_table(result, written)
        _print_model_errors(errors, models.folder)
        if args.verbose:
            print("time: " + ", ".join(f"{k[:-2]} {v:.2f} s" for k, v in timing.items() if k.endswith("_s")))
    if not result.success:
        print("precomp: warning: only a best-found trajectory (flagged in its metadata) was made", file=sys.stderr)
        return 1
    return 0


def _check_options(args: argparse.Namespace, source: object) -> None:
    """Every option of ``optimize``, before anything is loaded or solved."""
    check.check_problem_options(args)
    check.seed(args.seed)
    for k in args.contour or ():
        check.at_least(k, 0, "--contour")
    if args.output and args.output.lower().endswith(".mcap") and not args.run:
        raise PrecompError(f"-o: {args.output}: an MCAP output is a run log; add --run, or write .csv or .npz")
    check.output_file(args.output, "-o", (".csv", ".npz", ".mcap"), inputs=[source])  # .pvt.csv ends in .csv
    check.output_file(args.plot, "--plot", PLOT_SUFFIXES, inputs=[source, args.output])


class _Clock:
    """Wall-clock seconds per phase of the command, from the process's start (``import_s`` includes Python's own
    start-up and precomp's imports)."""

    def __init__(self) -> None:
        self.laps: dict[str, float] = {}
        self.last = time.perf_counter()
        self.laps["startup_s"] = _process_age_s()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = now - self.last
        self.last = now

    def report(self, result: object) -> dict[str, float]:
        """The phases (s), stage 1 and 2 summed over contours, their iterations, and the total."""
        contours = getattr(result, "contours", [])
        summed = {}
        for key in ("stage1_build_s", "stage1_solve_s", "stage2_s", "stage1_iterations", "stage2_iterations"):
            summed[key] = float(sum(c.phases.get(key, 0.0) for c in contours))
        return {**self.laps, **summed, "total_s": float(sum(self.laps.values()))}


def _process_age_s() -> float:
    """Seconds since this process started (Linux: /proc), 0 where that cannot be read."""
    try:
        start_ticks = float(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0


class _Progress:
    """Status lines on stderr: one overwritten line on a terminal, else at most one line per ``every_s``."""

    def __init__(self, every_s: float = 5.0) -> None:
        self.tty = sys.stderr.isatty()
        self.every_s = every_s
        self.last = -float("inf")
        self.pending = ""

    def __call__(self, message: str) -> None:
        import time

        if self.tty:
            sys.stderr.write("\r\033[K" + message[:150])
            sys.stderr.flush()
            return
        now = time.monotonic()
        self.pending = message
        if now - self.last >= self.every_s or "iteration" not in message:
            sys.stderr.write(message + "\n")
            self.last, self.pending = now, ""

    def close(self) -> None:
        """End the status line."""
        if self.tty:
            sys.stderr.write("\n")


def _print_table(result: JobResult, written: list) -> None:
    """Human-readable summary per contour, then the job's."""
    for c in result.contours:
        p = c.predicted.to_um_dict()
        line = f"{c.contour}: time {c.time_s:.3f} s  predicted L1 {p['l1_um']:.1f}  L2 {p['l2_um']:.1f}"
        print(line + f"  L∞ {p['linf_um']:.1f} µm" + ("  [best found]" if c.best_found else ""))
        if c.measured is not None and c.baseline is not None:
            m, b, imp = c.measured.to_um_dict(), c.baseline.to_um_dict(), c.improvement_pct
            print(f"  measured  L1 {m['l1_um']:.1f}  L2 {m['l2_um']:.1f}  L∞ {m['linf_um']:.1f} µm")
            print(f"  baseline  L1 {b['l1_um']:.1f}  L2 {b['l2_um']:.1f}  L∞ {b['linf_um']:.1f} µm (same time)")
            print(f"  improvement  L1 {imp['l1']:.1f} %  L2 {imp['l2']:.1f} %  L∞ {imp['linf']:.1f} %")
    _print_job(result)
    solve = result.optimized.solve_s
    print(f"solve: stage 1 {solve['stage1']:.1f} s, stage 2 {solve['stage2']:.1f} s")
    for path in written:
        print(f"wrote {path}")


def _model_errors(folder: Path, a_max_m_s2: float) -> dict[str, Any] | None:
    """The ANN's error on the part baselines nearest this a_max, from the report saved beside the models."""
    report = saved_report(folder)
    found = None if report is None else baseline_errors_um(report, a_max_m_s2)
    if found is None:
        return None
    a, stds = found
    return {"a_max_m_s2": a, "ann_std_um": {axis: round(v, 3) for axis, v in stds.items()}}


def _print_model_errors(errors: dict[str, Any] | None, folder: Path) -> None:
    """One line: how far the models erred on the part baselines (what the prediction above cannot show)."""
    if errors is None:
        print(f"models: no error report beside them (precomp validate-models --models {folder} --save)")
        return
    stds = ", ".join(f"{axis} {v:.1f}" for axis, v in errors["ann_std_um"].items())
    print(
        f"models: ANN error on the part baselines at a_max {errors['a_max_m_s2']:g} m/s² {stds} µm std "
        "(validation.json), an error the predicted figures above do not include"
    )


def _print_job(result: JobResult) -> None:
    """The job block: its time, the time between contours and the job's metrics."""
    program = result.program
    order = " ".join(str(k) for k in program.contours)
    print(
        f"job: {len(program.contours)} contour(s) in {result.order} order ({order}), time {result.time_s:.3f} s "
        f"(moves and dwells {program.moves_s:.3f} s)"
    )
    rows = [("predicted", result.predicted), ("measured", result.measured), ("baseline", result.baseline)]
    for label, m in rows:
        if m is not None:
            d = m.to_um_dict()
            print(f"  {label:<9} L1 {d['l1_um']:.1f}  L2 {d['l2_um']:.1f}  L∞ {d['linf_um']:.1f} µm")
    imp = result.improvement_pct
    if imp is not None:
        print(f"  improvement  L1 {imp['l1']:.1f} %  L2 {imp['l2']:.1f} %  L∞ {imp['linf']:.1f} %")
