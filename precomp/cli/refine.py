"""``precomp refine``: refine one contour's optimized reference with trial runs (iterative learning control)."""

from __future__ import annotations

import argparse
import sys

from precomp.cli import _common as check
from precomp.cli._common import PLOT_SUFFIXES, print_json, resolve_part
from precomp.cli.optimize import _Progress
from precomp.errors import PrecompError
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.optimize.ilc import METHODS
from precomp.optimize.problem import ContourProblem
from precomp.trajectory import Limits
from precomp.workflows.refine import (
    FLOOR_RESOLUTION_M,
    RefineResult,
    next_reference,
    refine,
    start_external,
    times_floor,
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``refine`` to the ``precomp`` parser."""
    p = sub.add_parser(
        "refine",
        help="refine a contour's optimized reference with trial runs (iterative learning control)",
        description=(
            "Start from precomp optimize's reference for one contour and, after each trial (a run with a fresh "
            "seed), update it by model-based ILC (--method ann: a Gauss-Newton step through each axis's ANN "
            "towards the target, from the measured residual, refine.toml [ilc] update; or stage 2 solved again with "
            "the ANNs corrected by it) or by lifted norm-optimal ILC on the LTI model (--method lti). "
            "Every run comes to the contour's start by a short travel move along each axis's first move "
            "(refine.toml [approach]). Prints L1/L2/L-inf per trial, each as a multiple of the floor (what run-to-run "
            "variation alone leaves), and of the final reference on a fresh seed. On a machine precomp cannot "
            "drive: --state DIR writes the reference to play (DIR/next.csv); each next call with --trial-log "
            "LOG.mcap (the imported log of that trial) writes the next one."
        ),
    )
    check.add_problem_options(p)
    p.add_argument("--trials", type=int, metavar="K", help="trial runs on the (simulated) machine (1 to 50)")
    p.add_argument("--method", choices=METHODS, default="ann", help="ann: model-based ILC (default); lti: lifted ILC")
    p.add_argument("--seed", type=int, default=0, help="seed of the baseline and trial 1; trial k: seed + k - 1")
    p.add_argument("--contour", type=int, default=0, metavar="K", help="which contour, 0-based (default 0)")
    check.add_origin_option(p)
    p.add_argument("-o", "--output", metavar="FINAL.csv|.npz", help="where to write the final program (approach first)")
    p.add_argument("--json", action="store_true", help="print one JSON object with the results")
    p.add_argument("--plot", metavar="FILE.png", help="draw the error against the trial, with the floor")
    p.add_argument("--state", metavar="DIR", help="external machine: the loop's folder (writes DIR/next.csv)")
    p.add_argument("--trial-log", metavar="LOG.mcap", help="with --state: the imported log of the trial just played")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_refine)


def cmd_refine(args: argparse.Namespace) -> int:
    """Refine, write, print."""
    source = resolve_part(args.part)
    _check_options(args, source)
    machine, models = ModelBundle.load_with_machine(args.models, args.machine)
    if args.state is None and not machine.can_run:
        raise PrecompError(f"--machine: {machine.name} is an external machine; use --state DIR (and --trial-log)")
    part = load_part(source, origin_m=args.origin, limits=machine.limits)
    if args.contour >= len(part.contours):
        raise PrecompError(f"--contour: {part.name} has {len(part.contours)} contour(s), no contour {args.contour}")
    tol_m = None if args.tol_um is None else args.tol_um * 1e-6
    problem = ContourProblem.create(part.contours[args.contour], machine.limits, args.amax, args.vmax, tol_m,
                                    models.rate_hz)  # fmt: skip
    progress = None if args.quiet else _Progress()
    try:
        if args.state is not None:
            return _external(args, problem, machine, models, progress, part.name)
        result = refine(problem, machine, models, args.trials, args.method, args.seed, progress=progress,
                        part=part.name)  # fmt: skip
    finally:
        if progress is not None:
            progress.close()
    if args.output:
        _write_final(result, args.output, machine.limits)
    if args.plot:
        from precomp.plots import plot_refinement  # matplotlib: only when asked

        plot_refinement(result.to_json(), args.plot, title=f"{part.name} ({args.method})")
    if args.json:
        print_json(result.to_json())
    else:
        _print_table(result, args.output)
    return 0


def _write_final(result: RefineResult, path: str, limits: Limits) -> None:
    """The final reference as it was played, its approach first: a program file whose tool flag is on for the
    contour (so that ``precomp evaluate`` of its run measures the contour alone), with the refinement's record."""
    from precomp.export import write_program
    from precomp.job import Program

    played = result.final_program
    meta = {**result.final_reference.meta, "refine": result.details()}
    write_program(Program(played.trajectory.with_meta(**meta), played.tool, played.segments), path, limits)


def _external(args: argparse.Namespace, problem, machine, models, progress, name: str) -> int:  # noqa: ANN001
    """The external form: start the folder, or take a trial's log and write the next reference."""
    if args.trial_log is None:
        path = start_external(args.state, problem, machine, models, args.method, progress=progress, part=name)
        out = {"trial": 1, "next": str(path)}
    else:
        record, path = next_reference(args.state, args.trial_log, problem, machine, models, progress=progress)
        out = {**record, "next": str(path)}
    if args.json:
        print_json(out)
    elif "measured" in out:
        m = out["measured"]
        print(f"trial {out['trial']}: measured L1 {m['l1_um']:.2f}  L2 {m['l2_um']:.2f}  L∞ {m['linf_um']:.2f} µm")
        print(f"wrote {path} (trial {out['trial'] + 1}'s reference)" + (f"; {out['note']}" if out["note"] else ""))
    else:
        print(f"wrote {path} (trial 1's reference, the optimized one): play it, then pass its log with --trial-log")
    return 0


def _check_options(args: argparse.Namespace, source: object) -> None:
    """Every option of ``refine``, before anything is loaded or solved."""
    check.check_problem_options(args)
    check.seed(args.seed)
    check.at_least(args.contour, 0, "--contour")
    if args.state is None:
        if args.trials is None:
            raise PrecompError("--trials: how many trial runs? (or --state DIR for a machine precomp cannot drive)")
        if args.trial_log is not None:
            raise PrecompError("--trial-log: goes with --state DIR (the folder of the external loop)")
        check.at_least(args.trials, 1, "--trials", 50)
        check.output_file(args.output, "-o", (".csv", ".npz"), inputs=[source])
        check.output_file(args.plot, "--plot", PLOT_SUFFIXES, inputs=[source, args.output])
    else:
        check.refine_state(args.state, args.trial_log, [args.trials, args.output, args.plot])


def _print_table(result: RefineResult, written: str | None) -> None:
    """One line per trial and for the final run: L1 / L2 / L∞ in µm, × floor, % over the same-time baseline."""
    f, b = result.floor, result.baseline
    print(
        f"{result.contour} ({result.method}), time {result.final_reference.duration_s:.3f} s, "
        f"μ {result.tol_m * 1e6:g} µm"
    )
    print(f"  floor     L1 {f.l1_m * 1e6:.2f}  L2 {f.l2_m * 1e6:.2f}  L∞ {f.linf_m * 1e6:.2f} µm")
    print(f"  baseline  L1 {b.l1_m * 1e6:.2f}  L2 {b.l2_m * 1e6:.2f}  L∞ {b.linf_m * 1e6:.2f} µm (same time)")
    rows = [(f"trial {t.trial}", t.measured, t.note) for t in result.trials] + [("final", result.final, "")]
    report = result.to_json()
    pct = [t["improvement_pct"] for t in report["trials"]] + [report["final"]["improvement_pct"]]
    for (label, m, note), imp in zip(rows, pct, strict=True):
        x = times_floor(m, f)
        ratios = " / ".join("-" if x[k] is None else f"{x[k]:.2f}" for k in ("l1", "l2", "linf"))
        print(
            f"  {label:<9} L1 {m.l1_m * 1e6:.2f}  L2 {m.l2_m * 1e6:.2f}  L∞ {m.linf_m * 1e6:.2f} µm  "
            f"(× floor {ratios}; "
            f"improvement {imp['l1']:.1f} / {imp['l2']:.1f} / {imp['linf']:.1f} %)" + (f"  [{note}]" if note else "")
        )
    if f.linf_m < FLOOR_RESOLUTION_M:
        print("  (the machine repeats itself exactly: no run-to-run floor to compare with, × floor is '-')")
    if written:
        print(f"wrote {written}")
    for note in result.notes:
        print(f"precomp: note: {note}", file=sys.stderr)
