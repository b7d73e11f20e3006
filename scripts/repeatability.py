"""Run-to-run repeatability of each bundled simulated XY machine: one reference, several seeds.

Usage: python scripts/repeatability.py [--part letter_r] [--time-s 3.0] [--seeds 5] [--json]

The part's constant-speed baseline (``--time-s`` seconds for one lap) runs on every bundled ``simulated_stage``
machine with seeds 0..N-1; for each seed, the RMS over samples and axes of its measured output minus the mean
output of all seeds, in µm. Prints one line per machine (the range over seeds), or one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def repeatability(machine_name: str, part: str, time_s: float, seeds: int) -> list[float]:
    """Each seed's RMS deviation from the seeds' mean output, µm."""
    from precomp.geometry import bundled_geometry, load_part
    from precomp.machine import load_machine
    from precomp.trajectory import baseline

    machine = load_machine(machine_name)
    contour = load_part(bundled_geometry(part), limits=machine.limits).outer
    ref = baseline(contour, time_s)
    outputs = np.array([machine.run(ref, seed=s).measured for s in range(seeds)])
    mean = outputs.mean(axis=0)
    return [float(np.sqrt(np.mean((y - mean) ** 2)) * 1e6) for y in outputs]


def main() -> None:
    from precomp.machine.presets import bundled_presets, load_preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", default="letter_r", help="bundled part (default letter_r)")
    ap.add_argument("--time-s", type=float, default=3.0, help="the baseline's lap time, s (default 3)")
    ap.add_argument("--seeds", type=int, default=5, help="machine seeds (default 5)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    names = [n for n in bundled_presets() if load_preset(n)["machine"]["kind"] == "simulated_stage"]
    result = {n: repeatability(n, args.part, args.time_s, args.seeds) for n in names}
    if args.json:
        print(json.dumps({"part": args.part, "time_s": args.time_s, "seeds": args.seeds, "rms_um": result}))
        return
    for name, values in result.items():
        print(f"{name:20s} {min(values):.2f}–{max(values):.2f} µm RMS over {args.seeds} seeds")


if __name__ == "__main__":
    main()
