"""Time the exact contour deviation: M output samples against a K-segment contour (median of several runs).

Usage: python scripts/bench_metrics.py [--samples 100000] [--segments 10000] [--runs 5]

The contour is a circle of radius 50 mm drawn with K segments; the output points
lie on it with 50 µm (1 sigma) radial noise. Each run includes building the
segment index. A "far" case (points spread uniformly over the workspace square
around the circle) shows the slower, still exact path for points far from the contour.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from precomp.metrics import deviation  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--segments", type=int, default=10_000)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()

    radius = 0.05
    th = np.arange(args.segments) * (2 * np.pi / args.segments)
    contour = radius * np.c_[np.cos(th), np.sin(th)]
    rng = np.random.default_rng(0)
    phi = rng.uniform(0, 2 * np.pi, args.samples)
    near = (radius + rng.normal(0, 50e-6, args.samples))[:, None] * np.c_[np.cos(phi), np.sin(phi)]
    far = rng.uniform(-0.19, 0.19, (args.samples, 2))
    deviation(near[:10], contour)  # warm-up: imports
    for name, pts in (("near (50 um noise)", near), ("far (uniform over workspace)", far)):
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            deviation(pts, contour)
            times.append(time.perf_counter() - t0)
        print(
            f"{name}: {args.samples} samples x {args.segments} segments: median {statistics.median(times):.3f} s "
            f"(min {min(times):.3f} s, max {max(times):.3f} s, {args.runs} runs)"
        )


if __name__ == "__main__":
    main()
