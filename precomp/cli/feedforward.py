"""``precomp feedforward identify|design|run``: the robust inversion-based feedforward (thin shells over the API)."""

from __future__ import annotations

import argparse
import math

from precomp.cli import _common as check
from precomp.errors import PrecompError
from precomp.machine import Machine, load_machine

DEFAULT_MODEL = "models/feedforward/hybrid.json"
DEFAULT_DESIGN = "models/feedforward/design.json"
FEED_DRIVE = "ball_screw_feed_drive"  # the default machine of these commands: a feed-drive kind


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    p = sub.add_parser("feedforward", help="robust inversion-based feedforward for the feed-drive axis")
    fsub = p.add_subparsers(dest="ff_command", metavar="STEP")
    i = fsub.add_parser("identify", help="sweeps -> LRM -> G_m fit; constant-velocity runs -> GP of Phi_NL")
    check.add_machine_option(i, FEED_DRIVE)
    i.add_argument("--seed", type=int, default=0)
    i.add_argument("--out", default=DEFAULT_MODEL, help="hybrid model file (reused if it matches)")
    i.set_defaults(func=_identify)
    d = fsub.add_parser("design", help="tune the feedforward gains of eq. (17) (writes a JSON design)")
    d.add_argument("--model", default=DEFAULT_MODEL, help="hybrid model from 'identify' (its G_m is the nominal)")
    check.add_machine_option(d, FEED_DRIVE)
    d.add_argument("--out", default=DEFAULT_DESIGN, help="design file (reused if it matches)")
    d.add_argument(
        "--method",
        choices=("mu", "frf"),
        default=None,
        help="mu: the paper's structured mu-synthesis; frf: worst case over the measured FRFs "
        "(default: [design] method of feedforward.toml)",
    )
    d.set_defaults(func=_design)
    r = fsub.add_parser("run", help="baseline / exact / robust feedforward on the S-curve (Table IV)")
    r.add_argument("--model", default=DEFAULT_MODEL, help="hybrid model from 'identify'")
    r.add_argument("--design", default=DEFAULT_DESIGN, help="design file from 'design'")
    check.add_machine_option(r, FEED_DRIVE)
    r.add_argument("--velocity-mm-s", type=float, default=None, help="a constant-velocity run instead (Table III)")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=_run)


def _identify(args: argparse.Namespace) -> int:
    from precomp.cli._common import print_json

    check.seed(args.seed)
    check.output_file(args.out, "--out", (".json",))
    from precomp.feedforward import pipeline

    model = pipeline.identify(_feed_drive(args.machine), args.seed, args.out)
    vl = model.velocity_loop
    print_json({"model": args.out, "omega0_rad_s": vl.omega0, "damping": vl.damping, "n_gp": int(model.gp.X.shape[0])})
    return 0


def _design(args: argparse.Namespace) -> int:
    from precomp.cli._common import print_json

    check.output_file(args.out, "--out", (".json",), inputs=[args.model])
    from precomp.feedforward import pipeline
    from precomp.feedforward.hybrid import HybridModel

    model, machine = HybridModel.load(args.model), _feed_drive(args.machine)
    result = pipeline.design_for_model(model, machine, args.out, method=args.method, progress=True)
    summary = {"design": args.out, "method": result.meta.get("method", "mu"), "mu_peak": result.mu_peak}
    print_json({**summary, "fc_hz": result.to_dict()["fc_hz"]})
    return 0


def _run(args: argparse.Namespace) -> int:
    from precomp.cli._common import print_json

    check.seed(args.seed)
    if args.velocity_mm_s is not None and not math.isfinite(args.velocity_mm_s):
        raise PrecompError(f"--velocity-mm-s: must be a finite number of mm/s, got {args.velocity_mm_s}")
    from precomp.feedforward import pipeline, robust
    from precomp.feedforward.hybrid import HybridModel

    machine, model, result = _feed_drive(args.machine), HybridModel.load(args.model), robust.Design.load(args.design)
    if args.velocity_mm_s is None:
        print_json(pipeline.compare_scurve(machine, model, result, seed=args.seed))
    else:
        v = args.velocity_mm_s * 1e-3
        print_json(pipeline.compare_constant_velocity(machine, model, result, v, seed=args.seed))
    return 0


def _feed_drive(name_or_file: str | None) -> Machine:
    """The feed-drive machine named (default the bundled one); another kind of machine is refused."""
    machine = load_machine(name_or_file or FEED_DRIVE)
    if machine.kind != "feed_drive":
        raise PrecompError(f"--machine: {machine.name} is a {machine.kind} machine; the feedforward needs a feed_drive")
    return machine
