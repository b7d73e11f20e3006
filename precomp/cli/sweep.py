"""``precomp sweep``: the precision/time trade-off over parts and a_max values (:func:`precomp.workflows.sweep.sweep`).

``--cell-fn MODULE:FUNCTION`` (hidden from ``--help``) replaces the optimizer by another cell function; it exists
for tests (a fast stand-in) and experiments, see :mod:`precomp.workflows.sweep` for what a cell function returns.
"""

from __future__ import annotations

import argparse

from precomp.cli import _common as check
from precomp.cli._common import print_json, resolve_part
from precomp.errors import PrecompError
from precomp.ident.io import check_models_machine
from precomp.workflows.sweep import parse_amax, parse_factors, plot_sweep, sweep, sweep_config


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's commands to the ``precomp`` parser."""
    p = sub.add_parser(
        "sweep",
        help="optimize parts over a range of a_max and compare with baselines (Fig. 11, Table 3)",
        description=(
            "For every contour of every part and every a_max: optimize, run the optimized reference and the "
            "constant-speed baseline of the same time on the machine, and the baseline at slower times "
            "(baseline factors). Finished cells are kept in DIR/cells/ and skipped when the sweep runs again; "
            "the tables DIR/results.csv (one row per cell) and DIR/baselines.csv (one row per baseline run) are "
            "rewritten from them. Defaults: precomp/sweep.toml."
        ),
    )
    p.add_argument("parts", nargs="+", metavar="PART", help="SVG file or bundled part name (e.g. letter_r)")
    p.add_argument(
        "--amax",
        default=None,
        metavar="A:B:N|A,B,...",
        help="acceleration limits in m/s²: N values from A to B inclusive, or a comma list (default: sweep.toml)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="K", help="local worker processes (default 2)")
    where.add_argument(
        "--scheduler", default=None, metavar="ADDRESS", help="run the cells on this Dask distributed scheduler"
    )
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="sweep directory (created; reused to resume)")
    p.add_argument("--plot", action="store_true", help="draw the trade-off plot (Fig. 11) to DIR/tradeoff.png")
    p.add_argument("--tol-um", type=float, default=None, metavar="MU", help="contour tolerance in µm (default 20)")
    p.add_argument("--models", default=None, metavar="DIR", help="model directory (default: the shipped models)")
    p.add_argument("--seed", type=int, default=None, metavar="N", help="seed of every cell (default 0)")
    check.add_machine_option(p, "sweep.toml [sweep] preset")
    p.add_argument(
        "--baseline-factors",
        default=None,
        metavar="F,F,...",
        help="slow baselines in these multiples of the optimized time, each > 1; 'none' for none (default: sweep.toml)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--cell-fn", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the sweep, print a summary; exit 1 if any cell failed."""
    from pathlib import Path

    check.workers(args.workers)
    check.positive(args.tol_um, "--tol-um", "µm")
    check.seed(args.seed)
    check.output_dir(args.out, "-o")
    if args.models is not None and not Path(args.models).is_dir():
        raise PrecompError(f"--models: {args.models}: no such model folder")
    check_models_machine(args.models, args.machine or sweep_config().sweep.preset)  # before any cell runs
    amax = parse_amax(args.amax if args.amax is not None else sweep_config().sweep.amax)
    factors = parse_factors(args.baseline_factors) if args.baseline_factors is not None else None
    parts = [resolve_part(name) for name in args.parts]
    result = sweep(
        parts,
        amax,
        Path(args.out),
        workers=args.workers,
        scheduler=args.scheduler,
        cell_fn=args.cell_fn,
        progress=not args.no_progress,
        seed=args.seed,
        tol_m=None if args.tol_um is None else args.tol_um * 1e-6,
        models_dir=args.models,
        preset=args.machine,
        baseline_factors=factors,
    )
    plot = plot_sweep(result) if args.plot and result.rows else None
    if args.json:
        print_json(
            {
                "out_dir": str(result.out_dir),
                "results_csv": str(result.results_csv),
                "baselines_csv": str(result.baselines_csv),
                "plot": None if plot is None else str(plot),
                "cells": len(result.executed) + len(result.skipped) + len(result.failed),
                "executed": result.executed,
                "skipped": result.skipped,
                "failed": result.failed,
            }
        )
    else:
        print(
            f"sweep: {len(result.executed)} cell(s) run, {len(result.skipped)} kept from before, "
            f"{len(result.failed)} failed -> {result.results_csv}, {result.baselines_csv}"
            + (f", {plot}" if plot else "")
        )
        for key, msg in result.failed.items():
            print(f"  failed: {key}: {msg}")
    return 1 if result.failed else 0
