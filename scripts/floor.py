"""The floor of a reference: the contour error that run-to-run variation alone leaves (precomp.workflows.refine.floor).

Usage: python scripts/floor.py PART --amax A [--seeds 10] [--reference FILE.csv|.npz] [--contour K] [--json]

Optimizes the part's contour K with the shipped models (or takes ``--reference``), runs it on the default simulated
machine with ``--seeds`` seeds (refine.toml [floor] first_seed on) and prints L1 / L2 / L∞ of each run's deviation
from the mean run, put back on the contour, averaged over the seeds, in µm.
"""

from __future__ import annotations

import argparse
import json

from precomp.cli._common import resolve_part
from precomp.geometry import load_part
from precomp.ident.bundle import ModelBundle
from precomp.optimize.pipeline import optimize_contour
from precomp.optimize.problem import ContourProblem
from precomp.trajectory import load
from precomp.workflows.refine import floor, floor_seeds


def main(argv: list[str] | None = None) -> int:
    """Parse, optimize (unless given a reference), measure the floor, print."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part")
    p.add_argument("--amax", type=float, required=True)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--reference", help="a reference (.csv or .npz) instead of optimizing")
    p.add_argument("--contour", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    machine, models = ModelBundle.load_with_machine(None, None)
    part = load_part(resolve_part(args.part), limits=machine.limits)
    contour = part.contours[args.contour]
    if args.reference:
        ref = load(args.reference)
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
