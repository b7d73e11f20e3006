"""Time and memory of the closed-loop LTI identification on an hour of synthetic two-axis data.

Synthetic data: a known 4-state 2x2 closed loop (15 Hz and 25 Hz modes, cross-coupled, DC gain I)
driven by random smooth references in runs of different lengths, 1 um white measurement noise.
Prints one JSON line: samples, fit time, peak memory (tracemalloc during the fit, and the whole
process' peak RSS, an upper bound that includes the data), eigenvalue error, RMS errors.

    OPENBLAS_NUM_THREADS=1 python scripts/bench_identify.py [--minutes 60] [--rate-hz 400] [--no-refine]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
import tracemalloc

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.signal import butter, lfilter  # noqa: E402

from precomp.ident.lti import LTIModel, SubspaceIdentifier, c2d, example_system  # noqa: E402


def synthetic_runs(
    model: LTIModel, total: int, rate_hz: float, noise_m: float, seed: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Runs of 10 to 60 s (random lengths) totalling ``total`` samples: smoothed noise around a random offset."""
    rng = np.random.default_rng(seed)
    b, a = butter(2, 8.0 / (rate_hz / 2))  # references band-limited to 8 Hz
    runs = []
    left = total
    while left > 0:
        n = min(left, int(rng.uniform(10, 60) * rate_hz))
        u = lfilter(b, a, rng.normal(size=(n, 2)), axis=0) * 0.05 + rng.uniform(-0.1, 0.1, size=2)
        y = model.simulate(u, rate_hz) + rng.normal(size=(n, 2)) * noise_m
        runs.append((u, y))
        left -= n
    return runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="minutes of data (default 60)")
    ap.add_argument("--rate-hz", type=float, default=400.0, help="sample rate (default 400)")
    ap.add_argument(
        "--refine", action=argparse.BooleanOptionalAction, default=True, help="output-error refinement (default on)"
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    true = example_system()
    total = int(args.minutes * 60 * args.rate_hz)
    runs = synthetic_runs(true, total, args.rate_hz, 1e-6, args.seed)
    tracemalloc.start()
    t0 = time.perf_counter()
    ident = SubspaceIdentifier(refine=args.refine)
    model = ident.fit(runs, dt_s=1 / args.rate_hz)
    fit_s = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dt = 1 / args.rate_hz
    lam_true = np.sort_complex(np.linalg.eigvals(c2d(true.A, true.B, dt)[0]))
    lam = np.sort_complex(np.linalg.eigvals(c2d(model.A, model.B, dt)[0]))
    out = {
        "samples": total,
        "runs": len(runs),
        "rate_hz": args.rate_hz,
        "refine": args.refine,
        "fit_s": round(fit_s, 2),
        "timing_s": {k: round(v, 2) for k, v in ident.timing_.items()},
        "peak_traced_mb": round(peak / 2**20, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "data_mb": round(sum(u.nbytes + y.nbytes for u, y in runs) / 2**20, 1),
        "eig_error_discrete": float(np.max(np.abs(lam - lam_true))),
        "rms_um": {k: round(v["rms_um"], 3) for k, v in model.report["fit"].items()},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
