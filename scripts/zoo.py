"""precomp on machines it was not tuned on: learn each zoo machine, then optimize and run parts on it.

Usage: python scripts/zoo.py [--machines xy_heavy_gantry,xy_light_fast,xy_friction_cable] [--minutes 60]
       [--budget-min 20] [--parts letter_r,letter_y] [--amax 1,3] [--workers N] [--stage1 KEY=VALUE ...]
       [-o zoo/] [--results DIR] [--json]

For each machine (bundled names or machine files): ``precomp learn`` into ``OUT/<machine>/`` (data, LTI model,
learn's two networks per axis within the budget; a folder that already holds the models is reused), then every part
at every a_max optimized with those models and run with the same-time baseline on the machine (seed 0). Prints a
table like the paper's Table 3 per machine, with the models' errors (ANN std on the a_max 1 part baselines,
validation split), and, with ``--results DIR``, writes ``DIR/zoo.json`` (rendered by ``scripts/render_results.py``).
The issue's check: L2 ≥ 70 % and L∞ ≥ 65 % improvement, measured L∞ within the tolerance. ``--stage1 KEY=VALUE``
changes a key of optimize.toml's [stage1] for the cells (a study: the package's settings are not changed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the scripts' own helpers

from _provenance import results, write_results  # noqa: E402
from _settings import setting_changes  # noqa: E402

ZOO = ("xy_heavy_gantry", "xy_light_fast", "xy_friction_cable")


def learn_machine(name: str, out: Path, minutes: float, budget_min: float, workers: int | None) -> dict:
    """The learn report of ``name``'s models in ``out`` (made now, or read back if the folder has them)."""
    from precomp.machine import load_machine
    from precomp.workflows.learn import learn

    report_file = out / "learn.json"
    if report_file.is_file() and (out / "metadata.json").is_file():
        return json.loads(report_file.read_text())
    report = learn(out, load_machine(name), minutes, budget_min * 60.0, workers=workers)
    report_file.write_text(json.dumps(report, indent=1))
    return report


def optimize_cell(name: str, models: Path, part: str, a_max: float, stage1: dict | None = None) -> dict:
    """Optimize ``part`` at ``a_max`` with ``models`` on machine ``name`` (``stage1``: [stage1] keys changed), run it
    and its baseline: the JSON report."""
    from precomp.geometry import bundled_geometry, load_part
    from precomp.ident.bundle import ModelBundle
    from precomp.optimize.settings import default_settings
    from precomp.workflows.job import optimize_job

    machine, bundle = ModelBundle.load_with_machine(models, name)
    loaded = load_part(bundled_geometry(part), limits=machine.limits)
    settings = default_settings().with_stage1(**stage1) if stage1 else None
    t0 = time.perf_counter()
    job = optimize_job(loaded, machine, a_max=a_max, models=bundle, run=True, seed=0, settings=settings)
    report = job.to_json()
    report["wall_s"] = time.perf_counter() - t0
    return report


def records(name: str, learned: dict, cells: list[tuple[str, float, dict]]) -> list[dict]:
    """One results record per cell: improvement, measured L∞ and time, beside the models' errors."""
    ann = learned.get("geometries_by_amax", {})
    first = ann[next(iter(ann))]["ann"] if ann else {}
    errors = " / ".join(f"{first[a]['std_um']:.2f}" for a in ("x", "y")) if first else ""
    val = learned["validation"]["ann"]  # the models' (an ensemble's mean where learn trained several)
    out = []
    for part, a_max, rep in cells:
        job = rep["job"]
        imp, meas = job["improvement_pct"], job["measured"]
        out.append(
            {
                "machine": name,
                "part": part,
                "a_max_m_s2": a_max,
                "time_s": round(job["time_s"], 3),
                "improvement_l1_l2_linf_pct": f"{imp['l1']:.1f} / {imp['l2']:.1f} / {imp['linf']:.1f}",
                "measured_linf_um": round(meas["linf_um"], 1),
                "within_tolerance": meas["linf_um"] <= rep["tol_um"],
                "criteria_met": imp["l2"] >= 70 and imp["linf"] >= 65 and meas["linf_um"] <= rep["tol_um"],
                "ann_std_amax1_um": errors,
                "ann_validation_std_um": f"{val['x']['std_um']:.2f} / {val['y']['std_um']:.2f}",
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--machines", default=",".join(ZOO), help="comma-separated machine names or files")
    ap.add_argument("--minutes", type=float, default=60.0, help="identification data per machine, minutes")
    ap.add_argument("--budget-min", type=float, default=20.0, help="training budget per machine, minutes")
    ap.add_argument("--parts", default="letter_r,letter_y", help="bundled parts, comma-separated")
    ap.add_argument("--amax", default="1,3", help="a_max values, m/s², comma-separated")
    ap.add_argument(
        "--workers", type=int, default=None, help="worker processes for collecting and training (default: learn's)"
    )
    ap.add_argument(
        "--stage1", action="append", default=[], metavar="KEY=VALUE", help="a [stage1] key changed for the cells"
    )
    ap.add_argument("-o", "--out", type=Path, default=Path("zoo"), help="where the data and models go")
    ap.add_argument("--results", type=Path, default=None, help="write DIR/zoo.json (docs/results/ format)")
    ap.add_argument("--json", action="store_true", help="print the records as one JSON object")
    args = ap.parse_args()
    amax = [float(a) for a in args.amax.split(",")]
    stage1 = setting_changes(ap, "stage1", args.stage1)  # refused now rather than after a machine's learning
    rows: list[dict] = []
    for name in args.machines.split(","):
        folder = args.out / Path(name).stem
        learned = learn_machine(name, folder, args.minutes, args.budget_min, args.workers)
        cells = [(p, a, optimize_cell(name, folder, p, a, stage1)) for p in args.parts.split(",") for a in amax]
        rows += records(name, learned, cells)
        if not args.json:
            for r in rows[-len(cells) :]:
                print(json.dumps(r))
    command = (
        f"python scripts/zoo.py --machines {args.machines} --minutes {args.minutes:g} --budget-min "
        f"{args.budget_min:g} --parts {args.parts} --amax {args.amax}"
        + (f" --workers {args.workers}" if args.workers is not None else "")
        + "".join(f" --stage1 {kv}" for kv in args.stage1)
    )
    result = results(
        "precomp on machines it was not tuned on (the zoo)",
        (
            f"Each machine learned with precomp learn ({args.minutes:g} min of data, {args.budget_min:g} min training "
            "budget), then each part optimized and run with its same-time baseline (seed 0). Improvement in % of "
            "L1 / L2 / L∞; the ANN's std (x / y, µm) on the a_max 1 part baselines and on its validation split. "
            "criteria_met: L2 ≥ 70 %, L∞ ≥ 65 %, measured L∞ within the tolerance (20 µm)."
        ),
        command,
        rows,
    )
    if args.results is not None:
        write_results(args.results, "zoo.json", result)
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
