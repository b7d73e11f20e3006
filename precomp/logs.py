"""Runs on disk: one MCAP file per run (see the README's "Files" section).

The :class:`Run` type is defined here because it is what logs hold; the MCAP
writer/reader and foreign-log import live here too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from precomp.trajectory import Trajectory


@dataclass
class Run:
    """A reference and the position measured while the machine followed it, on one time grid.

    ``reference`` holds the commanded setpoints (N × axes, m) and the grid;
    ``measured`` is N × axes, m, sampled at the reference's sample times;
    ``limiter`` is N booleans, True where the machine's setpoint limiter was active;
    ``meta`` holds provenance (machine preset name and hash, seed, precomp version, ...);
    ``source`` is an optional attachment (file name, bytes), e.g. the SVG of the part.
    """

    reference: Trajectory
    measured: np.ndarray
    limiter: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    source: tuple[str, bytes] | None = None

    def __post_init__(self) -> None:
        self.measured = np.asarray(self.measured, dtype=float).reshape(self.reference.r.shape)
        self.limiter = np.asarray(self.limiter, dtype=bool).reshape(self.reference.n)

    @property
    def output(self) -> Trajectory:
        """The measured positions as a trajectory on the same grid."""
        return Trajectory(self.measured, self.reference.rate_hz, self.reference.t0_s, self.reference.axes)
