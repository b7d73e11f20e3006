"""How the optimizer's cost grows with a contour's length: one long meander optimized end to end per length.

Usage: python scripts/bench_scale.py [--lengths 0.3,0.6,1.2,2.4] [--amax 1] [--tol-um 20] [--row-mm 80]
       [--pitch-mm 4] [--models DIR] [--compare-beside] [--results DIR] [--json]

The contour is a closed meander in the default machine's workspace: rows of ``--row-mm`` along x, ``--pitch-mm``
apart, joined by semicircular turns (radius half the pitch), and a return along the left side; the number of rows
makes the length (the rows stretched a little to make it exact: the motion time grows about in proportion).
Each length is optimized by :func:`precomp.optimize.pipeline.optimize_contour` (stage 1 in receding windows
above ``full_horizon_max_points``, stage 2 in windows above ``full_horizon_max_samples``) with the shipped models,
loaded once before the first.
Printed per length: the solve time (stage 1 + stage 2 + the limit check, wall), the optimized reference's motion
time, their ratio and stage 1's point spacing (``--compare-beside``: also the solve time with stage 2's windows
after stage 1 instead of beside it, measured just before, and whether the references are the same); then the
growth exponent b of solve ≈ c · length^b (least squares in log-log). ``--json`` prints ``{"rows": [{"length_m",
"motion_s", "solve_s", "ratio", "spacing_um", ...}], "exponent"}``; ``--results DIR`` writes ``DIR/scale.json``
(docs/results/ format).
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


def meander(length_m: float, row_m: float, pitch_m: float, step_m: float = 2e-4) -> np.ndarray:
    """Points (K, 2) m of a closed meander about (0, 0) of length ``length_m``, counter-clockwise.

    Rows of about ``row_m`` along x (stretched to make the length exact) at ``pitch_m`` spacing, an even number of
    them, semicircular turns of radius pitch / 2, then back along the left side (x = −2 pitch) with quarter turns.
    ``step_m``: the polyline's chord length on straights (arcs are sampled at 64 points per half turn).
    """
    turn = np.pi * pitch_m / 2

    def rest(n: int) -> float:
        """The length besides the rows: the turns and the return (2 pitch across, top and bottom, less the
        quarter turns, the left side and the quarter turns)."""
        height = (n - 1) * pitch_m
        return (n - 1) * turn + 2 * (2 * pitch_m - pitch_m / 2) + (height - pitch_m) + 2 * (np.pi * pitch_m / 4)

    n = max(2, 2 * round(length_m / (row_m + turn + pitch_m) / 2))
    row_m = (length_m - rest(n)) / n  # equal rows, the length exact
    if row_m <= 2 * pitch_m:
        raise ValueError(f"a {length_m} m meander needs rows longer than {2 * pitch_m} m")
    r = pitch_m / 2
    pts: list[np.ndarray] = []

    def line(a: np.ndarray, b: np.ndarray) -> None:
        k = max(2, int(np.ceil(np.linalg.norm(b - a) / step_m)))
        pts.append(a + (b - a) * np.linspace(0, 1, k, endpoint=False)[:, None])

    def arc(centre: np.ndarray, a0: float, a1: float, radius: float) -> None:
        th = np.linspace(a0, a1, 64, endpoint=False)
        pts.append(centre + radius * np.column_stack([np.cos(th), np.sin(th)]))

    for k in range(n):
        y = k * pitch_m
        right = k % 2 == 0
        line(np.array([0.0 if right else row_m, y]), np.array([row_m if right else 0.0, y]))
        if k < n - 1:  # turn up to the next row: on the right after a rightward row, else on the left
            if right:
                arc(np.array([row_m, y + r]), -np.pi / 2, np.pi / 2, r)
            else:
                arc(np.array([0.0, y + r]), 3 * np.pi / 2, np.pi / 2, r)
    top, x_back = (n - 1) * pitch_m, -2 * pitch_m
    line(np.array([0.0, top]), np.array([x_back + r, top]))
    arc(np.array([x_back + r, top - r]), np.pi / 2, np.pi, r)
    line(np.array([x_back, top - r]), np.array([x_back, r]))
    arc(np.array([x_back + r, r]), np.pi, 3 * np.pi / 2, r)
    line(np.array([x_back + r, 0.0]), np.array([0.0, 0.0]))
    p = np.vstack(pts)
    p = p - 0.5 * (p.min(axis=0) + p.max(axis=0))  # centred on the workspace's origin
    return p  # rows rightwards and up, back down the left: counter-clockwise, as outer contours run


def fitted_exponent(lengths: list[float], seconds: list[float]) -> float:
    """b of seconds ≈ c · length^b, least squares in log-log."""
    return float(np.polyfit(np.log(lengths), np.log(seconds), 1)[0])


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Optimize the meander at each length; the rows and the fitted exponent."""
    from precomp.geometry import Contour
    from precomp.ident.bundle import ModelBundle
    from precomp.metrics import l1_l2_linf
    from precomp.optimize.pipeline import optimize_contour
    from precomp.optimize.problem import ContourProblem
    from precomp.optimize.settings import default_settings
    from precomp.optimize.stage1 import n_points_for
    from precomp.trajectory import Trajectory

    machine, models = ModelBundle.load_with_machine(args.models)
    settings = default_settings()
    sequential = settings.with_stage2(beside_stage1=False)
    tol_m = args.tol_um * 1e-6
    rows = []
    for length in args.lengths:
        contour = Contour(meander(length, args.row_mm * 1e-3, args.pitch_mm * 1e-3), name=f"meander_{length:g}m")
        problem = ContourProblem.create(contour, machine.limits, args.amax, tol_m=tol_m, rate_hz=models.rate_hz)
        n = n_points_for(contour.length, tol_m, settings.stage1)
        print(f"{contour.length:.3f} m meander, N = {n} points ...", file=sys.stderr, flush=True)
        if args.compare_beside:  # the stages one after the other first, then beside each other
            w0 = time.perf_counter()
            alone = optimize_contour(problem, models, sequential)
            alone_s = time.perf_counter() - w0
        w0 = time.perf_counter()
        result = optimize_contour(problem, models, settings)
        solve_s = time.perf_counter() - w0
        motion_s = result.time_s
        row = {
            "length_m": round(float(contour.length), 4),
            "points": n,
            "spacing_um": round(float(contour.length) / (n - 1) * 1e6, 2),
            "motion_s": round(motion_s, 4),
            "solve_s": round(solve_s, 2),
            "ratio": round(solve_s / motion_s, 2),
            "stage1_s": round(result.solve_s.get("stage1", float("nan")), 2),
            "stage2_s": round(result.solve_s.get("stage2", float("nan")), 2),
            "stage2_windows": result.phases.get("stage2_windows"),
            "stage2_windows_beside": result.phases.get("stage2_windows_beside"),
            "predicted_l2_um": round(result.predicted.l2_m * 1e6, 3),
            "predicted_linf_um": round(result.predicted.linf_m * 1e6, 3),
            "message": result.message,
        }
        if args.compare_beside:
            row["solve_s_one_after_other"] = round(alone_s, 2)
            row["beside_speedup"] = round(alone_s / solve_s, 3)
            row["same_reference"] = bool(np.array_equal(alone.reference.r, result.reference.r))
        check = l1_l2_linf(Trajectory(result.reference.r, rate_hz=models.rate_hz), contour)  # r itself, a sanity line
        row["reference_linf_um"] = round(check.linf_m * 1e6, 1)
        rows.append(row)
        print(
            f"  {row['length_m']:.3f} m: motion {motion_s:.3f} s, solve {solve_s:.1f} s "
            f"(stage 1 {row['stage1_s']:.1f}, stage 2 {row['stage2_s']:.1f}), ratio {row['ratio']:.2f}, "
            f"spacing {row['spacing_um']:.1f} µm, predicted L2 {row['predicted_l2_um']:.2f} / "
            f"L∞ {row['predicted_linf_um']:.2f} µm, {result.message}",
            file=sys.stderr,
            flush=True,
        )
    exponent = fitted_exponent([r["length_m"] for r in rows], [r["solve_s"] for r in rows]) if len(rows) > 1 else None
    return {"rows": rows, "exponent": exponent}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--lengths", default="0.3,0.6,1.2,2.4", help="contour lengths, m (comma list)")
    ap.add_argument("--amax", type=float, default=1.0, help="acceleration limit of the output, m/s²")
    ap.add_argument("--tol-um", type=float, default=20.0, help="contour tolerance μ, µm")
    ap.add_argument("--row-mm", type=float, default=80.0, help="length of the meander's rows, mm")
    ap.add_argument("--pitch-mm", type=float, default=4.0, help="distance between rows, mm (turn radius: half)")
    ap.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    ap.add_argument(
        "--compare-beside",
        action="store_true",
        help="also solve each length with the stages one after the other ([stage2] beside_stage1 = false), first",
    )
    ap.add_argument("--results", type=Path, default=None, help="write DIR/scale.json (docs/results/ format)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    args.lengths = [float(v) for v in args.lengths.split(",")]
    out = run(args)
    for r in out["rows"]:
        if not args.json:
            print(
                f"length {r['length_m']:.3f} m  motion {r['motion_s']:.3f} s  solve {r['solve_s']:.1f} s  "
                f"ratio {r['ratio']:.2f}  spacing {r['spacing_um']:.1f} µm"
            )
    if out["exponent"] is not None and not args.json:
        print(f"growth exponent (solve ∝ length^b): b = {out['exponent']:.3f}")
    if args.results is not None:
        command = (
            f"python scripts/bench_scale.py --lengths {','.join(f'{v:g}' for v in args.lengths)} --amax {args.amax:g} "
            f"--tol-um {args.tol_um:g} --row-mm {args.row_mm:g} --pitch-mm {args.pitch_mm:g}"
            + (" --compare-beside" if args.compare_beside else "")
        )
        result = results(
            "Optimizer cost against contour length",
            (
                f"A closed meander (rows {args.row_mm:g} mm, pitch {args.pitch_mm:g} mm) optimized end to end "
                f"(stage 1 + stage 2, shipped models, a_max {args.amax:g} m/s², μ = {args.tol_um:g} µm) on the "
                "2-core development machine; ratio = solve / motion time. Growth exponent of solve time in length: "
                f"{out['exponent']:.3f}."
                + (
                    " solve_s_one_after_other: the same length solved just before with [stage2] beside_stage1 = "
                    "false; beside_speedup = that / solve_s; same_reference: bit for bit."
                    if args.compare_beside
                    else ""
                )
            ),
            command,
            out["rows"],
        )
        write_results(args.results, "scale.json", result)
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
