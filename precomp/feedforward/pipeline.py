"""Design → run for the robust inversion-based feedforward, one call each (identification: part A's modules).

``design`` synthesises (or loads a cached) :class:`~precomp.feedforward.robust.Design`; ``compare_scurve`` runs the
baseline, exact and robust feedforward on the §V-D S-curve and returns mae/max in µm.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from precomp.feedforward import inverse as inv
from precomp.feedforward import robust
from precomp.feedforward.scurve import scurve


def design(
    loop: robust.FeedDriveLoop,
    path: str | Path | None = None,
    config: dict[str, Any] | None = None,
    progress: bool = False,
) -> robust.Design:
    """The robust design for ``loop`` with the configured weights; reuses ``path`` if it holds the same problem."""
    cfg = config if config is not None else robust.load_config()
    weights = robust.Weights.from_config(cfg["weights"])
    if path is not None and Path(path).is_file():
        cached = robust.Design.load(path)
        if cached.loop == loop and cached.weights == weights:
            return cached
    result = robust.synthesize(loop, weights, cfg["synthesis"], progress=progress)
    if path is not None:
        result.save(path)
    return result


def compare_scurve(
    machine: Any,
    result: robust.Design,
    model: inv.DisturbanceModel | None = None,
    seed: int = 0,
    config: dict[str, Any] | None = None,
) -> dict[str, dict[str, float]]:
    """Baseline, exact and robust feedforward on the configured S-curve: {"baseline"|"exact"|"robust": mae/max µm}."""
    cfg = config if config is not None else robust.load_config()
    rc, impl = cfg["reference"], cfg["implementation"]
    move = scurve(rc["start_m"], rc["end_m"], rc["v_max_m_s"], rc["a_max_m_s2"], rc["j_max_m_s3"])
    ref = move.trajectory(rc["rate_hz"], rc["dwell_s"])
    der = move.sample(ref.t - rc["dwell_s"])
    exact = inv.exact_gains(result.loop.omega0, result.loop.damping)
    signals = {
        "baseline": None,
        "exact": inv.feedforward(ref, exact, exact, model, der),
        "robust": inv.feedforward(
            ref, result.track, result.dist, model, der, impl["tracking_lag"], impl["disturbance_forward_backward"]
        ),
    }
    out = {}
    for name, u in signals.items():
        e = (machine.run(ref, seed=seed, velocity_feedforward=u).measured[:, 0] - ref.r[:, 0]) * 1e6
        out[name] = {"mae_um": float(np.mean(np.abs(e))), "max_um": float(np.max(np.abs(e)))}
    return out
