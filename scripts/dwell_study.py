"""How long must a job rest before each contour? The dwell's effect on the contours traced after a travel move.

Usage: python scripts/dwell_study.py [PART ...] [--amax 1] [--dwells 0,0.05,0.1,0.25,0.5] [--seeds 20] [--json]

For each part (default: the bundled ``letter_a`` and ``word_on``) the contours are optimized once with the shipped
models (``precomp.workflows.job.optimize_job``, nearest order), then joined into one program per dwell
(``precomp.job.assemble``, moves at a_max and the machine's velocity limit, as ``optimize`` plans them) and run on
the default simulated stage with seeds 0..N-1. For every contour after a move: its measured L2 / L∞ minus that of
the same reference run on its own with the same seed, mean over the seeds, in µm (positive: the move before it
costs accuracy). Prints a table, or one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def study(part_name: str, a_max: float, dwells: list[float], seeds: int) -> dict:
    """``{"part", "a_max_m_s2", "seeds", "order", "rows": [{"dwell_s", CONTOUR: {"l2_um", "linf_um"}}]}``."""
    from precomp.geometry import bundled_geometry, load_part
    from precomp.job import assemble
    from precomp.machine import load_machine
    from precomp.metrics import l1_l2_linf
    from precomp.trajectory import Trajectory
    from precomp.workflows.job import optimize_job

    machine = load_machine()
    part = load_part(bundled_geometry(part_name), limits=machine.limits)
    job = optimize_job(part, machine, a_max=a_max, order="nearest")
    refs = [c.reference for c in job.optimized.contours]
    order = job.program.contours
    alone = {
        (k, s): l1_l2_linf(machine.run(ref, seed=s).output, part.contours[k])
        for k, ref in zip(order[1:], refs[1:], strict=True)
        for s in range(seeds)
    }
    rows = []
    for dwell in dwells:
        program = assemble(refs, machine.limits, machine.limits.velocity_m_s, a_max, dwell_s=dwell, contours=order)
        runs = [machine.run(program.trajectory, seed=s) for s in range(seeds)]
        row: dict = {"dwell_s": dwell}
        for seg in program.contour_segments[1:]:
            contour = part.contours[seg.contour]
            diff = np.array(
                [
                    _norms(l1_l2_linf(Trajectory(run.measured[seg.start : seg.stop], program.rate_hz), contour))
                    - _norms(alone[(seg.contour, s)])
                    for s, run in enumerate(runs)
                ]
            ).mean(axis=0)
            row[contour.name] = {"l2_um": float(diff[0] * 1e6), "linf_um": float(diff[1] * 1e6)}
        rows.append(row)
    return {"part": part_name, "a_max_m_s2": a_max, "seeds": seeds, "order": order, "rows": rows}


def _norms(metrics) -> np.ndarray:  # noqa: ANN001 - a ContourMetrics
    return np.array([metrics.l2_m, metrics.linf_m])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("parts", nargs="*", default=["letter_a", "word_on"], help="bundled parts of several contours")
    ap.add_argument("--amax", type=float, default=1.0, help="a_max of the optimization and the moves, m/s²")
    ap.add_argument("--dwells", default="0,0.05,0.1,0.25,0.5", help="dwells to try, s, comma-separated")
    ap.add_argument("--seeds", type=int, default=20, help="machine seeds per dwell")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    dwells = [float(d) for d in args.dwells.split(",")]
    results = [study(p, args.amax, dwells, args.seeds) for p in args.parts]
    if args.json:
        print(json.dumps({"command": "python scripts/dwell_study.py", "parts": results}))
        return
    for res in results:
        print(f"{res['part']} (a_max {res['a_max_m_s2']:g}, {res['seeds']} seeds, order {res['order']}):")
        for row in res["rows"]:
            cells = "  ".join(f"{k}: {v['l2_um']:+.2f} / {v['linf_um']:+.1f}" for k, v in row.items() if k != "dwell_s")
            print(f"  dwell {row['dwell_s']:g} s  {cells}  (L2 / L∞ µm against the contour run alone)")


if __name__ == "__main__":
    main()
