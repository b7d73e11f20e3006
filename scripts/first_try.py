"""The first try across parts and machine seeds: is the tolerance held on every run, and how much is gained?

Usage: python scripts/first_try.py [--parts all|NAME,...|FILE.svg,...] [--amax 1,3] [--seeds 0-5]
       [--models DIR] [--stage2 KEY=VALUE ...] [--results DIR [--results-name first_try.json]] [--json]

Each part (bundled names, ``all`` = every bundled part, or SVG files: parts nobody tuned precomp on) is optimized
once per a_max with the shipped models (``precomp optimize``'s job: every contour, svg order), then the program and
its same-time baseline job are run on the default simulated machine with each seed (a real machine varies from
run to run; the reference is not re-optimized). Per part and a_max it prints the measured L∞ of the worst seed
against the tolerance μ, and the mean improvement in L1 / L2 / L∞ over the same-time baseline (each seed's
optimized run against the baseline run with the same seed). Issue 20's first-try check: measured L∞ ≤ μ on every
seed at a_max 1 and 3, and L∞ improved ≥ 75 % at a_max 1. ``--results DIR`` writes ``DIR/first_try.json``
(docs/results/ format, rendered by ``scripts/render_results.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the scripts' own helpers

import numpy as np  # noqa: E402
from _provenance import results, write_results  # noqa: E402
from _settings import setting_changes  # noqa: E402

LINF_GAIN_PCT = 75.0  # issue 20: L∞ improvement at a_max 1 of the first try


def seeds_from(text: str) -> list[int]:
    """``"0-5"`` → [0, …, 5]; ``"0,3,7"`` → [0, 3, 7]."""
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-", 1))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def parts_from(text: str) -> list[str]:
    """Part sources: every bundled part for ``all``, else the comma list (bundled names or SVG paths)."""
    from precomp.geometry import bundled_geometries, bundled_geometry

    if text == "all":
        return [str(bundled_geometry(n)) for n in bundled_geometries()]
    out = []
    for name in text.split(","):
        path = name if name.lower().endswith(".svg") else bundled_geometry(name)
        if path is None:
            known = ", ".join(bundled_geometries())
            raise SystemExit(f"first_try.py: error: no bundled part {name!r} (bundled: {known})")
        out.append(str(path))
    return out


def measure(
    source: str, a_max: float, seeds: list[int], models_dir: str | None, stage2: dict[str, Any] | None = None
) -> dict[str, Any]:
    """One record: the part optimized at ``a_max`` once (``stage2``: [stage2] keys changed), run with every seed
    (µm, %, s)."""
    from precomp.geometry import load_part
    from precomp.ident.bundle import ModelBundle
    from precomp.job import job_config
    from precomp.optimize.problem import ContourProblem
    from precomp.optimize.settings import default_settings
    from precomp.workflows.job import optimize_job, run_job

    machine, models = ModelBundle.load_with_machine(models_dir)
    part = load_part(source, limits=machine.limits)
    t0 = time.perf_counter()
    settings = default_settings().with_stage2(**stage2) if stage2 else None
    job = optimize_job(part, machine, a_max=a_max, models=models, settings=settings)
    solve_s = time.perf_counter() - t0
    traced = [part.contours[k] for k in job.program.contours]
    first = ContourProblem.create(traced[0], machine.limits, a_max, None, job.tol_m, models.rate_hz)
    linf, gains = [], []
    for seed in seeds:
        run_job(job, traced, machine, first, job_config(), seed)
        linf.append(job.measured.linf_m * 1e6)
        gains.append(job.improvement_pct)
    tol_um = job.tol_m * 1e6
    mean = {k: float(np.mean([g[k] for g in gains])) for k in ("l1", "l2", "linf")}
    worst = int(np.argmax(linf))
    held = max(linf) <= tol_um
    return {
        "part": part.name,
        "a_max_m_s2": a_max,
        "time_s": round(job.time_s, 3),
        "predicted_linf_um": round(job.predicted.linf_m * 1e6, 2),
        "measured_linf_um_worst": round(max(linf), 2),
        "worst_seed": seeds[worst],
        "measured_linf_um_mean": round(float(np.mean(linf)), 2),
        "measured_linf_um_seeds": [round(v, 2) for v in linf],
        "tol_um": round(tol_um, 3),
        "held_every_seed": held,
        "improvement_l1_l2_linf_pct_mean": f"{mean['l1']:.1f} / {mean['l2']:.1f} / {mean['linf']:.1f}",
        "linf_gain_min_pct": round(min(g["linf"] for g in gains), 1),
        "criteria_met": held and (a_max != 1.0 or mean["linf"] >= LINF_GAIN_PCT),
        "solve_s": round(solve_s, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--parts", default="all", help="all, bundled part names or SVG files (comma list)")
    ap.add_argument("--amax", default="1,3", help="output acceleration limits, m/s² (comma list)")
    ap.add_argument("--seeds", default="0-5", help="machine seeds: a range A-B or a comma list")
    ap.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    ap.add_argument(
        "--stage2", action="append", default=[], metavar="KEY=VALUE", help="an optimize.toml [stage2] key changed"
    )
    ap.add_argument("--results", type=Path, default=None, help="write DIR/first_try.json (docs/results/ format)")
    ap.add_argument("--results-name", default="first_try.json", help="the file's name in DIR (default first_try.json)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    seeds, amax = seeds_from(args.seeds), [float(a) for a in args.amax.split(",")]
    stage2 = setting_changes(ap, "stage2", args.stage2)
    rows = []
    for source in parts_from(args.parts):
        for a in amax:
            row = measure(source, a, seeds, args.models, stage2)
            rows.append(row)
            print(
                f"{row['part']} a_max {a:g}: measured L∞ worst {row['measured_linf_um_worst']:.1f} µm "
                f"(seed {row['worst_seed']}, μ {row['tol_um']:g}), improvement "
                f"{row['improvement_l1_l2_linf_pct_mean']} %, {'met' if row['criteria_met'] else 'NOT met'}",
                file=sys.stderr,
                flush=True,
            )
    command = f"python scripts/first_try.py --parts {args.parts} --amax {args.amax} --seeds {args.seeds}"
    if args.models:
        command += f" --models {args.models}"
    command += "".join(f" --stage2 {kv}" for kv in args.stage2)
    models = f"models {args.models}" if args.models else "shipped models"
    if stage2:
        models += ", [stage2] " + ", ".join(f"{k} = {v}" for k, v in stage2.items())
    met = sum(r["criteria_met"] for r in rows)
    result = results(
        "The first try: the tolerance on every seed, the gain over the same-time baseline",
        (
            f"Each part optimized once per a_max ({models}), the program and its same-time baseline job run "
            f"on the default simulated machine with seeds {args.seeds}; L∞ of the worst seed against μ, "
            f"improvement the mean over the seeds (L1 / L2 / L∞ %). criteria_met: measured L∞ ≤ μ on every seed "
            f"and, at a_max 1, L∞ improved ≥ {LINF_GAIN_PCT:g} % (issue 20). Met in {met} of {len(rows)} cells. "
            "Measured on the 2-core development machine."
        ),
        command,
        rows,
    )
    if args.results is not None:
        write_results(args.results, args.results_name, result)
    if args.json:
        print(json.dumps(result, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
