"""Reproduce the paper's Table 3 and the "time saved at equal L2" of §5.2 on the simulated stage.

Usage: python scripts/reproduce_table3.py [--json] [-o DIR] [--workers K | --scheduler ADDRESS]
                                          [--amax-letters SPEC] [--amax-airfoil SPEC] [--tol-um MU] [--seed N]
                                          [--models DIR] [--plot] [--results DIR]

Runs one resumable sweep (``precomp.workflows.sweep.sweep``, default directory ``table3_sweep/``): the letters u, r,
c, h over the paper's a_max range 0.1-3.3 m/s² and the airfoil over 0.1-10 m/s², each range with a_max 1 and 3 added
(Table 3's columns). Then prints, for every Table 3 cell, the optimized trajectory's time and the % improvement
in L1, L2, L∞ over the same-time baseline beside the paper's experimental figures, and the time saved at equal
L2 on the pooled trade-off curves (paper: 73 % for the letters at 26 µm, 57 % for the airfoil at 47 µm).
``--json`` prints one object::

    {"rows": [{"part", "amax", "time_s", "improvement_pct": {"l1", "l2", "linf"}, "paper": {...},
               "at_least_paper": bool}],
     "time_saved_pct": {"letters", "airfoil"}, "time_saved": {group: {"l2_um", "opt_time_s", "base_time_s",
     "saved_pct", "at_paper_l2"}}}

The time saved is taken at the paper's L2 where both simulated curves reach it; otherwise at the L2 of the
fastest optimized point that both curves bracket (``at_paper_l2`` false), or null where there is none.
``--results DIR`` also writes ``DIR/table3.json`` (the cells and the time saved, rounded as printed, with the
command line and the commit) and renders it to ``DIR/table3.md`` with ``scripts/render_results.py``; the
repository's copy is ``docs/results/``.

It needs the optimizer (``precomp.optimize.pipeline.optimize_part``) and its models: without them it stops with a
message and exit status 2, and prints no numbers.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the scripts' own helpers

from _provenance import commit  # noqa: E402

from precomp.errors import PrecompError  # noqa: E402

#: the paper's Table 3 (experiments): part, a_max (m/s²), time (s), improvement in L1, L2, L∞ (%)
PAPER_TABLE3: list[tuple[str, float, float, float, float, float]] = [
    ("letter_u", 1.0, 1.052, 52.7, 60.0, 63.0),
    ("letter_r", 1.0, 0.807, 58.9, 64.3, 75.1),
    ("letter_c", 1.0, 0.807, 80.0, 78.5, 74.4),
    ("letter_h", 1.0, 0.971, 26.6, 32.8, 31.0),
    ("airfoil", 1.0, 1.322, 73.5, 69.0, 64.9),
    ("letter_u", 3.0, 0.618, 36.4, 38.7, 46.1),
    ("letter_r", 3.0, 0.473, 32.8, 29.7, 42.9),
    ("letter_c", 3.0, 0.473, 40.2, 38.6, 54.3),
    ("letter_h", 3.0, 0.568, 22.6, 27.0, 43.1),
    ("airfoil", 3.0, 1.024, 75.0, 63.0, 28.1),
]
#: §5.2: time saved at equal L2 on the trade-off curves (%), at that L2 (µm); the letters: 8.1 s versus 2.2 s
PAPER_TIME_SAVED: dict[str, tuple[float, float]] = {"letters": (73.0, 26.0), "airfoil": (57.0, 47.0)}
#: §5.2: the a_max ranges of the trade-off curves (12 values each here), plus Table 3's 1 and 3 m/s²
PAPER_AMAX = {"letters": "0.1:3.3:12", "airfoil": "0.1:10:12"}
GROUP_PARTS = {"letters": ["letter_u", "letter_r", "letter_c", "letter_h"], "airfoil": ["airfoil"]}
TABLE_AMAX = (1.0, 3.0)


def compute(
    out_dir: str | Path,
    cell_fn: Callable[..., Any] | str | None = None,
    amax: dict[str, str] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    tol_um: float | None = None,
    models_dir: str | None = None,
    seed: int | None = None,
    plot: bool = False,
) -> dict[str, Any]:
    """Run (or resume) the sweep in ``out_dir`` and return the report (see the module docstring).

    ``amax``: per group (``letters``, ``airfoil``) an a_max spec (``a:b:n`` or a comma list, m/s²); Table 3's
    1 and 3 m/s² are always added. ``cell_fn``: the cell function (default: the optimizer).
    """
    from precomp.workflows.sweep import parse_amax, plot_sweep, sweep, tradeoff_curves

    specs = {**PAPER_AMAX, **(amax or {})}
    result = None
    failed: dict[str, str] = {}
    for group, parts in GROUP_PARTS.items():
        values = sorted(set(parse_amax(specs[group])) | set(TABLE_AMAX))
        result = sweep(
            parts,
            values,
            out_dir,
            workers=workers,
            scheduler=scheduler,
            cell_fn=cell_fn,
            progress=progress,
            seed=seed,
            tol_m=None if tol_um is None else tol_um * 1e-6,
            models_dir=models_dir,
        )
        failed.update(result.failed)
    assert result is not None
    if failed:
        first = next(iter(failed.items()))
        raise PrecompError(f"{len(failed)} sweep cell(s) failed (rerun to retry), e.g. {first[0]}: {first[1]}")
    if plot:
        plot_sweep(result)
    return {"rows": table_rows(result.rows), **saved_report(tradeoff_curves(result.rows, result.baseline_rows))}


def table_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Table 3's rows (paper's order) from ``results.csv`` rows, pooled over each part's contours."""
    from precomp.workflows.sweep import pool_norms

    out = []
    for part, a, p_time, p_l1, p_l2, p_linf in PAPER_TABLE3:
        mine = [r for r in rows if r["part"] == part and r["a_max_m_s2"] == a]
        if not mine:
            raise PrecompError(f"the sweep has no cell for {part} at a_max {a:g}")
        opt, base = pool_norms(mine, "opt_"), pool_norms(mine, "base_")
        imp = {k: 100.0 * (1.0 - opt[f"{k}_um"] / base[f"{k}_um"]) for k in ("l1", "l2", "linf")}
        paper = {"time_s": p_time, "l1": p_l1, "l2": p_l2, "linf": p_linf}
        out.append(
            {
                "part": part,
                "amax": a,
                "time_s": opt["time_s"],
                "improvement_pct": imp,
                "paper": paper,
                "at_least_paper": all(imp[k] >= paper[k] for k in imp),
            }
        )
    return out


def saved_report(curves: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``time_saved_pct`` and ``time_saved`` (details) per group, at the paper's L2 where the curves reach it."""
    import numpy as np

    from precomp.workflows.sweep import time_saved

    pct: dict[str, float | None] = {}
    detail: dict[str, Any] = {}
    for group, (_, paper_l2) in PAPER_TIME_SAVED.items():
        curve = curves.get(group)
        found = None
        if curve is not None:
            found = time_saved(curve, paper_l2)
            if found is not None:
                found["at_paper_l2"] = True
            else:
                for l2 in np.asarray(curve["l2_um"])[np.argsort(curve["time_s"])]:
                    found = time_saved(curve, float(l2))
                    if found is not None:
                        found["at_paper_l2"] = False
                        break
        pct[group] = None if found is None else found["saved_pct"]
        detail[group] = found
    return {"time_saved_pct": pct, "time_saved": detail}


def format_report(report: dict[str, Any]) -> str:
    """Table 3 as text, each figure beside the paper's (in parentheses)."""
    lines = [
        "Table 3 on the simulated stage: optimized versus the same-time baseline; (paper's experiment)",
        f"{'part':<10} {'a_max':>5}  {'time s':>15}  {'L1 %':>13}  {'L2 %':>13}  {'L∞ %':>13}  >= paper",
    ]
    for r in report["rows"]:
        imp, pap = r["improvement_pct"], r["paper"]
        cells = "  ".join(f"{imp[k]:5.1f} ({pap[k]:5.1f})" for k in ("l1", "l2", "linf"))
        lines.append(
            f"{r['part']:<10} {r['amax']:>5.1f}  {r['time_s']:6.3f} ({pap['time_s']:6.3f})  {cells}  "
            f"{'yes' if r['at_least_paper'] else 'NO'}"
        )
    lines.append("time saved at equal L2 (pooled trade-off curves):")
    for group, (paper_pct, paper_l2) in PAPER_TIME_SAVED.items():
        d = report["time_saved"].get(group)
        if d is None:
            lines.append(f"  {group}: not bracketed by the curves (paper: {paper_pct:g} % at {paper_l2:g} µm)")
            continue
        where = "the paper's L2" if d["at_paper_l2"] else "the fastest bracketed optimized L2"
        lines.append(
            f"  {group}: {d['saved_pct']:.1f} % at {d['l2_um']:.1f} µm ({where}): {d['opt_time_s']:.2f} s "
            f"optimized versus {d['base_time_s']:.2f} s baseline (paper: {paper_pct:g} % at {paper_l2:g} µm)"
        )
    return "\n".join(lines)


def write_results(report: dict[str, Any], results_dir: str | Path, command: str, commit: str | None) -> Path:
    """Write ``results_dir/table3.json`` from a report (rounded as printed) and render it; return the JSON's path."""
    import importlib.util
    import json

    def r(value: float | None, digits: int) -> float | None:
        return None if value is None else round(float(value), digits)

    meta = {"command": command, "commit": commit}
    cells = [
        {
            "part": row["part"],
            "a_max_m_s2": row["amax"],
            "time_s": r(row["time_s"], 3),
            **{f"{k}_pct": r(row["improvement_pct"][k], 1) for k in ("l1", "l2", "linf")},
            "paper_time_s": row["paper"]["time_s"],
            **{f"paper_{k}_pct": row["paper"][k] for k in ("l1", "l2", "linf")},
            "at_least_paper": row["at_least_paper"],
            **meta,
        }
        for row in report["rows"]
    ]
    saved = []
    for group, (paper_pct, paper_l2) in PAPER_TIME_SAVED.items():
        d = report["time_saved"].get(group) or {}
        saved.append(
            {
                "group": group,
                "saved_pct": r(d.get("saved_pct"), 1),
                "l2_um": r(d.get("l2_um"), 1),
                "opt_time_s": r(d.get("opt_time_s"), 2),
                "base_time_s": r(d.get("base_time_s"), 2),
                "at_paper_l2": d.get("at_paper_l2"),
                "paper_saved_pct": paper_pct,
                "paper_l2_um": paper_l2,
                **meta,
            }
        )
    cell_cols = ["part", "a_max_m_s2", "time_s", "l1_pct", "l2_pct", "linf_pct", "paper_time_s", "paper_l1_pct"]
    cell_cols += ["paper_l2_pct", "paper_linf_pct", "at_least_paper"]
    data = {
        "title": "Table 3 on the simulated stage",
        "description": "Optimized reference against the constant-speed baseline of the same time, improvement in % "
        "of L1 / L2 / L∞ contour deviation, beside the paper's experiment (paper_*). Written by "
        "scripts/reproduce_table3.py --results.",
        **meta,
        "tables": [
            {"name": "Cells", "columns": cell_cols, "records": cells},
            {
                "name": "Time saved at equal L2 (pooled trade-off curves)",
                "columns": [k for k in saved[0] if k not in meta],
                "records": saved,
            },
        ],
    }
    out = Path(results_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "table3.json"
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(data, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    tmp.replace(path)
    spec = importlib.util.spec_from_file_location("render_results", Path(__file__).with_name("render_results.py"))
    assert spec is not None and spec.loader is not None
    render_results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(render_results)
    render_results.render_dir(out)
    return path


def main(argv: list[str] | None = None) -> int:
    """Parse arguments, run, print; exit 2 with one line on a PrecompError (e.g. no optimizer yet)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("-o", "--out", default="table3_sweep", metavar="DIR", help="sweep directory (resumable)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="K")
    where.add_argument("--scheduler", default=None, metavar="ADDRESS")
    parser.add_argument("--amax-letters", default=PAPER_AMAX["letters"], metavar="SPEC")
    parser.add_argument("--amax-airfoil", default=PAPER_AMAX["airfoil"], metavar="SPEC")
    parser.add_argument("--tol-um", type=float, default=None, metavar="MU")
    parser.add_argument("--models", default=None, metavar="DIR")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--plot", action="store_true", help="also draw DIR/tradeoff.png (Fig. 11)")
    parser.add_argument(
        "--results", default=None, metavar="DIR", help="also write DIR/table3.json and DIR/table3.md (docs/results)"
    )
    args = parser.parse_args(argv)
    try:
        report = compute(
            args.out,
            amax={"letters": args.amax_letters, "airfoil": args.amax_airfoil},
            workers=args.workers,
            scheduler=args.scheduler,
            progress=True,
            tol_um=args.tol_um,
            models_dir=args.models,
            seed=args.seed,
            plot=args.plot,
        )
    except PrecompError as exc:
        print(f"reproduce_table3: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        import json

        print(json.dumps(report))
    else:
        print(format_report(report))
    if args.results:
        import shlex

        argv_used = sys.argv[1:] if argv is None else argv
        command = "python scripts/reproduce_table3.py " + shlex.join(argv_used)
        print(f"wrote {write_results(report, args.results, command.strip(), commit())}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
