"""What the ANN's fixed linear part carries: its validation error per axis with and without the friction-direction
features (no MLP trained; seconds per axis).

Usage: python scripts/linear_part.py DATA_DIR [--direction-velocity-mm-s 1,10] [--json]

Reads the MCAP runs of DATA_DIR (``precomp collect``, ``precomp learn``'s ``data/``), fits the linear part as
``precomp train`` does (FIR, intercept, the machine file's periodic features, and the direction features of
:class:`precomp.ident.ann.DirectionFeatures`) on the training split and prints its error on the validation split,
once with ann.toml's direction velocities (or those given) and once with none.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    from precomp.ident.ann import AxisModel, load_defaults, read_runs
    from precomp.ident.io import expand_data_paths

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="folder of MCAP runs")
    ap.add_argument(
        "--direction-velocity-mm-s",
        default=None,
        help="smoothing velocities of the direction features, mm/s, comma-separated (default: ann.toml's)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    velocities = (
        [float(v) * 1e-3 for v in args.direction_velocity_mm_s.split(",")]
        if args.direction_velocity_mm_s
        else list(load_defaults().model.direction_velocity_m_s)
    )
    runs = read_runs(expand_data_paths([args.data]), progress=False)
    out: dict[str, dict] = {}
    for axis in runs[0].reference.axes:
        out[axis] = {
            label: AxisModel(direction_velocity_m_s=v, progress=False).linear_validation(runs, axis)
            for label, v in (("without", []), ("with", velocities))
        }
    if args.json:
        print(json.dumps({"data": args.data, "direction_velocity_m_s": velocities, "axes": out}))
        return
    print(f"{args.data}: linear part's validation std, um (direction features at {velocities} m/s)")
    for axis, row in out.items():
        print(f"  {axis}: without {row['without']['std_um']:.2f}, with {row['with']['std_um']:.2f}")


if __name__ == "__main__":
    main()
