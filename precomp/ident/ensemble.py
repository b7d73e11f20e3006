"""Several ANNs of one axis as one sequence model: their mean prediction, and their spread.

Networks trained on the same data from other seeds differ a little in what they learned, so the mean of a few
predicts somewhat better than one, and the optimizer, which seeks the reference whose prediction is best, finds
less of one network's error to exploit; where the data leave all of them wrong they are wrong together
(measured: docs/identification.md "Ensembles"). :class:`EnsembleAxisModel` has the interface stage 2 and the ILC
use (:class:`precomp.optimize.stage2.SequenceModel` with the band Jacobian), so the optimizer takes it as it takes
one :class:`~precomp.ident.ann.AxisModel`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from precomp.errors import PrecompError
from precomp.ident.ann import AxisModel, band_to_dense


class EnsembleAxisModel:
    """The mean of ``members`` (AxisModels of one axis with one history, lag and reference rate).

    ``predict`` and ``jacobian`` are the members' means (m, m/m); ``spread`` their standard deviation (m).
    ``validation_``, ``meta``, ``periodic`` and ``normalisation`` are the first member's.
    """

    def __init__(self, members: Sequence[AxisModel]) -> None:
        if not members:
            raise PrecompError("an ensemble needs at least one model")
        first = members[0]
        for m in members[1:]:
            if (m.history, m.lag, m.rate_hz) != (first.history, first.lag, first.rate_hz):
                raise PrecompError(
                    "the ensemble's models differ in history, lag or reference rate "
                    f"({m.history}, {m.lag}, {m.rate_hz:g} Hz against {first.history}, {first.lag}, "
                    f"{first.rate_hz:g} Hz)"
                )
        self.members = tuple(members)
        self.history, self.lag, self.rate_hz = first.history, first.lag, first.rate_hz

    def __getattr__(self, name: str) -> Any:
        # descriptive attributes (validation_, meta, periodic, normalisation, config, ...) are the first member's
        if name in ("validation_", "meta", "periodic", "normalisation", "config", "device"):
            return getattr(self.members[0], name)
        raise AttributeError(name)

    def __len__(self) -> int:
        return len(self.members)

    def windows(self, reference_1d: np.ndarray) -> np.ndarray:
        """The input windows (N × history, m) of a reference (N,), m: every member's."""
        return self.members[0].windows(reference_1d)

    def predict_windows(self, windows_m: np.ndarray) -> np.ndarray:
        """Mean prediction (M,), m, of windows (M × history), m."""
        return np.mean([m.predict_windows(windows_m) for m in self.members], axis=0)

    def predict(self, reference_1d: np.ndarray) -> np.ndarray:
        """Mean predicted positions (N,), m, of a reference of this axis (N,), m."""
        return self.predict_windows(self.windows(reference_1d))

    def spread(self, reference_1d: np.ndarray) -> np.ndarray:
        """The members' standard deviation (N,), m, per sample (it ranks samples by doubt but is far below the error
        where all members are wrong: docs/identification.md "Ensembles")."""
        w = self.windows(reference_1d)
        return np.std([m.predict_windows(w) for m in self.members], axis=0)

    def jacobian_windows(self, windows_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean outputs (M,) and mean gradients (M × history) over the members (see AxisModel)."""
        outs, grads = zip(*(m.jacobian_windows(windows_m) for m in self.members), strict=True)
        return np.mean(outs, axis=0), np.mean(grads, axis=0)

    def jacobian(self, reference_1d: np.ndarray, dense: bool = True) -> np.ndarray:
        """d predict / d r (see :meth:`AxisModel.jacobian`): dense N × N, or the band N × history."""
        _, band = self.jacobian_windows(self.windows(reference_1d))
        return band if not dense else band_to_dense(band, self.lag)
