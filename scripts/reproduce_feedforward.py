"""Reproduce the second paper's Tables II–IV and the §V-E robustness study on the simulated feed drive.

    python scripts/reproduce_feedforward.py [--json] [--cache DIR] [--seed N] [--machine NAME] [--ideal NAME|none]

Identifies the hybrid model (sweeps → LRM → G_m; constant-velocity runs → GP), designs the robust feedforward
by both methods (``mu``: the paper's structured μ-synthesis; ``frf``: the worst case over the measured FRFs),
and runs baseline / exact inverse / robust inverse with the configured method (``[design] method``): Table II
(gains), Table III (constant velocity 150 and 175 mm/s: mae, max, std(u)), Table IV (S-curve transient: mae,
max) and the robustness study (GP length scale 0.005 under-fit / 0.0006 over-fit at 175 mm/s; ω0 and D0 each
±20 % on the S-curve, the robust design re-made for each wrong model; the load mass ±20 %), then Table IV on the
ideal drive (``--ideal``, cached in ``CACHE/ideal``). Models and designs are cached in ``--cache`` (default
``models/feedforward``): the first run takes several minutes (the μ-syntheses), later runs seconds.
``--json`` prints one object ``{"method", "mu_peak", "transient": {"baseline"|"exact"|"robust": {"mae_um",
"max_um", …}, …}, "constant_velocity": {…}, "robustness": {"worst_robust_vs_baseline_pct", …}, "methods": {…},
"ideal": {"baseline"|"exact"|"robust": {"mae_um", …}, …}, …}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

PAPER_III = {  # mae um, max um, std(u) mm/s
    "150_mm_s": {"baseline": (2.79, 7.01, 0.07), "exact": (1.06, 4.47, 0.17), "robust": (1.03, 4.24, 0.09)},
    "175_mm_s": {"baseline": (3.11, 8.28, 0.08), "exact": (1.12, 4.08, 0.19), "robust": (1.22, 3.89, 0.10)},
}
PAPER_IV = {"baseline": (17.01, 90.71), "exact": (8.02, 52.39), "robust": (2.96, 16.24)}


def _gain_lines(d: dict) -> list[str]:
    tr_, di_ = d["track"], d["dist"]
    return [
        f"  {d['method']:3s} K_ff,r  w0 {tr_['omega0_rad_s']:7.1f} rad/s  D0 {tr_['damping']:.3f}  fc "
        + (f"{tr_['fc_hz']:.1f} Hz" if tr_["fc_hz"] else "- (designed without F_c,r, as implemented)"),
        f"  {d['method']:3s} K_ff,d  w0 {di_['omega0_rad_s']:7.1f} rad/s  D0 {di_['damping']:.3f}  "
        f"fc {di_['fc_hz']:.1f} Hz",
        f"      peak mu {d['mu_peak']:.3f} at {d['mu_peak_hz']:.2f} Hz",
    ]


def _table(result: dict) -> str:
    ident = result["identified"]
    lines = [
        "Table II - feedforward gains (paper: exact 472.8 / 0.28; robust r 331.1 / 0.38 / 18.6 Hz, "
        "d 472.3 / 0.37 / 50.4 Hz; peak mu 0.689)",
        f"  exact inverse    w0 {ident['omega0_rad_s']:7.1f} rad/s  D0 {ident['damping']:.3f}",
    ]
    for d in result["methods"].values():
        lines += _gain_lines(d)
    lines += [
        f"  method used below: {result['method']}; W_r corners (rad/s) "
        + (", ".join(f"{c:.2f}" for c in result["design"].get("w_r_corners_rad_s", [])) or "none (constant)"),
        "",
        "Table III - constant velocity (simulated | paper): mae um, max um, std(u) mm/s",
    ]
    for key, rows in result["constant_velocity"].items():
        lines.append(f"  {key.replace('_', ' ')}")
        for kind, m in rows.items():
            p = PAPER_III.get(key, {}).get(kind, (float("nan"),) * 3)
            lines.append(
                f"    {kind:8s} {m['mae_um']:6.2f} {m['max_um']:6.2f} {m['std_u_mm_s']:6.3f}  |"
                f" {p[0]:6.2f} {p[1]:6.2f} {p[2]:5.2f}   detrended mae {m['detrended_mae_um']:.2f}"
            )
    tr = result["transient"]
    lines += ["", "Table IV - S-curve transient (simulated | paper): mae um, max um"]
    for kind in ("baseline", "exact", "robust"):
        m, p = tr[kind], PAPER_IV[kind]
        lines.append(f"    {kind:8s} {m['mae_um']:6.2f} {m['max_um']:6.2f}  | {p[0]:6.2f} {p[1]:6.2f}")
    lines.append(
        f"  robust vs baseline {tr['robust_vs_baseline_pct']:.0f} % (paper 83 %), vs exact "
        f"{tr['robust_vs_exact_pct']:.0f} % (paper 63 %); exact vs baseline "
        f"{tr['exact_vs_baseline_pct']:.0f} % (paper 53 %)"
    )
    for name, m in result["methods"].items():
        lines.append(
            f"    robust by {name:3s} {m['transient_robust']['mae_um']:6.2f} {m['transient_robust']['max_um']:6.2f}"
        )
    lines.append("Diagnostics on the S-curve (mae um, max um)")
    for group, rows in result["diagnostics"].items():
        for kind, m in rows.items():
            lines.append(f"    {group:28s} {kind:20s} {m['mae_um']:6.2f} {m['max_um']:6.2f}")
    rb = result["robustness"]
    lines += ["", "Robustness - GP length scale at 175 mm/s: mae um, max um, detrended mae um, std(u) mm/s"]
    for name, rows in rb["gp"].items():
        for kind, m in rows.items():
            lines.append(
                f"    {name:10s} {kind:8s} {m['mae_um']:6.2f} {m['max_um']:6.2f} {m['detrended_mae_um']:6.2f}"
                f" {m['std_u_mm_s']:6.3f}"
            )
    lines.append("Robustness - wrong analytical model / other load on the S-curve: mae um (robust: each method)")
    for name, row in {**rb["model"], **rb["load"]}.items():
        base = f"baseline {row['baseline']['mae_um']:6.2f}  " if "baseline" in row else " " * 17
        ro = "  ".join(
            f"{m} {r['mae_um']:6.2f}" if "mae_um" in r else f"{m} {r.get('error', '-')}"
            for m, r in row["robust_by_method"].items()
        )
        lines.append(f"    {name:16s} {base}exact {row['exact']['mae_um']:6.2f}   robust {ro}")
    lines.append(
        f"  worst cases: baseline {rb['worst_baseline_mae_um']:.2f}, exact {rb['worst_exact_mae_um']:.2f}, robust "
        + ", ".join(f"{m} {v['worst_robust_mae_um']:.2f}" for m, v in rb["by_method"].items())
        + f" um; vs the baseline's: exact {rb['worst_exact_vs_baseline_pct']:.0f} % (paper >= 35 %), robust "
        f"{rb['worst_robust_vs_baseline_pct']:.0f} % (paper 58 %)"
    )
    if "ideal" in result:
        ideal = result["ideal"]
        lines += ["", f"Table IV on {ideal['machine']} (simulated | paper): mae um, max um"]
        for kind in ("baseline", "exact", "robust"):
            m, p = ideal[kind], PAPER_IV[kind]
            lines.append(f"    {kind:8s} {m['mae_um']:6.2f} {m['max_um']:6.2f}  | {p[0]:6.2f} {p[1]:6.2f}")
        for name, m in ideal["methods"].items():
            r = m["transient_robust"]
            lines.append(f"    robust by {name:3s} {r['mae_um']:6.2f} {r['max_um']:6.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--cache", default="models/feedforward", help="directory of the cached model and designs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--machine", default="ball_screw_feed_drive", help="feed-drive machine: bundled name or TOML file")
    ap.add_argument(
        "--ideal", default="ball_screw_feed_drive_ideal", help="second drive for Table IV (preset name, or none)"
    )
    ap.add_argument(
        "--results", default=None, metavar="DIR", help="also write DIR/feedforward.json and .md (docs/results)"
    )
    args = ap.parse_args(argv)
    from precomp.errors import PrecompError
    from precomp.feedforward import pipeline
    from precomp.machine.feed_drive import FeedDrive

    try:
        ideal = None if args.ideal.lower() == "none" else FeedDrive(args.ideal)
        result = pipeline.reproduce(FeedDrive(args.machine), args.cache, args.seed, progress=not args.json, ideal=ideal)
    except PrecompError as exc:
        print(f"reproduce_feedforward: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else _table(result))
    if args.results:
        write_results(result, Path(args.results), argv if argv is not None else sys.argv[1:])
    return 0


def write_results(result: dict, out_dir: Path, argv: list[str]) -> Path:
    """DIR/feedforward.json (the headline figures with the paper's beside them) rendered to DIR/feedforward.md."""
    from render_results import render  # scripts/render_results.py, beside this script

    from precomp._files import atomic_write, write_json

    t, rb, ideal = result["transient"], result["robustness"], result.get("ideal") or {}

    def row(quantity: str, simulator: str, paper: str | None = None, note: str | None = None) -> dict:
        return {"quantity": quantity, "simulator": simulator, "paper": paper, "note": note}

    records = [
        row("design method", result["method"], None, "the method whose worst case in the ±20 % study is better"),
        row("peak μ of the chosen design", f"{result['mu_peak']:.3f}"),
        row(
            "identified G_m (ω0, D0)",
            f"{result['identified']['omega0_rad_s']:.1f} rad/s, {result['identified']['damping']:.3f}",
            "472.8 rad/s, 0.28",
        ),
        row(
            "S-curve mae: baseline / exact / robust",
            f"{t['baseline']['mae_um']:.2f} / {t['exact']['mae_um']:.2f} / {t['robust']['mae_um']:.2f} µm",
            "17.01 / 8.02 / 2.96 µm (Table IV)",
        ),
        row(
            "robust vs baseline / vs exact",
            f"{t['robust_vs_baseline_pct']:.1f} / {t['robust_vs_exact_pct']:.1f} %",
            "83 / 63 %",
        ),
        row(
            "robustness worst case: baseline / exact / robust",
            f"{rb['worst_baseline_mae_um']:.2f} / {rb['worst_exact_mae_um']:.2f} / {rb['worst_robust_mae_um']:.2f} µm",
            None,
            "ω0, D0 and the load mass each ±20 %",
        ),
        row("worst robust vs worst baseline", f"{rb['worst_robust_vs_baseline_pct']:.1f} %"),
    ]
    if ideal:
        records.append(
            row(
                "ideal drive S-curve mae: baseline / exact / robust",
                f"{ideal['baseline']['mae_um']:.2f} / {ideal['exact']['mae_um']:.2f} / "
                f"{ideal['robust']['mae_um']:.2f} µm",
                None,
                ideal.get("machine"),
            )
        )
    doc = {
        "title": "Feed drive and robust feedforward (second paper)",
        "description": f"Preset {result.get('machine', 'ball_screw_feed_drive')}, seed 0; method and the full "
        "Tables II–IV: docs/feed_drive.md.",
        "command": "python scripts/reproduce_feedforward.py " + " ".join(argv),
        "columns": ["quantity", "simulator", "paper", "note"],
        "records": records,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "feedforward.json", doc)
    with atomic_write(out_dir / "feedforward.md", "w") as fh:
        fh.write(render(doc, "feedforward.json"))
    return out_dir / "feedforward.json"


if __name__ == "__main__":
    sys.exit(main())
