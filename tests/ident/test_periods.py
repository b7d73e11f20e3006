"""The periods of position-periodic forces, estimated from data where the machine file gives none."""

from __future__ import annotations

import numpy as np
import pytest

from precomp.ident.periods import estimate_periods

RATE = 400.0


def sweeps(seed: int, n_runs: int = 6, n: int = 4000) -> list[np.ndarray]:
    """Smooth back-and-forth references over ±80 mm (m), random speeds."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    return [0.08 * np.sin(2 * np.pi * rng.uniform(0.1, 0.4) * t + rng.uniform(0, 6)) for _ in range(n_runs)]


def lag(r: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """A first-order lag (20 Hz) of the reference, plus ``extra`` (m), as a stand-in closed loop."""
    a = np.exp(-2 * np.pi * 20.0 / RATE)
    y = np.empty_like(r)
    y[0] = r[0]
    for k in range(1, r.size):
        y[k] = a * y[k - 1] + (1 - a) * r[k - 1]
    return y + extra


def test_a_cogging_line_is_found_at_its_period() -> None:
    rng = np.random.default_rng(1)
    series = []
    for r in sweeps(0):
        cogging = 3e-6 * np.sin(2 * np.pi * r / 0.0037)
        series.append((r, lag(r, cogging + 2e-6 * rng.standard_normal(r.size))))
    found = estimate_periods(series, RATE)
    assert found.position_m == pytest.approx((0.0037,), rel=0.005)
    assert found.position_share[0] > 0.01 and "3.7 mm" in found.describe()


def test_noise_and_a_smooth_position_force_give_no_line() -> None:
    rng = np.random.default_rng(2)
    series = []
    for r in sweeps(3):
        cable = 40.0 * r**2 * 1e-3  # a slowly varying force of the position, not periodic
        series.append((r, lag(r, cable + 2e-6 * rng.standard_normal(r.size))))
    found = estimate_periods(series, RATE)
    assert found.position_m == () and found.force_m == ()
