"""The periods of position-periodic motor forces that precomp.ident.periods finds in a data set, per axis.

Usage: python scripts/estimate_periods.py DATA_DIR [--json]

Reads the MCAP runs of DATA_DIR (``precomp collect`` or ``precomp import --plan``), takes the setpoints the loop
received and the measured position per axis, and prints what :func:`precomp.ident.periods.estimate_periods` finds,
with the periods the machine file gives (if it gives any) beside them for comparison.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    from precomp.ident.ann import read_runs
    from precomp.ident.io import expand_data_paths
    from precomp.ident.periods import estimate_periods
    from precomp.machine import setpoints
    from precomp.machine.presets import motor_periods

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="folder of MCAP runs")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    runs = read_runs(expand_data_paths([args.data]), progress=False)
    preset = runs[0].meta.get("preset")
    given = motor_periods(preset) if isinstance(preset, dict) else None
    out = {}
    for j, axis in enumerate(runs[0].reference.axes):
        found = estimate_periods([(setpoints(r)[:, j], r.measured[:, j]) for r in runs], runs[0].reference.rate_hz)
        out[axis] = {
            "estimated": {"position_m": found.position_m, "force_m": found.force_m, "describe": found.describe()},
            "machine_file": None if given is None else {k: v[j] for k, v in given.items()},
        }
    if args.json:
        print(json.dumps({"data": args.data, "axes": out}))
        return
    for axis, row in out.items():
        print(f"{axis}: {row['estimated']['describe']}; machine file: {row['machine_file']}")


if __name__ == "__main__":
    main()
