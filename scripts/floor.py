"""The floor of a reference: the contour error that run-to-run variation alone leaves (precomp.workflows.refine.floor).

Usage: python scripts/floor.py PART (--amax A | --reference FILE.csv|.npz | --baseline-s T) [--seeds 10]
       [--machine NAME|FILE.toml] [--contour K] [--json]

Optimizes the part's contour K with the shipped models (or takes ``--reference``, or the constant-speed baseline of
``--baseline-s`` seconds), runs it on the models' simulated machine (or ``--machine``: then a reference or a
baseline must be given, the shipped models being another machine's) with ``--seeds`` seeds (refine.toml [floor]
first_seed on) and prints L1 / L2 / L∞ of each run's deviation from the mean run, put back on the contour, averaged
over the seeds, in µm.
"""

from __future__ import annotations

import argparse
import json

from precomp.cli._common import resolve_part
from precomp.errors import PrecompError
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.machine import load_machine
from precomp.optimize.pipeline import optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.trajectory import baseline, load
from precomp.workflows.refine import floor, floor_seeds


def main(argv: list[str] | None = None) -> int:
    """Parse, optimize (unless given a reference), measure the floor, print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part")
    p.add_argument("--amax", type=float, help="a_max of the optimized reference, m/s² (not with a given reference)")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--reference", help="a reference (.csv or .npz) instead of optimizing")
    p.add_argument("--baseline-s", type=float, help="the constant-speed baseline of this many seconds, s")
    p.add_argument("--machine", help="a bundled machine or a machine file (default: the shipped models')")
    p.add_argument("--contour", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.reference and args.baseline_s is not None:
        p.error("--reference and --baseline-s exclude each other")
    given = args.reference or args.baseline_s is not None
    if args.amax is None and not given:
        p.error("--amax is needed to optimize the part")
    if args.machine and not given:
        p.error("--machine needs --reference or --baseline-s: the shipped models are another machine's")
    try:
        machine, models = (load_machine(args.machine), None) if args.machine else ModelBundle.load_with_machine(None)
        part = load_part(resolve_part(args.part), limits=machine.limits)
    except PrecompError as exc:
        p.exit(2, f"floor.py: error: {exc}\n")
    contour = part.contours[args.contour]
    if args.reference:
        ref = load(args.reference)
    elif args.baseline_s is not None:
        ref = baseline(contour, args.baseline_s)
    else:
        problem = ContourProblem.create(contour, machine.limits, args.amax, None, None, models.rate_hz)
        ref = optimize_contour(problem, models).reference
    fl = floor(machine, ref, contour, floor_seeds(count=args.seeds))
    out = {"part": part.name, "a_max": args.amax, "seeds": args.seeds, "time_s": ref.duration_s,
           "l1_um": fl.l1_m * 1e6, "l2_um": fl.l2_m * 1e6, "linf_um": fl.linf_m * 1e6}  # fmt: skip
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{part.name}: floor L1 {out['l1_um']:.2f}  L2 {out['l2_um']:.2f}  L∞ {out['linf_um']:.2f} µm "
              f"({args.seeds} seeds, {ref.duration_s:.3f} s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
