"""Where do the models err on a reference? Run it on the simulated stage and list its worst contour samples.

Usage: python scripts/model_error.py REF.npz|REF.csv PART.svg [--models DIR] [--seed 0] [--top 8] [--json]

For an optimized reference (``precomp optimize PART --amax A -o REF.npz``) the measured L∞ is often set by one
sample where the ANNs mispredict the machine; the optimizer cannot see that. This runs REF on the simulated
machine the models were made for (seed ``--seed``), predicts each axis with the ANNs of ``--models`` (default: the
shipped ones) from the setpoints the loop received, and prints, for the ``--top`` samples of largest contour
deviation, the time, the deviation, each axis's model error (measured − predicted) and the reference velocity. The
part is placed as ``precomp optimize`` places it (on the workspace's centre). Units: µm, mm/s, s.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from precomp.errors import PrecompError  # noqa: E402


def model_error(ref_path: str, part: str, models_dir: str | None, seed: int, top: int) -> dict[str, Any]:
    """The worst contour samples of REF run on the stage, with each axis's ANN error there (µm)."""
    from precomp.cli._common import resolve_part
    from precomp.evaluate import evaluate_run
    from precomp.ident.bundle import ModelBundle
    from precomp.machine import setpoints
    from precomp.trajectory import load

    machine, models = ModelBundle.load_with_machine(models_dir)  # the machine the models were made for
    ref = load(ref_path)
    run = machine.run(ref, seed=seed)
    deviation_um = evaluate_run(run.output, resolve_part(part), limits=machine.limits).closest.distance_m * 1e6
    predicted = models.predict(setpoints(run))["ann"]
    error_um = (run.output.r - predicted) * 1e6
    velocity_mm_s = np.gradient(ref.r, axis=0) * ref.rate_hz * 1e3
    worst = np.argsort(deviation_um)[::-1][:top]

    def per_axis(values: np.ndarray, digits: int = 3) -> dict[str, float]:
        return dict(zip(machine.axes, values.round(digits).tolist(), strict=True))

    return {
        "reference": ref_path,
        "model_error_std_um": per_axis(error_um.std(axis=0)),
        "model_error_max_um": per_axis(np.abs(error_um).max(axis=0)),
        "worst": [
            {
                "t_s": round(float(k / ref.rate_hz + ref.t0_s), 4),
                "deviation_um": round(float(deviation_um[k]), 3),
                "model_error_um": per_axis(error_um[k]),
                "reference_velocity_mm_s": per_axis(velocity_mm_s[k], 2),
            }
            for k in worst
        ],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reference", help="reference trajectory file (.npz or .csv, 400 Hz)")
    ap.add_argument("part", help="SVG part (a path or a bundled name, e.g. letter_r.svg)")
    ap.add_argument("--models", default=None, help="model folder (default: the shipped models)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the machine run")
    ap.add_argument("--top", type=int, default=8, help="how many of the worst samples to list")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    try:
        out = model_error(args.reference, args.part, args.models, args.seed, args.top)
    except PrecompError as exc:
        print(f"model_error: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
        return 0
    std, mx = out["model_error_std_um"], out["model_error_max_um"]
    stats = ", ".join(f"{a} {std[a]:.2f} / {mx[a]:.1f}" for a in std)
    print(f"ANN error (measured - predicted), std / max µm: {stats}")
    for w in out["worst"]:
        err = "  ".join(f"{a} {e:+6.1f}" for a, e in w["model_error_um"].items())
        vel = ", ".join(f"{v:+.1f}" for v in w["reference_velocity_mm_s"].values())
        print(
            f"t = {w['t_s']:.4f} s  deviation {w['deviation_um']:5.1f} µm  ANN error {err} µm  "
            f"ref velocity ({vel}) mm/s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
