"""The periods of a machine's position-periodic motor forces, estimated from identification data.

Where the machine file says nothing of its motors, the periods of the ANN's periodic features
(:class:`precomp.ident.ann.PeriodicFeatures`) come from the data: the linear part's residual (the measured position
minus a least-squares FIR prediction from the reference) is searched, period by period over a log-spaced grid, for
the share of its variance that a sinusoid of the position explains (cogging: ``sin, cos(2π r / λ)``) or one in
proportion to the acceleration (force ripple: ``a · sin, a · cos(2π r / λ)``): SciPy's generalised Lomb-Scargle
periodogram of the residual against position, with the acceleration as weight for the ripple. A period is kept
where it is a line: far above its neighbours in period and above the grid's median. All lengths in m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: what the search looks at: FIR taps (every ``FIR_STRIDE``-th of the last ``FIR_TAPS * FIR_STRIDE`` samples)
FIR_TAPS, FIR_STRIDE = 40, 5
#: the period grid: log-spaced from 1 mm to 60 mm
GRID_M = np.geomspace(1e-3, 60e-3, 400)
#: samples used at most (a seeded subsample of the data's windows), enough to resolve a few-% share
MAX_SAMPLES = 200_000


@dataclass(frozen=True)
class PeriodEstimate:
    """Periods found (m) for position-only forces (``position_m``) and force ripple (``force_m``), each with the share
    of the linear residual's variance it explains, and the grid's median share (the noise level)."""

    position_m: tuple[float, ...]
    force_m: tuple[float, ...]
    position_share: tuple[float, ...]
    force_share: tuple[float, ...]
    median_share: float

    def describe(self) -> str:
        """One line: the periods in mm with their shares in %."""

        def shown(periods: tuple[float, ...], shares: tuple[float, ...]) -> str:
            return ", ".join(f"{p * 1e3:.3g} mm ({s * 100:.1f} %)" for p, s in zip(periods, shares, strict=True))

        return (
            f"estimated from the data: position {shown(self.position_m, self.position_share) or 'none'}; "
            f"force ripple {shown(self.force_m, self.force_share) or 'none'}"
        )


def estimate_periods(
    series: Sequence[tuple[np.ndarray, np.ndarray]],
    rate_hz: float,
    seed: int = 0,
    prominence: float = 5.0,
    above_median: float = 5.0,
    most: int = 1,
) -> PeriodEstimate:
    """The periods of ``series`` ((reference, measured) pairs of one axis, m, at ``rate_hz``); see the module.

    A period is a line of the periodogram: its share stands ``prominence`` times above every share 5–15 % away
    in period (a motor's force repeats at one exact period over the whole travel; a slowly varying force of the
    position, a cable's, spreads over a band) and ``above_median`` times above the grid's median. At most ``most``
    of each kind, strongest first, each refined between its grid neighbours.
    """
    r, e, a = _residual(series, rate_hz, seed)
    spread = float(np.ptp(r)) if r.size else 0.0
    grid = GRID_M[GRID_M < spread / 3]  # a period must repeat a few times over the positions seen
    position = _shares(r, e, None, grid)
    force = _shares(r, e, a, grid)
    median = float(np.median(np.concatenate([position, force]))) if grid.size else 0.0
    pos = _lines(grid, position, median, prominence, above_median, most)
    frc = _lines(grid, force, median, prominence, above_median, most)
    pos = [_refined(r, e, None, grid, i) for i in pos]
    frc = [_refined(r, e, a, grid, i) for i in frc]
    return PeriodEstimate(
        tuple(p for p, _ in pos), tuple(p for p, _ in frc), tuple(s for _, s in pos), tuple(s for _, s in frc), median
    )


def _residual(
    series: Sequence[tuple[np.ndarray, np.ndarray]], rate_hz: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (m), the FIR fit's residual (m) and the reference's acceleration (m/s²) at a seeded subsample of
    at most ``MAX_SAMPLES`` windows (drawn before the windows are built: an hour of data stays a few MB)."""
    span = FIR_TAPS * FIR_STRIDE
    pairs = [(np.asarray(r, dtype=float), np.asarray(y, dtype=float)) for r, y in series]
    counts = np.array([max(0, r.size - span) for r, _ in pairs])
    if counts.sum() == 0:
        return np.empty(0), np.empty(0), np.empty(0)
    take = np.arange(counts.sum())
    if take.size > MAX_SAMPLES:
        take = np.sort(np.random.default_rng(seed).choice(take.size, MAX_SAMPLES, replace=False))
    run_of = np.searchsorted(np.cumsum(counts), take, side="right")
    rows_r, rows_y, rows_w, rows_a = [], [], [], []
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    for j, (ref, meas) in enumerate(pairs):
        k = take[run_of == j] - starts[j] + span
        if k.size == 0:
            continue
        lags = k[:, None] - FIR_STRIDE * np.arange(FIR_TAPS)[None, :] - 1
        rows_w.append(ref[lags] - ref[k - 1][:, None])
        rows_y.append(meas[k] - ref[k - 1])
        rows_r.append(ref[k - 1])
        rows_a.append((ref[k - 1] - 2 * ref[k - 2] + ref[k - 3]) * rate_hz**2)
    w, y, r, a = (np.concatenate(x) for x in (rows_w, rows_y, rows_r, rows_a))
    x = np.column_stack([w, np.ones(len(w))])
    coef = np.linalg.lstsq(x, y, rcond=None)[0]
    return r, y - x @ coef, a


def _shares(r: np.ndarray, e: np.ndarray, weight: np.ndarray | None, grid: np.ndarray) -> np.ndarray:
    """For each period λ of ``grid``: the share of ``e``'s variance that ``weight · (s sin + c cos)(2π r / λ)``
    explains (least squares in s, c; ``weight`` 1 when None). SciPy's generalised Lomb-Scargle periodogram, which
    fits ``y ≈ s sin + c cos`` with per-sample weights: ``e / weight`` with weights ``weight²`` is the same fit."""
    from scipy.signal import lombscargle

    if r.size == 0 or grid.size == 0 or not np.any(e):
        return np.zeros(grid.size)
    if weight is None:
        y, w = e, None
    else:
        usable = np.abs(weight) > 1e-12
        y = np.where(usable, e / np.where(usable, weight, 1.0), 0.0)
        w = np.where(usable, weight**2, 0.0)
    return np.asarray(lombscargle(r, y, 2 * np.pi / grid, normalize=True, weights=w), dtype=float)


def _lines(grid: np.ndarray, share: np.ndarray, median: float, prominence: float, above: float, most: int) -> list:
    """Grid indices of the strongest lines (see :func:`estimate_periods`), at most ``most``."""
    logs = np.log(grid)
    found = []
    for i in np.argsort(-share):
        if len(found) == most or share[i] < above * median:
            break
        near = (np.abs(logs - logs[i]) > np.log(1.05)) & (np.abs(logs - logs[i]) < np.log(1.15))
        if near.any() and share[i] >= prominence * share[near].max():
            found.append(int(i))
    return found


def _refined(r: np.ndarray, e: np.ndarray, weight: np.ndarray | None, grid: np.ndarray, i: int) -> tuple[float, float]:
    """The period between grid points ``i - 1`` and ``i + 1`` whose share is largest (41 points), and that share."""
    fine = np.geomspace(grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)], 41)
    shares = _shares(r, e, weight, fine)
    k = int(np.argmax(shares))
    return float(fine[k]), float(shares[k])
