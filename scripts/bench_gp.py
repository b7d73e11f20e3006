"""Benchmark of the GP box approximation (§V-A): accuracy against the full GP and time per sample.

Collects Phi_NL on the simulated feed drive (11 constant-velocity runs, 110..210 mm/s), fits the GP with
the paper's hyper-parameters, and for each box setting reports the accuracy 1 - ||box - full|| / ||full||
on test trajectories at unseen velocities (mean and the three x-derivatives of eq. 12) and the time per
sample of the compiled evaluation (all five outputs at once), single-threaded: the median and the best of
``--repeats`` timings, and whether the median stays within the 10 µs per sample of issue 19 (the real-time GP
step at 1 kHz, well inside the 1 ms cycle).

    python scripts/bench_gp.py [--json] [--repeats N] [--machine NAME]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from precomp.feedforward.gp import PhiGP, box_accuracy  # noqa: E402
from precomp.feedforward.hybrid import collect_phi_nl  # noqa: E402
from precomp.machine.feed_drive import FeedDrive  # noqa: E402

TEST_VELOCITIES_M_S = (0.115, 0.123, 0.15, 0.175, 0.205)
BOXES = ((0.02, 0.01), (0.02, 0.015), (0.01, 0.015), (0.02, 0.02))
BOUND_US = 10.0  # issue 19: the GP step stays <= 10 us per sample


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeats", type=int, default=7, help="timing repeats (median and best are reported)")
    ap.add_argument("--machine", default="ball_screw_feed_drive", help="feed-drive machine: bundled name or TOML file")
    args = ap.parse_args(argv)
    machine = FeedDrive(args.machine)
    t0 = time.perf_counter()
    X, y = collect_phi_nl(machine, seed=100)
    gp = PhiGP().fit(X, y)
    fit_s = time.perf_counter() - t0
    x = np.linspace(0.005, 0.355, 3500)  # 0.1 mm steps: a 1 kHz trajectory at ~100 mm/s
    tests = [np.column_stack([x, np.full_like(x, v)]) for v in TEST_VELOCITIES_M_S]
    queries = np.vstack(tests)
    rows = []
    for hw in BOXES:
        box = gp.box(hw)
        acc = [min(box_accuracy(gp, box, q, c) for q in tests) for c in range(4)]
        box.evaluate_many(queries[:10])  # compile
        times = [_timed(box, queries) for _ in range(args.repeats)]
        one = float(np.median([_timed_single(box, queries[:2000]) for _ in range(3)]))
        rows.append({
            "half_widths_mm": [hw[0] * 1e3, hw[1] * 1e3],
            "accuracy_min_mean": acc[0], "accuracy_min_d1": acc[1], "accuracy_min_d2": acc[2],
            "accuracy_min_d3": acc[3],
            "us_per_sample_loop": min(times) * 1e6, "us_per_sample_loop_median": float(np.median(times)) * 1e6,
            "us_per_call_python": one * 1e6, "within_bound": bool(np.median(times) * 1e6 <= BOUND_US),
        })  # fmt: skip
    result = {
        "n_train": int(y.size), "coefficients_kB": gp.box().coefficient_bytes / 1e3, "fit_s": round(fit_s, 2),
        "test_velocities_m_s": list(TEST_VELOCITIES_M_S), "boxes": rows, "bound_us": BOUND_US,
        "repeats": args.repeats, "machine": machine.name,
    }  # fmt: skip
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"training points {result['n_train']}, beta {result['coefficients_kB']:.1f} kB, collect+fit {fit_s:.1f} s")
    print("box (mm, mm/s)   acc mean   acc d1   acc d2   acc d3   us/sample (loop, median)   us/call (python)")
    for r in rows:
        hx, hv = r["half_widths_mm"]
        print(f"+-{hx:4.0f}, +-{hv:4.0f}     {r['accuracy_min_mean']:.4f}    {r['accuracy_min_d1']:.4f}   "
              f"{r['accuracy_min_d2']:.4f}   {r['accuracy_min_d3']:.4f}   {r['us_per_sample_loop_median']:8.2f}"
              f"                   {r['us_per_call_python']:8.2f}")  # fmt: skip
    print(f"bound {BOUND_US:g} us per sample: " + ("met" if all(r["within_bound"] for r in rows) else "NOT met"))
    return 0


def _timed(box, queries: np.ndarray) -> float:
    t = time.perf_counter()
    box.evaluate_many(queries)
    return (time.perf_counter() - t) / queries.shape[0]


def _timed_single(box, queries: np.ndarray) -> float:
    t = time.perf_counter()
    for x, v in queries:
        box.evaluate(x, v)
    return (time.perf_counter() - t) / queries.shape[0]


if __name__ == "__main__":
    sys.exit(main())
