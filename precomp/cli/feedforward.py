"""``precomp feedforward design|compare``: the robust inversion-based feedforward (thin shells over the API)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    p = sub.add_parser("feedforward", help="robust inversion-based feedforward for the feed-drive axis")
    fsub = p.add_subparsers(dest="ff_command", metavar="STEP")
    d = fsub.add_parser("design", help="structured mu-synthesis of the feedforward gains (writes a JSON design)")
    d.add_argument("--omega0-rad-s", type=float, default=472.8, help="velocity-loop PT2 omega_0 (rad/s)")
    d.add_argument("--damping", type=float, default=0.28, help="velocity-loop PT2 damping D_0")
    d.add_argument("--kpos-per-s", type=float, default=62.83, help="P position gain (1/s)")
    d.add_argument("--out", default="models/feedforward_design.json", help="design file (reused if it matches)")
    d.set_defaults(func=_design)
    c = fsub.add_parser("compare", help="baseline / exact / robust feedforward on the S-curve (no GP part)")
    c.add_argument("--design", default="models/feedforward_design.json", help="design file from 'design'")
    c.add_argument("--seed", type=int, default=0)
    c.set_defaults(func=_compare)


def _design(args: argparse.Namespace) -> int:
    from precomp.cli._common import print_json
    from precomp.feedforward import pipeline, robust

    loop = robust.FeedDriveLoop(args.omega0_rad_s, args.damping, args.kpos_per_s)
    result = pipeline.design(loop, args.out, progress=True)
    print_json({"design": args.out, "mu_peak": result.mu_peak, **result.to_dict()["fc_hz"]})
    return 0


def _compare(args: argparse.Namespace) -> int:
    from precomp.cli._common import print_json
    from precomp.feedforward import pipeline, robust
    from precomp.machine.feed_drive import FeedDrive

    result = robust.Design.load(args.design)
    print_json(pipeline.compare_scurve(FeedDrive(), result, seed=args.seed))
    return 0
