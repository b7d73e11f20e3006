#!/usr/bin/env python
"""The figures that tie the simulated stage to the paper (issue 3, "Done when").

- ``repeatability_um`` {"x", "y"}: the letter-r baseline (0.807 s) run with seeds 0..9; for each axis the
  standard deviation across the 10 runs at every sample, then the RMS of that over the samples (µm).
- ``letter_r_0807_linf_um``: L∞ contour deviation (µm) of the baseline of ``geometries/letter_r.svg``
  (contour 0) traced in 0.807 s, seed 0.
- ``letters_81s_l2_um``: the four letters u, r, c, h traced at one speed with a total time of 8.1 s (time split
  in proportion to the perimeters), mean of their L2 deviations (µm), seed 0.
- ``effects``: for each physical effect, the letter-r L∞/L2 with that effect switched off alone (seed 0), their
  change, and the RMS (over samples) distance between the measured paths with and without the effect (µm).

Usage: ``scripts/calibrate_sim.py [--json] [--machine NAME] [--no-effects]``; prints one JSON object with
``--json``, a table otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LETTERS = ("u", "r", "c", "h")
RATE_HZ = 400.0


def _contour(letter: str):
    from precomp.geometry import load_part

    return load_part(ROOT / "geometries" / f"letter_{letter}.svg").contours[0]


def _run_metrics(machine, contour, time_s: float, seed: int = 0):
    """The run of the baseline of ``contour`` traced in ``time_s`` and its (L1, L2, L∞) in µm."""
    from precomp.metrics import l1_l2_linf
    from precomp.trajectory import baseline

    run = machine.run(baseline(contour, time_s, RATE_HZ), seed)
    m = l1_l2_linf(run.output, [contour], time_s)
    return run, (m.l1_m * 1e6, m.l2_m * 1e6, m.linf_m * 1e6)


def _metrics(machine, contour, time_s: float, seed: int = 0) -> tuple[float, float, float]:
    """(L1, L2, L∞) in µm of the baseline of ``contour`` traced in ``time_s``."""
    return _run_metrics(machine, contour, time_s, seed)[1]


def repeatability_um(machine, contour, time_s: float, seeds: range) -> dict[str, float]:
    """RMS over samples of the across-run standard deviation (µm), per axis."""
    from precomp.trajectory import baseline

    ref = baseline(contour, time_s, RATE_HZ)
    runs = np.stack([machine.run(ref, s).measured for s in seeds])
    std = runs.std(axis=0, ddof=1)
    rms = np.sqrt((std**2).mean(axis=0)) * 1e6
    return {a: float(v) for a, v in zip(machine.axes, rms, strict=True)}


def calibrate(preset: str, effects: bool = True) -> dict:
    """All figures as one dict (see the module docstring)."""
    from precomp.machine import load_machine
    from precomp.machine.simulated_stage import EFFECTS, preset_without

    machine = load_machine(preset)
    r = _contour("r")
    out: dict = {"machine": machine.name, "preset_hash": machine.preset_hash}
    out["repeatability_um"] = repeatability_um(machine, r, 0.807, range(10))
    base_run, (l1, l2, linf) = _run_metrics(machine, r, 0.807)
    out["letter_r_0807_linf_um"] = linf
    out["letter_r_0807_l2_um"] = l2
    contours = {k: _contour(k) for k in LETTERS}
    total = sum(c.length for c in contours.values())
    per_letter = {k: _metrics(machine, c, 8.1 * c.length / total)[1] for k, c in contours.items()}
    out["letters_81s_l2_um"] = float(np.mean(list(per_letter.values())))
    out["letters_81s_l2_um_each"] = per_letter
    out["letters_81s_speed_m_s"] = total / 8.1
    if effects:
        table = {}
        for name in EFFECTS:
            m_off = load_machine(preset_without(machine.preset, name))
            run_off, (_, l2_off, linf_off) = _run_metrics(m_off, r, 0.807)
            change = np.sqrt(np.mean(np.sum((run_off.measured - base_run.measured) ** 2, axis=1))) * 1e6
            table[name] = {
                "linf_um": linf_off,
                "l2_um": l2_off,
                "delta_linf_um": linf_off - linf,
                "delta_l2_um": l2_off - l2,
                "rms_output_change_um": float(change),
            }
        out["effects"] = table
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--machine", default="xy_linear_motor", help="machine: a bundled name or a TOML file")
    parser.add_argument("--no-effects", action="store_true", help="skip the effect-by-effect table")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    res = calibrate(args.machine, effects=not args.no_effects)
    if args.json:
        print(json.dumps(res))
        return 0
    for key, value in res.items():
        if key == "effects":
            print("effect switched off   L∞ µm   L2 µm   ΔL∞ µm   ΔL2 µm   RMS path change µm")
            for name, row in value.items():
                print(
                    f"  {name:18s} {row['linf_um']:7.1f} {row['l2_um']:7.2f} {row['delta_linf_um']:+8.2f} "
                    f"{row['delta_l2_um']:+8.2f}   {row['rms_output_change_um']:8.2f}"
                )
        else:
            print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
