"""Per-axis neural-network models of the closed loop (the paper's §3.2, eq. 4, Fig. 4).

One MLP per axis maps the last ``history`` reference samples of that axis (400 Hz,
500 ms) to the measured position at the next step.

Indexing convention (eq. 4 with ``lag = 1``, the default):

    gamma_i = f(r_{i-h}, ..., r_{i-1}),       i = 0 .. N-1,

i.e. the window for output ``i`` ends ``lag`` samples before ``i`` and does *not* contain
``r_i``; with ``lag = 0`` it is ``r_{i-h+1} .. r_i``. Samples before the start of a reference
are the first sample (the machine rests there before it moves), so every sample of a run
has an output, including ``i = 0``.

Normalisation (``"relative"``: position invariant; the default is ``ann.toml``'s): the network sees
``(window - window[-1] - in_offset) / in_scale`` (per input) and predicts
``(gamma_i - window[-1] - out_offset) / out_scale``; ``"linear"`` is relative too and
subtracts, besides, a least-squares linear prediction ``lin_w · (window - window[-1]) + lin_b``
fitted to the training windows before training, so the MLP learns only what a linear FIR model
of the window cannot (the nonlinear part); with :class:`PeriodicFeatures` that linear part also holds
position-periodic motor forces (cogging, force ripple), which a relative-input network cannot locate, and with
:class:`DirectionFeatures` the direction-dependent friction and cable drag;
``"linear_position"`` is ``"linear"`` with the absolute position in the newest input (position-dependent
forces); ``"increments"`` is ``"linear"`` with the window's sample-to-sample increments (standardised) as the
MLP's inputs instead of its relative positions: the same information, but a corner or a velocity step is a step in
the inputs rather than a kink, which the MLP resolves better; ``"absolute"`` standardises the plain positions.
The normalisation lives inside the torch module, so :meth:`AxisModel.predict`
and :meth:`AxisModel.jacobian` are in metres and include it.

torch is imported only inside functions: ``import precomp.ident.ann`` stays cheap.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import io
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from precomp import _config
from precomp._files import atomic_write
from precomp._workers import worker_pool
from precomp.errors import PrecompError
from precomp.ident.io import check_machine, machine_of_runs, model_metadata, read_metadata, write_metadata
from precomp.ident.periods import estimate_periods
from precomp.logs import read_run
from precomp.machine import setpoints
from precomp.machine.presets import motor_periods
from precomp.trajectory import DEFAULT_RATE_HZ

if TYPE_CHECKING:
    from precomp.logs import Run

CONFIG_PATH = Path(__file__).with_name("ann.toml")
FILE_FORMAT = "precomp.ann"
FILE_VERSION = 1
NORMALISATIONS = ("relative", "linear", "linear_position", "increments", "absolute")


@dataclass(frozen=True)
class ANNModelSettings:
    """``ann.toml [model]``: the network, its inputs, the periodic and direction features (keys documented there).

    The reference rate is not among them: a model is made at the package's
    :data:`~precomp.trajectory.DEFAULT_RATE_HZ` unless its constructor is given another ``rate_hz``.
    """

    hidden: tuple[int, ...]
    history: int
    lag: int
    leaky_slope: float
    normalisation: str
    periodic_from: str
    periodic_position_m: tuple[float, ...]
    periodic_force_m: tuple[float, ...]
    periodic_taps: int
    periodic_stride: int
    direction_velocity_m_s: tuple[float, ...]


@dataclass(frozen=True)
class ANNTrainingSettings:
    """``ann.toml [training]``: the optimiser, early stopping, the validation split and the data (SI units)."""

    lr: float
    lr_final_ratio: float
    warmup_fraction: float
    epochs: int
    batch_size: int
    patience: int
    val_fraction: float
    seed: int
    threads: int
    max_time_s: float
    limited_setpoints: bool
    hard_weight_max: float
    stats_samples: int


@dataclass(frozen=True)
class ANNSettings:
    """All of ``ann.toml``: the defaults of :class:`AxisModel`."""

    model: ANNModelSettings
    training: ANNTrainingSettings

    @classmethod
    def load(cls, path: str | os.PathLike = CONFIG_PATH) -> ANNSettings:
        """The settings of ``path`` (default: the package's ``ann.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        m, t = self.model, self.training
        if m.normalisation not in NORMALISATIONS:
            raise PrecompError(
                f"ann.toml: normalisation is one of {', '.join(NORMALISATIONS)}, got {m.normalisation!r}"
            )
        if m.history < 1 or m.lag < 0 or not m.hidden or min(m.hidden) < 1:
            raise PrecompError("ann.toml: need history >= 1, lag >= 0 and hidden layers of at least one unit")
        if t.epochs < 1 or t.batch_size < 1 or not 0 <= t.val_fraction < 1:
            raise PrecompError("ann.toml: need epochs >= 1, batch_size >= 1 and 0 <= val_fraction < 1")


@functools.cache
def _default_settings() -> ANNSettings:
    return ANNSettings.load()


def load_defaults(path: str | os.PathLike | None = None) -> ANNSettings:
    """The defaults of :class:`AxisModel`: the package's ``ann.toml`` (read once), or another file of its layout."""
    return _default_settings() if path is None else ANNSettings.load(path)


# --------------------------------------------------------------------------- periodic features


@dataclass(frozen=True)
class PeriodicFeatures:
    """Position-periodic motor forces as regressors of the fixed linear part ("linear" normalisations).

    A relative-input network cannot know where the axis is, so it cannot learn forces that repeat along
    the track: cogging (period: the magnet pitch, and its harmonics) and force ripple (the pole-pair period,
    in proportion to the motor force, i.e. to the acceleration). The closed loop filters such a force into a
    position error, so each period contributes, for the window samples ``k`` of :meth:`indices`,
    ``sin(2π r_k / λ)`` and ``cos(2π r_k / λ)`` (``position_m``) or ``a_k sin(2π r_k / λ)`` and
    ``a_k cos(2π r_k / λ)`` with the reference's backward-difference acceleration ``a_k`` (m/s², ``force_m``),
    all fitted by least squares together with the FIR part before the MLP is trained.
    ``taps`` samples every ``stride`` samples back from the newest (those with two older samples), at ``rate_hz``.
    """

    position_m: tuple[float, ...] = ()
    force_m: tuple[float, ...] = ()
    taps: int = 40
    stride: int = 2
    rate_hz: float = DEFAULT_RATE_HZ

    def __post_init__(self) -> None:
        if any(not (math.isfinite(p) and p > 0) for p in (*self.position_m, *self.force_m)):
            raise PrecompError(f"periods must be positive lengths in m, got {self.position_m} and {self.force_m}")
        if self.taps < 0 or self.stride < 1:
            raise PrecompError(f"periodic taps must be >= 0 and stride >= 1, got {self.taps} and {self.stride}")

    def indices(self, history: int) -> np.ndarray:
        """Window columns used, oldest first: every ``stride``-th back from the newest, each >= 2."""
        return _tap_indices(history, self.taps, self.stride)

    def count(self, history: int) -> int:
        """Number of features for windows of ``history`` samples."""
        return 2 * (len(self.position_m) + len(self.force_m)) * len(self.indices(history))

    def numpy(self, windows_m: np.ndarray) -> np.ndarray:
        """Features (B × count) of windows (B × history, absolute positions in m), float64."""
        w = np.asarray(windows_m, dtype=float)
        idx = self.indices(w.shape[1])
        r = w[:, idx]
        feats = []
        if self.position_m:
            ph = r[:, None, :] * (2.0 * np.pi / np.asarray(self.position_m))[None, :, None]
            feats += [np.sin(ph), np.cos(ph)]
        if self.force_m:
            acc = (r - 2.0 * w[:, idx - 1] + w[:, idx - 2]) * self.rate_hz**2
            ph = r[:, None, :] * (2.0 * np.pi / np.asarray(self.force_m))[None, :, None]
            feats += [acc[:, None, :] * np.sin(ph), acc[:, None, :] * np.cos(ph)]
        if not feats:
            return np.empty((len(w), 0))
        return np.concatenate([f.reshape(len(w), -1) for f in feats], axis=1)


def _tap_indices(history: int, taps: int, stride: int) -> np.ndarray:
    """Window columns that carry features, oldest first: every ``stride``-th back from the newest, each >= 2
    (the backward differences of a column need the two before it)."""
    idx = history - 1 - stride * np.arange(taps)
    return idx[idx >= 2][::-1].copy()


@dataclass(frozen=True)
class DirectionFeatures:
    """Direction-dependent friction as regressors of the fixed linear part ("linear" normalisations).

    Coulomb friction and a cable carrier's rolling drag push against the motion with a force that changes sign with
    the velocity; the closed loop filters that force into a position error that is linear in it. So, for the window
    samples ``k`` of :meth:`indices` and each smoothing velocity ``v0`` of ``velocity_m_s`` (m/s), the regressors
    ``tanh(v_k / v0)`` with the reference's backward-difference velocity ``v_k`` (m/s), fitted by least squares with
    the FIR part, carry the bulk of the friction's error; the MLP learns what is left (breakaway, pre-sliding).
    Several ``v0`` let the fit shape the sign change (a Stribeck drop, a drag that saturates over mm/s).
    ``taps`` and ``stride`` as :class:`PeriodicFeatures`, at ``rate_hz``. Off by default (``ann.toml``): the MLP
    learns the friction from an hour of data anyway, and the optimizer did worse with them (docs/identification.md).
    """

    velocity_m_s: tuple[float, ...] = ()
    taps: int = 40
    stride: int = 2
    rate_hz: float = DEFAULT_RATE_HZ

    def __post_init__(self) -> None:
        if any(not (math.isfinite(v) and v > 0) for v in self.velocity_m_s):
            raise PrecompError(f"direction features' velocities must be positive, in m/s, got {self.velocity_m_s}")
        if self.taps < 0 or self.stride < 1:
            raise PrecompError(f"direction taps must be >= 0 and stride >= 1, got {self.taps} and {self.stride}")

    def indices(self, history: int) -> np.ndarray:
        """Window columns used, oldest first (as :meth:`PeriodicFeatures.indices`)."""
        return _tap_indices(history, self.taps, self.stride)

    def count(self, history: int) -> int:
        """Number of features for windows of ``history`` samples."""
        return len(self.velocity_m_s) * len(self.indices(history))

    def numpy(self, windows_m: np.ndarray) -> np.ndarray:
        """Features (B × count) of windows (B × history, absolute positions in m), float64."""
        w = np.asarray(windows_m, dtype=float)
        idx = self.indices(w.shape[1])
        if not self.velocity_m_s or not len(idx):
            return np.empty((len(w), 0))
        v = (w[:, idx] - w[:, idx - 1]) * self.rate_hz
        return np.tanh(v[:, None, :] / np.asarray(self.velocity_m_s)[None, :, None]).reshape(len(w), -1)


# --------------------------------------------------------------------------- network


_NET_CLASS: Any = None


def _net_class() -> Any:
    """The ``torch.nn.Module`` subclass, built on first use so that torch is imported lazily."""
    global _NET_CLASS
    if _NET_CLASS is not None:
        return _NET_CLASS
    import torch
    from torch import nn

    class _AxisNet(nn.Module):
        """MLP with the normalisation as buffers: forward maps windows (B × h, m) to outputs (B, m)."""

        def __init__(
            self,
            history: int,
            hidden: Sequence[int],
            slope: float,
            relative: bool,
            linear: bool,
            position: bool,
            periodic: PeriodicFeatures | None = None,
            increments: bool = False,
            direction: DirectionFeatures | None = None,
        ) -> None:
            super().__init__()
            layers: list[nn.Module] = []
            n_in = history
            for n in hidden:
                layers += [nn.Linear(n_in, n), nn.LeakyReLU(slope)]
                n_in = n
            layers.append(nn.Linear(n_in, 1))
            self.mlp = nn.Sequential(*layers)
            self.relative = relative
            self.position = position
            self.increments = increments
            self.register_buffer("in_offset", torch.zeros(history))
            self.register_buffer("in_scale", torch.ones(history))
            self.register_buffer("out_offset", torch.zeros(()))
            self.register_buffer("out_scale", torch.ones(()))
            self.linear = linear
            if linear:  # only then, so that files of the other normalisations keep their state_dict keys
                self.register_buffer("lin_w", torch.zeros(history))
                self.register_buffer("lin_b", torch.zeros(()))
            # position-periodic motor forces in the linear part: buffers only when there are any (old files)
            self.periodic = periodic if linear and periodic is not None and periodic.count(history) else None
            if self.periodic is not None:
                p = self.periodic
                self.register_buffer("per_idx", torch.as_tensor(p.indices(history), dtype=torch.long))
                self.register_buffer("per_pos", torch.as_tensor(p.position_m, dtype=torch.float64).reshape(-1))
                self.register_buffer("per_force", torch.as_tensor(p.force_m, dtype=torch.float64).reshape(-1))
                self.register_buffer("per_w", torch.zeros(p.count(history)))
            self.direction = direction if linear and direction is not None and direction.count(history) else None
            if self.direction is not None:  # likewise: buffers only when there are any
                d = self.direction
                self.register_buffer("dir_idx", torch.as_tensor(d.indices(history), dtype=torch.long))
                self.register_buffer("dir_v", torch.as_tensor(d.velocity_m_s, dtype=torch.float64).reshape(-1))
                self.register_buffer("dir_w", torch.zeros(d.count(history)))

        def normalise_inputs(self, windows: torch.Tensor) -> torch.Tensor:
            """Network inputs from windows in m."""
            if self.increments:
                # sample-to-sample increments (position invariant); the last input stays 0, so that the
                # network keeps the paper's 200 inputs
                inc = windows[:, 1:] - windows[:, :-1]
                windows = torch.cat([inc, torch.zeros_like(windows[:, :1])], dim=1)
            elif self.relative:
                rel = windows - windows[:, -1:]
                # the newest relative input is always 0: "linear_position" puts the absolute position there
                windows = torch.cat([rel[:, :-1], windows[:, -1:]], dim=1) if self.position else rel
            return (windows - self.in_offset) / self.in_scale

        def periodic_features(self, windows: torch.Tensor) -> torch.Tensor:
            """:meth:`PeriodicFeatures.numpy` in torch (B × count) for windows in m."""
            p, idx = self.periodic, self.per_idx
            ph = windows[:, idx].unsqueeze(-1) * (2.0 * math.pi / self.per_pos.to(windows.dtype))
            feats = [torch.sin(ph), torch.cos(ph)]
            if len(self.per_force):
                acc = (windows[:, idx] - 2.0 * windows[:, idx - 1] + windows[:, idx - 2]) * p.rate_hz**2
                phf = windows[:, idx].unsqueeze(-1) * (2.0 * math.pi / self.per_force.to(windows.dtype))
                feats += [acc.unsqueeze(-1) * torch.sin(phf), acc.unsqueeze(-1) * torch.cos(phf)]
            return torch.cat([f.transpose(1, 2).reshape(len(windows), -1) for f in feats], dim=1)

        def direction_features(self, windows: torch.Tensor) -> torch.Tensor:
            """:meth:`DirectionFeatures.numpy` in torch (B × count) for windows in m."""
            idx = self.dir_idx
            v = (windows[:, idx] - windows[:, idx - 1]) * self.direction.rate_hz
            return torch.tanh(v.unsqueeze(1) / self.dir_v.to(windows.dtype).unsqueeze(-1)).reshape(len(windows), -1)

        def linear_part(self, windows: torch.Tensor) -> torch.Tensor:
            """The fixed least-squares linear prediction relative to the newest sample (0 unless linear)."""
            if not self.linear:
                return torch.zeros((), dtype=windows.dtype, device=windows.device)
            y = (windows - windows[:, -1:]) @ self.lin_w + self.lin_b
            if self.periodic is not None:
                y = y + self.periodic_features(windows) @ self.per_w.to(windows.dtype)
            if self.direction is not None:
                y = y + self.direction_features(windows) @ self.dir_w.to(windows.dtype)
            return y

        def forward(self, windows: torch.Tensor) -> torch.Tensor:
            y = self.mlp(self.normalise_inputs(windows))[:, 0] * self.out_scale + self.out_offset
            y = y + self.linear_part(windows)
            return y + windows[:, -1] if self.relative else y

    _NET_CLASS = _AxisNet
    return _NET_CLASS


def AxisNet(  # noqa: N802 - a factory standing in for the lazily built class
    history: int = 200,
    hidden: Sequence[int] = (200, 200, 100, 100, 50, 25, 12, 6),
    slope: float = 0.01,
    relative: bool = True,
    linear: bool = False,
    position: bool = False,
    periodic: PeriodicFeatures | None = None,
    increments: bool = False,
    direction: DirectionFeatures | None = None,
) -> Any:
    """The paper's per-axis MLP (Fig. 4): ``history`` inputs, LeakyReLU hidden layers, one output.

    Returns a ``torch.nn.Module``; with the defaults it has 117 322 weights (``linear`` adds a fixed
    FIR predictor as buffers, not trained weights; ``position`` puts the absolute position in the newest
    input, which is always 0 when relative; ``periodic`` adds position-periodic terms to the fixed linear part,
    ``direction`` friction-direction terms; ``increments`` feeds the MLP the window's sample-to-sample increments
    instead of its relative positions).
    """
    return _net_class()(
        history, tuple(int(n) for n in hidden), slope, relative, linear, position, periodic, increments, direction
    )


def n_weights(net: Any) -> int:
    """Number of trainable parameters (weights and biases) of a module."""
    return int(sum(p.numel() for p in net.parameters() if p.requires_grad))


# --------------------------------------------------------------------------- data


def axis_index(axis: str | int, axes: Sequence[str]) -> int:
    """The column of ``axis`` (a name such as "x" or an index) among ``axes``."""
    if isinstance(axis, int | np.integer):
        if not 0 <= int(axis) < len(axes):
            raise PrecompError(f"axis {axis} out of range for axes {', '.join(axes)}")
        return int(axis)
    if axis not in axes:
        raise PrecompError(f"axis {axis!r} not in the data (axes: {', '.join(axes)})")
    return list(axes).index(axis)


def axis_series(
    run: Run, axis: str | int, rate_hz: float = DEFAULT_RATE_HZ, limited: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Reference and measured position (m) of one axis of a run, resampled to ``rate_hz``.

    ``limited``: the reference after the machine's setpoint limiter (:func:`setpoints`), i.e. what
    the closed loop followed; False: the reference as commanded.
    A run recorded at an integer multiple k of ``rate_hz`` is subsampled (every k-th sample,
    starting with the first); any other rate is refused.
    """
    j = axis_index(axis, run.reference.axes)
    factor = run.reference.rate_hz / rate_hz
    k = round(factor)
    if k < 1 or abs(factor - k) > 1e-9 * max(1.0, factor):
        raise PrecompError(
            f"run sampled at {run.reference.rate_hz:g} Hz; the ANN needs {rate_hz:g} Hz or an integer multiple"
        )
    r = setpoints(run) if limited else run.reference.r
    return r[::k, j].copy(), run.measured[::k, j].copy()


def padded(reference: np.ndarray, history: int, lag: int) -> np.ndarray:
    """The reference with ``history - 1 + lag`` copies of its first sample in front (rest before the start)."""
    r = np.asarray(reference, dtype=float).reshape(-1)
    return np.concatenate([np.full(history - 1 + lag, r[0]), r])


def windows(reference: np.ndarray, history: int = 200, lag: int = 1) -> np.ndarray:
    """Read-only strided view (N × history, m): row i is the input window of output i.

    Row i holds r_{i-lag-history+1} .. r_{i-lag}, with indices below 0 replaced by r_0.
    """
    rp = padded(reference, history, lag)
    return np.lib.stride_tricks.sliding_window_view(rp, history)[: len(rp) - history + 1 - lag]


def split_runs(n_runs: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of training and validation runs: whole runs, a seeded permutation, at least one of each."""
    if n_runs < 2:
        raise PrecompError(f"need at least 2 runs to hold out whole runs for validation, got {n_runs}")
    if not 0.0 < val_fraction < 1.0:
        raise PrecompError(f"validation fraction must be between 0 and 1, got {val_fraction}")
    order = np.random.default_rng(seed).permutation(n_runs)
    n_val = min(n_runs - 1, max(1, round(val_fraction * n_runs)))
    return np.sort(order[n_val:]), np.sort(order[:n_val])


class _Samples:
    """All windows of several runs as one padded 1-D sequence plus window start indices (no copies of windows)."""

    def __init__(self, series: Sequence[tuple[np.ndarray, np.ndarray]], history: int, lag: int) -> None:
        seqs, starts, targets = [], [], []
        offset = 0
        for r, y in series:
            rp = padded(r, history, lag)
            seqs.append(rp)
            starts.append(offset + np.arange(len(r)))
            targets.append(np.asarray(y, dtype=float))
            offset += len(rp)
        self.seq = np.concatenate(seqs)
        self.starts = np.concatenate(starts)
        self.target = np.concatenate(targets)
        self.history = history

    def __len__(self) -> int:
        return len(self.starts)

    def window_view(self) -> np.ndarray:
        """All windows of the sequence (a strided view; index it with ``starts``)."""
        return np.lib.stride_tricks.sliding_window_view(self.seq, self.history)


# --------------------------------------------------------------------------- estimator


class AxisModel:
    """One axis's ANN model, scikit-learn style: configure, ``fit(runs, axis)``, ``predict(reference)``.

    Parameters default to ``ann.toml`` (:func:`load_defaults`), ``rate_hz`` (Hz) to the package's reference rate
    :data:`~precomp.trajectory.DEFAULT_RATE_HZ`. ``device`` is "auto" (CUDA when present, else CPU),
    "cpu" or "cuda". ``threads`` sets torch's CPU threads while fitting (0 = leave as is).
    ``max_time_s`` (0 = none) stops training after that wall time, keeping the best weights; the learning
    rate then decays by the larger of the step and the time fraction (so results depend on timing:
    determinism for a seed holds with ``max_time_s = 0``).
    ``progress`` shows a tqdm bar on stderr with the train/validation RMS error in µm.
    """

    def __init__(
        self,
        hidden: Sequence[int] | None = None,
        history: int | None = None,
        lr: float | None = None,
        epochs: int | None = None,
        batch_size: int | None = None,
        patience: int | None = None,
        seed: int | None = None,
        device: str = "auto",
        *,
        lag: int | None = None,
        normalisation: str | None = None,
        rate_hz: float | None = None,
        leaky_slope: float | None = None,
        lr_final_ratio: float | None = None,
        warmup_fraction: float | None = None,
        val_fraction: float | None = None,
        threads: int | None = None,
        max_time_s: float | None = None,
        stats_samples: int | None = None,
        hard_weight_max: float | None = None,
        limited_setpoints: bool | None = None,
        periodic_position_m: Sequence[float] | None = None,
        periodic_force_m: Sequence[float] | None = None,
        periodic_taps: int | None = None,
        periodic_stride: int | None = None,
        direction_velocity_m_s: Sequence[float] | None = None,
        progress: bool = True,
    ) -> None:
        d = load_defaults()
        m, t = d.model, d.training
        self.hidden = tuple(int(n) for n in (m.hidden if hidden is None else hidden))
        self.history = int(m.history if history is None else history)
        self.lr = float(t.lr if lr is None else lr)
        self.epochs = int(t.epochs if epochs is None else epochs)
        self.batch_size = int(t.batch_size if batch_size is None else batch_size)
        self.patience = int(t.patience if patience is None else patience)
        self.seed = int(t.seed if seed is None else seed)
        self.lag = int(m.lag if lag is None else lag)
        self.normalisation = str(m.normalisation if normalisation is None else normalisation)
        self.rate_hz = float(DEFAULT_RATE_HZ if rate_hz is None else rate_hz)
        self.leaky_slope = float(m.leaky_slope if leaky_slope is None else leaky_slope)
        self.lr_final_ratio = float(t.lr_final_ratio if lr_final_ratio is None else lr_final_ratio)
        self.warmup_fraction = float(t.warmup_fraction if warmup_fraction is None else warmup_fraction)
        self.val_fraction = float(t.val_fraction if val_fraction is None else val_fraction)
        self.threads = int(t.threads if threads is None else threads)
        self.max_time_s = float(t.max_time_s if max_time_s is None else max_time_s)
        self.stats_samples = int(t.stats_samples if stats_samples is None else stats_samples)
        self.hard_weight_max = float(t.hard_weight_max if hard_weight_max is None else hard_weight_max)
        self.periodic = PeriodicFeatures(
            tuple(float(p) for p in (m.periodic_position_m if periodic_position_m is None else periodic_position_m)),
            tuple(float(p) for p in (m.periodic_force_m if periodic_force_m is None else periodic_force_m)),
            int(m.periodic_taps if periodic_taps is None else periodic_taps),
            int(m.periodic_stride if periodic_stride is None else periodic_stride),
            self.rate_hz,
        )
        velocities = m.direction_velocity_m_s if direction_velocity_m_s is None else direction_velocity_m_s
        self.direction = DirectionFeatures(
            tuple(float(v) for v in velocities),
            self.periodic.taps,
            self.periodic.stride,
            self.rate_hz,
        )
        # periods given here are kept; else ``fit`` takes the machine's (ann.toml periodic_from = "machine")
        given = periodic_position_m is not None or periodic_force_m is not None
        self.periodic_from = "given" if given else str(m.periodic_from)
        self.limited_setpoints = bool(t.limited_setpoints if limited_setpoints is None else limited_setpoints)
        self.device = device
        self.progress = progress
        if self.normalisation not in NORMALISATIONS:
            raise PrecompError(f"normalisation must be one of {', '.join(NORMALISATIONS)}, got {self.normalisation!r}")
        if self.history < 1 or self.lag < 0:
            raise PrecompError(f"history must be >= 1 and lag >= 0, got {self.history}, {self.lag}")
        self.net_: Any = None
        self._infer: Any = None
        self.meta: dict[str, Any] = {}
        self.history_: list[dict[str, float]] = []
        self.validation_: dict[str, Any] = {}

    # ---- configuration

    def config(self) -> dict[str, Any]:
        """The constructor arguments that define the model and its training (JSON-able)."""
        return {
            "hidden": list(self.hidden),
            "history": self.history,
            "lag": self.lag,
            "normalisation": self.normalisation,
            "rate_hz": self.rate_hz,
            "leaky_slope": self.leaky_slope,
            "lr": self.lr,
            "lr_final_ratio": self.lr_final_ratio,
            "warmup_fraction": self.warmup_fraction,
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "patience": self.patience,
            "val_fraction": self.val_fraction,
            "seed": self.seed,
            "stats_samples": self.stats_samples,
            "hard_weight_max": self.hard_weight_max,
            "periodic_position_m": list(self.periodic.position_m),
            "periodic_force_m": list(self.periodic.force_m),
            "periodic_taps": self.periodic.taps,
            "periodic_stride": self.periodic.stride,
            "direction_velocity_m_s": list(self.direction.velocity_m_s),
        }

    def _torch_device(self) -> str:
        import torch

        if self.device == "auto":
            return "cuda" if torch.cuda.is_available() else "cpu"
        if self.device not in ("cpu", "cuda"):
            raise PrecompError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise PrecompError("device cuda requested but torch sees no CUDA device")
        return self.device

    def _new_net(self) -> Any:
        return AxisNet(
            self.history,
            self.hidden,
            self.leaky_slope,
            relative=self.normalisation in ("relative", "linear", "linear_position", "increments"),
            linear=self.normalisation in ("linear", "linear_position", "increments"),
            position=self.normalisation == "linear_position",
            periodic=self.periodic,
            increments=self.normalisation == "increments",
            direction=self.direction,
        )

    # ---- fitting

    def fit(self, runs: Sequence[Run], axis: str | int) -> AxisModel:
        """Train on one axis of ``runs`` (``precomp.logs.Run``); the validation split holds out whole runs."""
        series = self._axis_series(runs, axis)
        return self.fit_series(series, names=[_run_name(run, k) for k, run in enumerate(runs)])

    def _axis_series(self, runs: Sequence[Run], axis: str | int) -> list[tuple[np.ndarray, np.ndarray]]:
        """One axis's (reference, measured) pairs of ``runs``; sets ``meta`` and the machine's periodic features."""
        if not runs:
            raise PrecompError("no runs to train on")
        series = [axis_series(run, axis, self.rate_hz, self.limited_setpoints) for run in runs]
        self.meta = {
            "axis": axis if isinstance(axis, str) else runs[0].reference.axes[axis],
            "limited_setpoints": self.limited_setpoints,
        }
        if self.periodic_from == "machine":
            self.periodic, self.meta["periodic_from"] = _machine_periodic(runs, axis, self.periodic, series)
        return series

    def linear_validation(self, runs: Sequence[Run], axis: str | int) -> dict[str, float]:
        """The fixed linear part alone (FIR, periodic and direction features; no MLP), fitted on the training split
        as :meth:`fit` fits it: its error on the validation split, ``std_um``, ``rms_um`` and ``max_um`` (µm).

        A cheap measure of what the features carry (seconds, not a training); normalisations with a linear part only.
        """
        if self.normalisation not in ("linear", "linear_position", "increments"):
            raise PrecompError(f"normalisation {self.normalisation!r} has no linear part")
        series = self._axis_series(runs, axis)
        train_idx, val_idx = split_runs(len(series), self.val_fraction, self.seed)
        train = _Samples([series[k] for k in train_idx], self.history, self.lag)
        val = _Samples([series[k] for k in val_idx], self.history, self.lag)
        net = self._new_net()
        _fit_linear_part(net, train, self.history)
        err = _linear_predict(net, val) + val.seq[val.starts + self.history - 1] - val.target
        summary = _error_summary(err)
        return {k: summary[k] for k in ("std_um", "rms_um", "max_um")}

    def fit_series(
        self, series: Sequence[tuple[np.ndarray, np.ndarray]], names: Sequence[str] | None = None
    ) -> AxisModel:
        """Train on (reference, measured) pairs of 1-D arrays in m at ``rate_hz``, one pair per run."""
        import torch

        train_idx, val_idx = split_runs(len(series), self.val_fraction, self.seed)
        train = _Samples([series[k] for k in train_idx], self.history, self.lag)
        val = _Samples([series[k] for k in val_idx], self.history, self.lag)
        device = self._torch_device()
        if device == "cuda":  # cuBLAS needs a fixed workspace to be deterministic (set before its first use)
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")

        old_threads = torch.get_num_threads()
        old_det = torch.are_deterministic_algorithms_enabled()
        if self.threads > 0:
            torch.set_num_threads(self.threads)
        torch.use_deterministic_algorithms(True, warn_only=True)
        t_start = time.perf_counter()
        try:
            torch.manual_seed(self.seed)
            net = self._new_net()
            self._set_normalisation(net, train)
            net = net.to(device)
            best = self._train(net, train, val, device)
            net.load_state_dict(best)
        finally:
            torch.set_num_threads(old_threads)
            torch.use_deterministic_algorithms(old_det)
        train_s = time.perf_counter() - t_start

        self.net_ = net.eval()
        self._infer = None
        err = self._errors(val)
        run_names = list(names) if names is not None else [str(k) for k in range(len(series))]
        summary = _error_summary(err)
        self.validation_ = {
            **{k: summary[k] for k in ("mean_um", "std_um", "rms_um")},
            "n_samples": len(val),
            "runs": [run_names[k] for k in val_idx],
        }
        self.meta.update(
            {
                "train_runs": [run_names[k] for k in train_idx],
                "n_train_samples": len(train),
                "train_time_s": train_s,
                "epochs_run": len(self.history_),
                "device": device,
                "validation": self.validation_,
            }
        )
        return self

    def fit_further(
        self,
        train: Sequence[tuple[np.ndarray, np.ndarray]],
        val: Sequence[tuple[np.ndarray, np.ndarray]],
        epochs: int,
        lr: float,
        report: dict[str, Sequence[tuple[np.ndarray, np.ndarray]]] | None = None,
    ) -> dict[str, Any]:
        """Train the fitted network further from its weights: the paper's "train the ANN further" (§3.3.2).

        ``train`` and ``val``: (reference, measured) pairs (m, 400 Hz), the early-stopping split; the normalisation
        and the fixed linear part stay as :meth:`fit_series` set them, so that only the MLP moves. Adam starts
        again with ``lr`` and the warm-up/cosine schedule over ``epochs``. Returns a record for the metadata:
        ``epochs_run``, ``lr``, ``n_train_samples``, ``train_time_s`` and, per ``report`` name, the error on those
        pairs (``mean_um``, ``std_um``, ``rms_um``, ``max_um``) before and after.
        """
        import torch

        if self.net_ is None:
            raise PrecompError("the ANN model is not trained or loaded: nothing to train further")
        report = dict(report or {})
        held = {name: _Samples(pairs, self.history, self.lag) for name, pairs in report.items() if pairs}
        before = {name: _error_summary(self._errors(s)) for name, s in held.items()}
        train_s, val_s = _Samples(train, self.history, self.lag), _Samples(val, self.history, self.lag)
        old_threads = torch.get_num_threads()
        if self.threads > 0:
            torch.set_num_threads(self.threads)
        t_start = time.perf_counter()
        try:
            net = self.net_.train()
            best = self._train(net, train_s, val_s, str(next(net.parameters()).device), epochs, lr)
            net.load_state_dict(best)
        finally:
            torch.set_num_threads(old_threads)
        self.net_, self._infer = net.eval(), None
        after = {name: _error_summary(self._errors(s)) for name, s in held.items()}
        return {
            "epochs_run": len(self.history_),
            "lr": float(lr),
            "n_train_samples": len(train_s),
            "train_time_s": time.perf_counter() - t_start,
            "error_before": before,
            "error_after": after,
        }

    def _set_normalisation(self, net: Any, train: _Samples) -> None:
        """Per-input offsets and scales and the output's from a seeded subsample of the training windows."""
        import torch

        rng = np.random.default_rng(self.seed)
        n = min(len(train), self.stats_samples)
        pick = np.sort(rng.choice(len(train), size=n, replace=False)) if n < len(train) else np.arange(len(train))
        windows_m = train.window_view()[train.starts[pick]]
        y = train.target[pick]
        if net.relative:
            y = y - train.seq[train.starts[pick] + self.history - 1]
        if net.linear:
            _fit_linear_part(net, train, self.history)
            y = y - _linear_regressors(windows_m, net.periodic, net.direction) @ _linear_coef(net)
        w = _mlp_inputs(windows_m, net.relative, net.position, net.increments)
        in_offset, in_scale = w.mean(axis=0), w.std(axis=0)
        in_scale = np.maximum(in_scale, max(float(in_scale.max()) * 1e-3, 1e-9))
        out_offset, out_scale = float(y.mean()), max(float(y.std()), 1e-9)
        net.in_offset.copy_(torch.as_tensor(in_offset))
        net.in_scale.copy_(torch.as_tensor(in_scale))
        net.out_offset.fill_(out_offset)
        net.out_scale.fill_(out_scale)

    def _normalised_target(self, net: Any, s: _Samples) -> np.ndarray:
        y = s.target
        if net.relative:
            y = y - s.seq[s.starts + self.history - 1]
        if net.linear:
            y = y - _linear_predict(net, s)
        return ((y - float(net.out_offset)) / float(net.out_scale)).astype(np.float32)

    def _train(
        self, net: Any, train: _Samples, val: _Samples, device: str, epochs: int | None = None, lr: float | None = None
    ) -> dict[str, Any]:
        """Adam + warm-up/cosine learning rate, MSE, early stopping on validation; returns the best state.

        ``epochs`` and ``lr`` default to the model's own (:meth:`fit_further` passes its own).
        """
        import torch
        from tqdm import tqdm

        epochs = self.epochs if epochs is None else int(epochs)
        lr = self.lr if lr is None else float(lr)

        seq = torch.as_tensor(train.seq, dtype=torch.float32, device=device)
        view = seq.unfold(0, self.history, 1)  # a view: no copy of history x the data
        starts = torch.as_tensor(train.starts, device=device)
        train_target = self._normalised_target(net, train)
        target = torch.as_tensor(train_target, device=device)
        v_seq = torch.as_tensor(val.seq, dtype=torch.float32, device=device)
        v_view = v_seq.unfold(0, self.history, 1)
        v_starts = torch.as_tensor(val.starts, device=device)
        v_target = torch.as_tensor(self._normalised_target(net, val), device=device)
        out_scale_um = float(net.out_scale) * 1e6

        n = len(train)
        bs = min(self.batch_size, n)
        steps_per_epoch = max(1, n // bs)  # drop the last partial batch: equal-size steps
        total = steps_per_epoch * epochs
        warmup = max(1, int(self.warmup_fraction * total))
        final = self.lr_final_ratio

        def lr_factor(step: int) -> float:
            # a time budget: warm up and decay by the share of the time spent too (then timing-dependent), so
            # that a budget with many allowed epochs (precomp learn) still warms up and decays within it
            p_time = (time.perf_counter() - t0) / self.max_time_s if self.max_time_s > 0 else 0.0
            if step < warmup and p_time < self.warmup_fraction:
                return max((step + 1) / warmup, p_time / self.warmup_fraction)
            p = min(1.0, max((step - warmup) / max(1, total - warmup), p_time))
            return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * p))

        draw_weights = None
        if self.hard_weight_max > 1:
            mag = np.abs(train_target).astype(float)
            w = np.clip(mag / max(float(np.median(mag)), 1e-12), 1.0, self.hard_weight_max)
            draw_weights = torch.as_tensor(w, dtype=torch.float64)

        t0 = time.perf_counter()
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
        gen = torch.Generator(device="cpu").manual_seed(self.seed)
        best_state = copy.deepcopy(net.state_dict())
        best_val = math.inf
        since_best = 0
        self.history_ = []
        # under a time budget the bar counts its seconds (the epoch limit is then only a ceiling), else epochs
        budget_s = int(math.ceil(self.max_time_s)) if self.max_time_s > 0 else 0
        bar = tqdm(
            total=budget_s or epochs,
            desc="train",
            unit="s" if budget_s else "epoch",
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} s [{elapsed}<{remaining}{postfix}]" if budget_s else None,
            file=sys.stderr,
            disable=not self.progress,
        )
        for epoch in range(epochs):
            net.train()
            if draw_weights is None:
                perm = torch.randperm(n, generator=gen).to(device)
            else:  # hard examples more often: with replacement, in proportion to the weights
                perm = torch.multinomial(draw_weights, n, replacement=True, generator=gen).to(device)
            acc = torch.zeros((), device=device)
            for b in range(steps_per_epoch):
                idx = perm[b * bs : (b + 1) * bs]
                x = net.normalise_inputs(view[starts[idx]])
                loss = torch.nn.functional.mse_loss(net.mlp(x)[:, 0], target[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                acc += loss.detach()
            train_um = math.sqrt(float(acc) / steps_per_epoch) * out_scale_um
            val_um = math.sqrt(self._mse(net, v_view, v_starts, v_target)) * out_scale_um
            self.history_.append({"epoch": epoch, "train_rms_um": train_um, "val_rms_um": val_um})
            bar.set_postfix(epoch=epoch + 1, train_um=f"{train_um:.2f}", val_um=f"{val_um:.2f}")
            bar.update(min(budget_s, int(time.perf_counter() - t0)) - bar.n if budget_s else 1)
            if val_um < best_val:
                best_val, since_best = val_um, 0
                best_state = copy.deepcopy(net.state_dict())
            else:
                since_best += 1
            if since_best >= self.patience:
                break
            if self.max_time_s > 0 and time.perf_counter() - t0 > self.max_time_s:
                break
        bar.close()
        return best_state

    @staticmethod
    def _mse(net: Any, view: Any, starts: Any, target: Any, chunk: int = 32768) -> float:
        import torch

        net.eval()
        total = 0.0
        with torch.no_grad():
            for a in range(0, len(starts), chunk):
                x = net.normalise_inputs(view[starts[a : a + chunk]])
                total += float(((net.mlp(x)[:, 0] - target[a : a + chunk]) ** 2).sum())
        return total / max(1, len(starts))

    def _errors(self, s: _Samples) -> np.ndarray:
        """Prediction minus measurement (m) for every window of ``s`` (float64 inference)."""
        w = s.window_view()
        out = np.empty(len(s))
        for a in range(0, len(s), 32768):
            out[a : a + 32768] = self.predict_windows(w[s.starts[a : a + 32768]])
        return out - s.target

    # ---- inference

    def _inference_net(self) -> Any:
        """A float64 CPU copy of the trained network (predictions and Jacobians in double precision)."""
        if self.net_ is None:
            raise PrecompError("the ANN model is not trained or loaded")
        if self._infer is None:
            self._infer = copy.deepcopy(self.net_).to("cpu", dtype=_float64()).eval()
            for p in self._infer.parameters():
                p.requires_grad_(False)
        return self._infer

    def windows(self, reference_1d: np.ndarray) -> np.ndarray:
        """Input windows (N × history, m) of a reference of one axis; see :func:`windows`."""
        return windows(reference_1d, self.history, self.lag)

    def predict_windows(self, windows_m: np.ndarray) -> np.ndarray:
        """Outputs (M,) in m for input windows (M × history, m; each row oldest first, newest last)."""
        import torch

        w = np.asarray(windows_m, dtype=float)
        if w.ndim != 2 or w.shape[1] != self.history:
            raise PrecompError(f"expected windows of shape (M, {self.history}), got {w.shape}")
        with torch.no_grad():
            return self._inference_net()(torch.from_numpy(np.ascontiguousarray(w))).numpy().copy()

    def predict(self, reference_1d: np.ndarray) -> np.ndarray:
        """Predicted positions gamma_0 .. gamma_{N-1} (N,) in m of a 400 Hz reference of this axis (N,) in m."""
        return self.predict_windows(self.windows(reference_1d))

    def jacobian_windows(self, windows_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (M,) and their gradients (M × history): ``g[m, k] = d out_m / d windows[m, k]``.

        One batched backward pass (each output depends only on its own window).
        """
        import torch

        w = torch.tensor(np.asarray(windows_m, dtype=float), requires_grad=True)
        out = self._inference_net()(w)
        (grad,) = torch.autograd.grad(out.sum(), w)
        return out.detach().numpy(), grad.numpy()

    def jacobian(self, reference_1d: np.ndarray, dense: bool = True) -> np.ndarray:
        """d gamma / d r of :meth:`predict` for a reference (N,), m/m.

        ``dense=True``: an N × N array J with ``J[i, j] = d gamma_i / d r_j`` (lower triangular band;
        the padding before the start counts as r_0, so column 0 collects it).
        ``dense=False``: the band B (N × history) with ``B[i, k] = d gamma_i / d r_{i-lag-history+1+k}``,
        where indices below 0 stand for r_0 (sum those entries for the derivative with respect to r_0).
        """
        _, band = self.jacobian_windows(self.windows(reference_1d))
        if not dense:
            return band
        return band_to_dense(band, self.lag)

    def numpy_weights(self) -> dict[str, Any]:
        """The network as float64 NumPy arrays, for evaluation without torch (see :func:`numpy_forward`).

        ``layers``: [(W (n_out × n_in), b (n_out,)), ...]; ``slope``; ``relative``; ``lin_w`` (history,) and
        ``lin_b`` of the linear part (None / 0 unless normalisation "linear"); ``periodic`` (a
        :class:`PeriodicFeatures` or None) and ``per_w`` (its weights or None), ``direction`` and ``dir_w`` the same
        for :class:`DirectionFeatures`; ``in_offset``/``in_scale``
        (history,), ``out_offset``/``out_scale`` (floats); ``history``; ``lag``.
        """
        net = self._inference_net()
        linear = [m for m in net.mlp if hasattr(m, "weight")]
        return {
            "layers": [(m.weight.numpy().copy(), m.bias.numpy().copy()) for m in linear],
            "slope": self.leaky_slope,
            "relative": bool(net.relative),
            "position": bool(net.position),
            "increments": bool(net.increments),
            "lin_w": net.lin_w.numpy().copy() if net.linear else None,
            "lin_b": float(net.lin_b) if net.linear else 0.0,
            "periodic": net.periodic,
            "per_w": net.per_w.numpy().copy() if net.periodic is not None else None,
            "direction": net.direction,
            "dir_w": net.dir_w.numpy().copy() if net.direction is not None else None,
            "in_offset": net.in_offset.numpy().copy(),
            "in_scale": net.in_scale.numpy().copy(),
            "out_offset": float(net.out_offset),
            "out_scale": float(net.out_scale),
            "history": self.history,
            "lag": self.lag,
        }

    # ---- files

    def state(self) -> dict[str, Any]:
        """Everything :meth:`save` writes: format, configuration, weights (CPU tensors), metadata.

        ``meta["checksum"]`` is :func:`state_checksum` of the rest, so a damaged file is refused at load.
        """
        if self.net_ is None:
            raise PrecompError("the ANN model is not trained or loaded")
        meta = {k: v for k, v in _jsonable(self.meta).items() if k != "checksum"}
        state = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "config": self.config(),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.net_.state_dict().items()},
            "meta": meta,
        }
        meta["checksum"] = state_checksum(state)
        return state

    @property
    def checksum(self) -> str:
        """:func:`state_checksum` of the model as :meth:`save` writes it (what ``metadata.json`` records)."""
        return str(self.state()["meta"]["checksum"])

    def save(self, path: str | os.PathLike) -> str:
        """Write the model to ``path`` (a torch file; written to a temporary name, then renamed); returns its
        checksum."""
        import torch

        state = self.state()
        buf = io.BytesIO()
        torch.save(state, buf)
        with atomic_write(path, "wb") as fh:
            fh.write(buf.getvalue())
        self.meta["checksum"] = state["meta"]["checksum"]
        return str(state["meta"]["checksum"])

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        machine: Any = None,
        device: str = "auto",
        *,
        axis: str | None = None,
        checksum: str | None = None,
    ) -> AxisModel:
        """Read a model saved by :meth:`save`; with ``machine``, refuse a model made for another machine.

        The file's own checksum (``meta["checksum"]``, files written since it exists) must match its content;
        ``checksum`` (e.g. from ``metadata.json``) and ``axis`` must match too where given.
        """
        import torch

        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise PrecompError(f"{path}: no such model file") from None
        except Exception as exc:  # corrupt or foreign files: one clear line
            raise PrecompError(f"{path}: not a precomp ANN model ({type(exc).__name__})") from None
        return cls.from_state(state, machine=machine, device=device, source=str(path), axis=axis, checksum=checksum)

    @classmethod
    def from_state(
        cls,
        state: dict[str, Any],
        machine: Any = None,
        device: str = "auto",
        source: str = "model",
        *,
        axis: str | None = None,
        checksum: str | None = None,
    ) -> AxisModel:
        """Rebuild a model from :meth:`state`'s dict (used by :meth:`load`); see :meth:`load` for the checks."""
        if not isinstance(state, dict) or state.get("format") != FILE_FORMAT:
            raise PrecompError(f"{source}: not a precomp ANN model")
        try:
            version = int(state.get("version", 0))
            meta = dict(state.get("meta", {}))
            actual = state_checksum(state)
        except (TypeError, ValueError, AttributeError, RuntimeError) as exc:
            raise PrecompError(f"{source}: not a usable precomp ANN model ({type(exc).__name__}: {exc})") from None
        if version > FILE_VERSION:
            raise PrecompError(f"{source}: model file version {state['version']} is newer than this precomp")
        if axis is not None and meta.get("axis") != axis:
            raise PrecompError(f"{source}: holds the model of axis {meta.get('axis')!r}, expected axis {axis!r}")
        if "checksum" in meta and meta["checksum"] != actual:
            raise PrecompError(f"{source}: the model's content does not match its own checksum (a damaged file)")
        if checksum is not None and checksum != actual:
            raise PrecompError(
                f"{source}: the model does not match the checksum metadata.json records for it"
                " (a damaged, replaced or swapped file)"
            )
        if machine is not None:
            check_machine(meta, machine)
        try:
            # files written before the periodic or direction features had none: keep them so, whatever ann.toml says
            cfg = {"periodic_position_m": [], "periodic_force_m": [], "direction_velocity_m_s": [], **state["config"]}
            model = cls(device=device, progress=False, **cfg)
            tensors = state["state_dict"]
            for name, tensor in tensors.items():
                if tensor.is_floating_point() and not bool(tensor.isfinite().all()):
                    raise PrecompError(f"{source}: tensor {name} holds NaN or infinite values")
            net = model._new_net()
            net.load_state_dict(tensors)
        except PrecompError as exc:
            raise PrecompError(str(exc) if str(exc).startswith(source) else f"{source}: {exc}") from None
        except (TypeError, ValueError, KeyError, AttributeError, RuntimeError) as exc:
            detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
            raise PrecompError(f"{source}: not a usable precomp ANN model ({type(exc).__name__}: {detail})") from None
        model.net_ = net.to(model._torch_device()).eval()
        model.meta = meta
        model.validation_ = dict(meta.get("validation", {}))
        return model


def _error_summary(err: np.ndarray) -> dict[str, float]:
    """Mean, std, RMS and largest magnitude (µm) of prediction errors in m."""
    return {
        "mean_um": float(err.mean() * 1e6),
        "std_um": float(err.std() * 1e6),
        "rms_um": float(np.sqrt(np.mean(err**2)) * 1e6),
        "max_um": float(np.abs(err).max() * 1e6),
    }


def state_checksum(state: dict[str, Any]) -> str:
    """``"sha256:<hex>"`` of a model state: its format, version, configuration, metadata (but its own
    ``checksum``) and every tensor's name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    head = {k: state.get(k) for k in ("format", "version", "config")}
    meta = {k: v for k, v in dict(state.get("meta", {})).items() if k != "checksum"}
    h.update(json.dumps({**head, "meta": meta}, sort_keys=True, default=repr).encode())
    tensors = state.get("state_dict")
    if not isinstance(tensors, dict):
        raise TypeError("state_dict is not a dict of tensors")
    for name in sorted(tensors, key=str):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"\0{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.view(-1).view(torch_uint8()).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + h.hexdigest()


def torch_uint8() -> Any:
    """``torch.uint8`` (torch imported here, not at module top)."""
    import torch

    return torch.uint8


def numpy_forward(weights: dict[str, Any], windows_m: np.ndarray) -> np.ndarray:
    """Outputs (M,) in m of :meth:`AxisModel.numpy_weights` for windows (M × history, m), in NumPy."""
    w = np.asarray(windows_m, dtype=float)
    rel = w - w[:, -1:] if weights["relative"] else w
    inputs = _mlp_inputs(w, weights["relative"], bool(weights.get("position")), bool(weights.get("increments")))
    x = (inputs - weights["in_offset"]) / weights["in_scale"]
    *hidden, (w_out, b_out) = weights["layers"]
    for wl, bl in hidden:
        x = x @ wl.T + bl
        x = np.where(x > 0, x, weights["slope"] * x)
    y = (x @ w_out.T + b_out)[:, 0] * weights["out_scale"] + weights["out_offset"]
    if weights.get("lin_w") is not None:
        y = y + rel @ weights["lin_w"] + weights["lin_b"]
    if weights.get("per_w") is not None:
        y = y + weights["periodic"].numpy(w) @ weights["per_w"]
    if weights.get("dir_w") is not None:
        y = y + weights["direction"].numpy(w) @ weights["dir_w"]
    return y + w[:, -1] if weights["relative"] else y


def _mlp_inputs(w: np.ndarray, relative: bool, position: bool, increments: bool) -> np.ndarray:
    """The MLP's inputs before standardisation for windows (B × history, m): NumPy's ``normalise_inputs``."""
    if increments:
        return np.concatenate([np.diff(w, axis=1), np.zeros((len(w), 1))], axis=1)
    if not relative:
        return w
    rel = w - w[:, -1:]
    # the newest relative input is always 0: "linear_position" puts the absolute position there
    return np.concatenate([rel[:, :-1], w[:, -1:]], axis=1) if position else rel


def _machine_periodic(
    runs: Sequence[Run], axis: str | int, listed: PeriodicFeatures, series: Sequence[tuple[np.ndarray, np.ndarray]]
) -> tuple[PeriodicFeatures, str]:
    """The periodic features of ``axis`` and where their periods came from: the runs' machine file
    (:func:`precomp.machine.presets.motor_periods`) where it gives any, else estimated from the axis's ``series``
    (:func:`precomp.ident.periods.estimate_periods`; a cogging period found comes with its second harmonic, as the
    machine file's magnet pitch does)."""
    preset = runs[0].meta.get("preset")
    if isinstance(preset, dict):
        names = list(preset["machine"]["axes"])
        index = axis if isinstance(axis, int) else names.index(axis)
        periods = motor_periods(preset)
        position, force = tuple(periods["position_m"][index]), tuple(periods["force_m"][index])
        if position or force:
            source = f"machine {preset['machine']['name']}"
            return dataclasses.replace(listed, position_m=position, force_m=force), source
    found = estimate_periods(series, listed.rate_hz)
    position = tuple(q for p in found.position_m for q in (p, p / 2))
    return dataclasses.replace(listed, position_m=position, force_m=found.force_m), found.describe()


def _linear_regressors(
    w: np.ndarray, periodic: PeriodicFeatures | None, direction: DirectionFeatures | None = None
) -> np.ndarray:
    """Regressors of the fixed linear part for windows (B × history, m): window - newest, 1, periodic features,
    direction features."""
    cols = [w - w[:, -1:], np.ones((len(w), 1))]
    cols += [f.numpy(w) for f in (periodic, direction) if f is not None]
    return np.concatenate(cols, axis=1)


def _least_squares_linear(
    s: _Samples,
    history: int,
    periodic: PeriodicFeatures | None = None,
    direction: DirectionFeatures | None = None,
    ridge: float = 1e-9,
    chunk: int = 65536,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares linear predictor of ``target - newest`` over all windows of ``s``.

    Regressors: the FIR part ``window - newest`` and an intercept, plus ``periodic``'s and ``direction``'s
    features.
    Normal equations accumulated in chunks (memory: one chunk of windows); ``ridge`` is relative to each
    regressor's own sum of squares, enough to keep the system well posed where inputs are collinear.
    Returns the FIR weights (history,), the intercept (m) and the features' weights (periodic, then direction).
    """
    view = s.window_view()
    n = history + 1 + sum(f.count(history) for f in (periodic, direction) if f is not None)
    gram = np.zeros((n, n))
    rhs = np.zeros(n)
    for a in range(0, len(s), chunk):
        w = view[s.starts[a : a + chunk]]
        x = _linear_regressors(w, periodic, direction)
        y = s.target[a : a + chunk] - w[:, -1]
        gram += x.T @ x
        rhs += x.T @ y
    # columns scaled to unit diagonal first: the regressors span decades (µm offsets, m/s² x sin)
    scale = np.sqrt(np.maximum(np.diag(gram), 1e-300))
    gram_s = gram / np.outer(scale, scale)
    gram_s[np.diag_indices_from(gram_s)] += ridge
    coef = np.linalg.solve(gram_s, rhs / scale) / scale
    return coef[:history], float(coef[history]), coef[history + 1 :]


def _fit_linear_part(net: Any, train: _Samples, history: int) -> None:
    """Fit the net's fixed linear part (:func:`_least_squares_linear`) on ``train`` and store it in its buffers."""
    import torch

    lin_w, lin_b, feat_w = _least_squares_linear(train, history, net.periodic, net.direction)
    net.lin_w.copy_(torch.as_tensor(lin_w))
    net.lin_b.fill_(lin_b)
    n_per = net.periodic.count(history) if net.periodic is not None else 0
    if net.periodic is not None:
        net.per_w.copy_(torch.as_tensor(feat_w[:n_per]))
    if net.direction is not None:
        net.dir_w.copy_(torch.as_tensor(feat_w[n_per:]))


def _linear_coef(net: Any) -> np.ndarray:
    """The linear part's weights as stored (float32 buffers) in :func:`_linear_regressors` order, float64."""
    parts = [net.lin_w.cpu().numpy().astype(float), [float(net.lin_b)]]
    if net.periodic is not None:
        parts.append(net.per_w.cpu().numpy().astype(float))
    if net.direction is not None:
        parts.append(net.dir_w.cpu().numpy().astype(float))
    return np.concatenate(parts)


def _linear_predict(net: Any, s: _Samples, chunk: int = 65536) -> np.ndarray:
    """The net's fixed linear part (m, relative to the newest sample) for every window of ``s``, in chunks."""
    view, coef = s.window_view(), _linear_coef(net)
    out = np.empty(len(s))
    for a in range(0, len(s), chunk):
        out[a : a + chunk] = _linear_regressors(view[s.starts[a : a + chunk]], net.periodic, net.direction) @ coef
    return out


def band_to_dense(band: np.ndarray, lag: int = 1) -> np.ndarray:
    """Dense N × N Jacobian from the band of :meth:`AxisModel.jacobian` (``dense=False``)."""
    n, h = band.shape
    rows = np.arange(n)[:, None]
    cols = rows - lag - h + 1 + np.arange(h)[None, :]
    dense = np.zeros((n, n))
    inside = (cols > 0) & (cols < n)
    dense[np.broadcast_to(rows, cols.shape)[inside], cols[inside]] = band[inside]
    dense[:, 0] += np.where(cols <= 0, band, 0.0).sum(axis=1)
    return dense


def _float64() -> Any:
    import torch

    return torch.float64


def _run_name(run: Run, k: int) -> str:
    for key in ("file", "name"):
        if key in run.meta:
            return str(run.meta[key])
    return f"run{k}"


def _jsonable(obj: Any) -> Any:
    """Plain JSON types only (what ``torch.load(weights_only=True)`` accepts back)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, str | int | float | bool) or obj is None:
        return obj
    return str(obj)


# --------------------------------------------------------------------------- data sets and the train pipeline


def read_runs(paths: Sequence[Path], progress: bool = True) -> list[Run]:
    """Read MCAP runs (``precomp.logs.read_run``); ``meta["file"]`` names each by its file name."""
    from tqdm import tqdm

    runs = []
    for p in tqdm(paths, desc="read", unit="run", file=sys.stderr, disable=not progress):
        run = read_run(p)
        run.meta["file"] = p.name
        runs.append(run)
    return runs


def _fit_axis(runs: Sequence[Run], axis: str, progress: bool, options: dict[str, Any]) -> AxisModel:
    """One axis's model."""
    return AxisModel(progress=progress, **options).fit(runs, axis)


def _fit_axis_state(runs: Sequence[Run], axis: str, progress: bool, options: dict[str, Any]) -> dict[str, Any]:
    """A pool worker's task: one axis's model as :meth:`AxisModel.state` (the torch module does not pickle)."""
    model = _fit_axis(runs, axis, progress, options)
    return {"state": model.state(), "history": model.history_}


def _from_worker(result: dict[str, Any], options: dict[str, Any]) -> AxisModel:
    model = AxisModel.from_state(result["state"], device=str(options.get("device", "auto")))
    model.history_ = result["history"]
    return model


def train_models(
    runs: Sequence[Run],
    axes: Sequence[str] | None = None,
    progress: bool = True,
    workers: int = 1,
    **options: Any,
) -> dict[str, AxisModel]:
    """One :class:`AxisModel` per axis (default: every axis of the runs), trained with ``options``.

    ``workers`` > 1 trains the axes in parallel processes (each with ``options["threads"]`` torch threads,
    default 1); the models are the same as sequentially (same seeds, same single-threaded arithmetic).
    """
    if not runs:
        raise PrecompError("no runs to train on")
    names = tuple(runs[0].reference.axes)
    for r in runs:
        if tuple(r.reference.axes) != names:
            raise PrecompError(f"runs have different axes: {', '.join(names)} and {', '.join(r.reference.axes)}")

    machine = machine_of_runs(runs)
    todo = list(axes or names)
    for axis in todo:
        axis_index(axis, names)
    models: dict[str, AxisModel] = {}
    if workers > 1 and len(todo) > 1:
        if progress:
            print(f"training the {', '.join(todo)} axes in {min(workers, len(todo))} processes", file=sys.stderr)
        with worker_pool(min(workers, len(todo))) as pool:
            futures = {axis: pool.submit(_fit_axis_state, runs, axis, progress, options) for axis in todo}
            models = {axis: _from_worker(f.result(), options) for axis, f in futures.items()}
    else:
        for axis in todo:
            if progress:
                print(f"training the {axis} axis", file=sys.stderr)
            models[axis] = _fit_axis(runs, axis, progress, options)
    for model in models.values():
        model.meta.update(machine)
    return models


def save_models(
    models: dict[str, AxisModel], out_dir: str | os.PathLike, data: Sequence[Path], **extra: Any
) -> dict[str, Any]:
    """Write ``ann_<axis>.pt`` per model and ``metadata.json`` (each written to a temporary name, then renamed).

    Every model file carries the common metadata too (machine, preset hash, data-set hash), so
    :meth:`AxisModel.load` can check it alone. Returns the metadata written.
    """

    out = Path(out_dir)
    first = next(iter(models.values()))
    machine = {k: first.meta.get(k) for k in ("machine", "preset_hash", "machine_file")}
    common = model_metadata(machine, data, **extra)
    per_axis: dict[str, Any] = {}
    for axis, model in models.items():
        model.meta.update(common)
        model.meta["axis"] = axis
        checksum = model.save(out / f"ann_{axis}.pt")
        per_axis[axis] = {
            "file": f"ann_{axis}.pt",
            "checksum": checksum,
            "validation": model.validation_,
            "train_time_s": model.meta["train_time_s"],
            "epochs_run": model.meta["epochs_run"],
            "n_train_samples": model.meta["n_train_samples"],
            "device": model.meta["device"],
            "periodic": {
                "position_m": list(model.periodic.position_m),
                "force_m": list(model.periodic.force_m),
                "from": model.meta.get("periodic_from", "given"),
            },
            "direction_velocity_m_s": list(model.direction.velocity_m_s),
            "curve": learning_curve(model),
        }
    meta = {
        **common,
        "kind": "ann",
        "rate_hz": first.rate_hz,
        "history": first.history,
        "lag": first.lag,
        "normalisation": first.normalisation,
        "config": first.config(),
        "axes": per_axis,
    }
    write_metadata(out / "metadata.json", meta)
    return meta


def learning_curve(model: AxisModel) -> list[list[float]]:
    """The last training's learning curve for ``metadata.json``: ``[epoch, train RMS, validation RMS]`` per epoch
    (the errors in µm; ``precomp validate-models --plot`` draws it)."""
    return [[int(h["epoch"]), round(float(h["train_rms_um"]), 4), round(float(h["val_rms_um"]), 4)]
            for h in model.history_]  # fmt: skip


def learning_curves(meta: dict[str, Any]) -> dict[str, list[list[list[float]]]]:
    """Per axis of a model folder's ``metadata.json`` (``meta``), each network's learning curve (the folder's own
    first, then its members'; ``[]`` for one trained before curves were recorded)."""
    out: dict[str, list[list[list[float]]]] = {}
    for axis, entry in meta.get("axes", {}).items():
        nets = [entry, *entry.get("members", [])]
        out[axis] = [net.get("curve", []) if isinstance(net.get("curve", []), list) else [] for net in nets]
    return out


def member_file(axis: str, k: int) -> str:
    """File name of an axis's ensemble member ``k`` (0 is ``ann_<axis>.pt``, the folder's own model)."""
    return f"ann_{axis}.pt" if k == 0 else f"ann_{axis}_{k}.pt"


def save_members(
    members: dict[str, Sequence[AxisModel]], out_dir: str | os.PathLike, data: Sequence[Path]
) -> dict[str, Any]:
    """Add ensemble members to a model folder that :func:`save_models` wrote: ``ann_<axis>_<k>.pt`` (k = 1, 2, …)
    and their checksums, seeds, data-set hashes and validation errors under ``metadata.json``'s
    ``axes.<axis>.members``.

    ``data``: the runs the members were trained on (their hash is recorded, as :func:`save_models` does for the
    folder's own models). Each file is written under a temporary name and renamed, ``metadata.json`` last, so that
    a crash leaves the folder as it was.
    """
    out = Path(out_dir)
    meta = read_metadata(out / "metadata.json")
    first = next(iter(next(iter(members.values()))))
    machine = {k: first.meta.get(k) for k in ("machine", "preset_hash", "machine_file")}
    common = model_metadata(machine, data)
    for axis, models in members.items():
        if axis not in meta.get("axes", {}):
            raise PrecompError(f"{out / 'metadata.json'}: no model of axis {axis!r} to add members to")
        listed = []
        for k, model in enumerate(models, start=1):
            model.meta.update(common, axis=axis)
            checksum = model.save(out / member_file(axis, k))
            entry = {"file": member_file(axis, k), "checksum": checksum, "seed": model.seed}
            listed.append(
                {
                    **entry,
                    "dataset_hash": common["dataset_hash"],
                    "validation": model.validation_,
                    "curve": learning_curve(model),
                }
            )
        meta["axes"][axis]["members"] = listed
    write_metadata(out / "metadata.json", meta)
    return meta
