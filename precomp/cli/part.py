"""``precomp baseline`` and ``precomp evaluate``: references for a part, and runs judged against it."""

from __future__ import annotations

import argparse
import sys

from precomp.cli import _common as check
from precomp.cli._common import PLOT_SUFFIXES, print_json, resolve_part
from precomp.evaluate import baseline_for_part, evaluate_run
from precomp.machine.presets import DEFAULT_PRESET, load_preset, preset_limits, preset_rate_hz
from precomp.trajectory import save


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    p = sub.add_parser(
        "baseline",
        help="the paper's constant-speed reference for a part",
        description=(
            "Write the paper's non-optimized reference r(t) = Xi(t*S/T) for one contour of a part: constant "
            "progress speed, from rest at the contour's first point, one lap in --time seconds. Checked against "
            "the machine's limits (--machine): leaving the workspace is an error; velocity or acceleration above "
            "the limits gives one warning (the machine's setpoint limiter will act)."
        ),
    )
    p.add_argument("part", metavar="PART.svg", help="SVG part file (or the name of a bundled geometry)")
    p.add_argument("--time", dest="time_s", type=float, required=True, metavar="T_s", help="duration in s")
    p.add_argument("-o", "--output", required=True, metavar="REF.csv|.npz", help="where to write the reference")
    p.add_argument("--rate-hz", type=float, default=None, help="sample rate in Hz (default: the machine's, 400)")
    check.add_machine_option(p, DEFAULT_PRESET)
    check.add_origin_option(p)
    p.add_argument(
        "--contour",
        type=int,
        default=0,
        metavar="K",
        help="which contour of the part, 0-based in the part's order (default: 0, the first outer contour)",
    )
    p.set_defaults(func=cmd_baseline)

    e = sub.add_parser(
        "evaluate",
        help="contour deviation of a run (L1, L2, L-inf in µm)",
        description=(
            "Measure a run's output against a part: for every output sample the exact distance to the nearest "
            "contour (eq. 11 of the paper), then the mean (L1), RMS (L2) and maximum (L-inf), in µm, and the "
            "trajectory time in s. A job's run log (optimize -o job.mcap --run) counts the samples where the tool "
            "was on, not the travel moves."
        ),
    )
    e.add_argument("run", metavar="RUN", help="an MCAP run log, or a CSV t_s,x_m,y_m (or NPZ) of the output")
    e.add_argument("--geometry", required=True, metavar="PART.svg", help="the part the run should have traced")
    e.add_argument("--json", action="store_true", help='print one JSON object {"time_s", "l1_um", "l2_um", "linf_um"}')
    e.add_argument(
        "--plot", metavar="FILE.png", help="draw the part, the trajectories and deviation vs progress (.png|.pdf|.svg)"
    )
    e.add_argument("--tol-um", type=float, metavar="UM", help="tolerance to mark on the plot, in µm")
    check.add_origin_option(e)
    check.add_machine_option(e, f"the machine the run log records, else {DEFAULT_PRESET}")
    e.add_argument(
        "--contour",
        type=int,
        metavar="K",
        help="measure against contour K only (0-based; default: all contours, distance to the nearest)",
    )
    e.set_defaults(func=cmd_evaluate)


def cmd_baseline(args: argparse.Namespace) -> int:
    """Write the baseline reference, warn once on velocity/acceleration limits, print a summary."""
    machine = load_preset(args.machine or DEFAULT_PRESET)  # the file only: its limits and rate, nothing simulated
    rate_hz = preset_rate_hz(machine) if args.rate_hz is None else args.rate_hz
    check.samples(args.time_s, rate_hz)
    check.at_least(args.contour, 0, "--contour")
    check.output_file(args.output, "-o", (".csv", ".npz"), inputs=[args.part])
    limits = preset_limits(machine)
    traj = baseline_for_part(resolve_part(args.part), args.time_s, rate_hz, args.origin, args.contour, limits)
    save(traj, args.output)
    warnings = traj.meta.get("limit_warnings", [])
    if warnings:
        print(f"precomp: warning: {warnings[0]}; the machine's setpoint limiter will act", file=sys.stderr)
    length_m = traj.meta["path_length_m"]
    print(
        f"wrote {args.output}: {traj.n} samples at {traj.rate_hz:g} Hz, {traj.duration_s:.4f} s, "
        f"path length {length_m * 1e3:.2f} mm, mean speed {length_m / args.time_s * 1e3:.1f} mm/s"
    )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Print (or write as JSON) the run's time and L1, L2, L∞ in µm; optionally plot."""
    check.positive(args.tol_um, "--tol-um", "µm")
    check.at_least(args.contour, 0, "--contour")
    check.output_file(args.plot, "--plot", PLOT_SUFFIXES, inputs=[args.run, args.geometry])
    limits = preset_limits(load_preset(args.machine)) if args.machine else None
    ev = evaluate_run(args.run, resolve_part(args.geometry), contour=args.contour, origin_m=args.origin, limits=limits)
    if args.plot:
        from precomp.plots import plot_evaluation

        plot_evaluation(ev, args.plot, tol_um=args.tol_um)
    m = ev.metrics.to_um_dict()
    if args.json:
        print_json(m)
    else:
        print(f"time  {m['time_s']:.4f} s")
        print(f"L1    {m['l1_um']:.3f} µm")
        print(f"L2    {m['l2_um']:.3f} µm")
        print(f"L∞    {m['linf_um']:.3f} µm")
    return 0
