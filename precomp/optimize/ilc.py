"""Iterative learning control from trial runs of one contour: the model-based update and the lifted LTI comparison.

After a trial (the reference r_k played on the machine, the output y_k measured) the reference is updated so that
the next trial tracks better. Both updates keep stage 2's fixed time grid: r and y are N samples at the models'
rate, and sample i of every trial is the same instant of the same time law, so a residual measured on one
reference is "shifted to the current reference" by taking the same sample index.

- **Model-based ILC** (:class:`AnnILC`, ``precomp refine --method ann``): each axis's model is corrected by the
  trials' residual, :class:`CorrectedModel` γ(r) + b, b = Q(ē), ē the mean of y_j − γ(r_j) over the latest
  ``[ilc] memory`` trials (per axis, m); the correction is constant in r, so its Jacobian is the ANN's own. Then
  (``[ilc] update``) either
  - ``"gauss_newton"`` (the default): one regularised Gauss-Newton step on the reference through the ANNs'
    Jacobian J at r_k, r_{k+1} = r_k + step · Q[(JᵀJ + w λ_max I)⁻¹ Jᵀ e] per axis, e the corrected models'
    error at r_k (to stage 2's target Ξ̄, or to the nearest contour point: ``[ilc] target``), Q the zero-phase
    low-pass (:class:`RobustnessFilter`, its cut-off raised where the path is slow); with ``memory`` 1 this is
    classic ILC on the latest trial's measured error with the ANN as its learning filter; or
  - ``"stage2"``: stage 2 solved again through the corrected models, warm-started at r_k (its tolerance band,
    bounds and smoothness penalty shape the update as they shaped the first try).
- **Lifted norm-optimal ILC** (:class:`LiftedILC`, ``--method lti``): r_{k+1} = r_k + step · (GᵀG + w I)⁻¹ Gᵀ e_k,
  G the lifted impulse response (2N × 2N, both axes coupled) of the LTI model and e_k trial k's measured contour
  error (each sample's nearest contour point minus the sample), low-passed.

Every update is held to the machine's limits and to the tolerance (:func:`backtrack`): where a step breaks either,
it is halved there (over the ``[trials] influence_s`` before each offending sample) until it does not, at most
``[trials] max_backtracks`` times, after which the previous reference is kept there; elsewhere the whole step
stands. Where the latest trial left the tolerance, the Gauss-Newton update takes ``[ilc] out_of_tolerance_step``
instead of ``step`` there on each axis that moves (:func:`influence_window`, :func:`axes_moving`).
Settings: ``refine.toml`` (:class:`RefineSettings`). All values SI.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from precomp import _config
from precomp.errors import PrecompError
from precomp.geometry import Contour
from precomp.metrics import closest, deviation
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import OptimizerSettings, default_settings
from precomp.optimize.stage2 import Stage2Start, predict, solve_stage2
from precomp.trajectory import Trajectory, check_limits

CONFIG_PATH = Path(__file__).with_name("refine.toml")
METHODS = ("ann", "lti")


# --------------------------------------------------------------------------- settings


ANN_UPDATES = ("gauss_newton", "stage2")
GN_TARGETS = ("time_law", "contour")


@dataclass(frozen=True)
class AnnILCSettings:
    """``[ilc]``: the model-based update's form (``update``), its step, the zero-phase low-pass (Hz) of the mean
    residual and of the step, how many trials it averages, the Gauss-Newton step's input weight (relative to
    λ_max) and target, the low-pass's higher cut-off (Hz) where the target is slower than ``corner_speed_m_s``
    (m/s), and the step taken where the latest trial left the tolerance."""

    update: str
    step: float
    lowpass_hz: float
    lowpass_order: int
    memory: int
    weight_input: float
    target: str
    corner_lowpass_hz: float
    corner_speed_m_s: float
    out_of_tolerance_step: float


@dataclass(frozen=True)
class LiftedILCSettings:
    """``[lti]``: the lifted ILC's input weight (relative to the largest eigenvalue of GᵀG), step and low-pass."""

    weight_input: float
    step: float
    lowpass_hz: float
    lowpass_order: int


@dataclass(frozen=True)
class TrialSettings:
    """``[trials]``: how many times a step that breaks the limits or the tolerance is halved where it does, and how
    long before an offending sample (s) the changes of the reference that move it are taken to lie."""

    max_backtracks: int
    influence_s: float


@dataclass(frozen=True)
class ApproachSettings:
    """``[approach]``: how far before the contour's start every run begins (m; 0: at the start, from rest), back
    along each axis's first move, and the dwell at the start after the travel move that arrives there (s)."""

    distance_m: float
    dwell_s: float


@dataclass(frozen=True)
class FloorSettings:
    """``[floor]``: the seeds of the floor's runs (``seeds`` of them from ``first_seed``)."""

    seeds: int
    first_seed: int


@dataclass(frozen=True)
class RefineSettings:
    """All of ``refine.toml`` (keys documented there)."""

    ilc: AnnILCSettings
    lti: LiftedILCSettings
    trials: TrialSettings
    approach: ApproachSettings
    floor: FloorSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> RefineSettings:
        """The settings of ``path`` (default: the package's ``refine.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line."""
        for name, t in (("ilc", self.ilc), ("lti", self.lti)):
            if not t.step > 0 or not t.lowpass_hz >= 0 or t.lowpass_order < 1:
                raise PrecompError(f"refine.toml [{name}]: need step > 0, lowpass_hz >= 0 and lowpass_order >= 1")
        if self.ilc.update not in ANN_UPDATES:
            raise PrecompError(f"refine.toml [ilc]: update is one of {', '.join(ANN_UPDATES)}, got {self.ilc.update!r}")
        if self.ilc.target not in GN_TARGETS:
            raise PrecompError(f"refine.toml [ilc]: target is one of {', '.join(GN_TARGETS)}, got {self.ilc.target!r}")
        if not (self.ilc.corner_lowpass_hz >= 0 and self.ilc.corner_speed_m_s >= 0):
            raise PrecompError("refine.toml [ilc]: corner_lowpass_hz and corner_speed_m_s must be >= 0 (0: off)")
        if 0 < self.ilc.corner_lowpass_hz < self.ilc.lowpass_hz:
            raise PrecompError(
                f"refine.toml [ilc]: corner_lowpass_hz ({self.ilc.corner_lowpass_hz:g}) must be 0 (off) or at least "
                f"lowpass_hz ({self.ilc.lowpass_hz:g})"
            )
        if not self.ilc.out_of_tolerance_step > 0:
            raise PrecompError(
                f"refine.toml [ilc]: out_of_tolerance_step must be > 0, got {self.ilc.out_of_tolerance_step:g}"
            )
        if self.ilc.memory < 0:
            raise PrecompError(f"refine.toml [ilc]: memory must be >= 0 (0: every trial), got {self.ilc.memory}")
        if not (self.lti.weight_input >= 0 and self.ilc.weight_input >= 0):
            raise PrecompError("refine.toml: [ilc] and [lti] weight_input must be >= 0")
        if not (self.approach.distance_m >= 0 and self.approach.dwell_s >= 0):
            raise PrecompError("refine.toml [approach]: distance_m and dwell_s must be >= 0 (distance 0: off)")
        if self.trials.max_backtracks < 0 or not self.trials.influence_s >= 0:
            raise PrecompError("refine.toml [trials]: need max_backtracks >= 0 and influence_s >= 0")
        if self.floor.seeds < 2 or self.floor.first_seed < 0:
            raise PrecompError("refine.toml [floor]: need seeds >= 2 and first_seed >= 0")

    def with_ilc(self, **changes: Any) -> RefineSettings:
        """A validated copy with ``[ilc]`` keys changed."""
        out = _config.replace(self, "refine", ilc=_config.replace(self.ilc, "refine [ilc]", **changes))
        out.validate()
        return out

    def with_approach(self, **changes: Any) -> RefineSettings:
        """A validated copy with ``[approach]`` keys changed."""
        out = _config.replace(self, "refine", approach=_config.replace(self.approach, "refine [approach]", **changes))
        out.validate()
        return out

    def with_trials(self, **changes: Any) -> RefineSettings:
        """A validated copy with ``[trials]`` keys changed."""
        out = _config.replace(self, "refine", trials=_config.replace(self.trials, "refine [trials]", **changes))
        out.validate()
        return out

    def with_lti(self, **changes: Any) -> RefineSettings:
        """A validated copy with ``[lti]`` keys changed."""
        out = _config.replace(self, "refine", lti=_config.replace(self.lti, "refine [lti]", **changes))
        out.validate()
        return out


@functools.cache
def refine_settings() -> RefineSettings:
    """The package's ``refine.toml`` (read once)."""
    return RefineSettings.load()


# --------------------------------------------------------------------------- the corrected model


class CorrectedModel:
    """A stage-2 sequence model plus a fixed bias: ``predict(r) = model.predict(r) + bias_m`` (m).

    ``bias_m`` (N,) is on the reference's grid: it applies to references of exactly N samples, sample by sample
    (stage 2 keeps the time grid, so sample i is the same instant on every trial). The Jacobian is the model's
    own. Stage 2's fast paths see what the model has: ``lag``, ``jacobian(r, dense=False)`` (the band),
    ``windows`` / ``jacobian_windows`` (outputs and band in one pass) exist here exactly when they exist on the
    model; every other attribute is the model's. Stage 2 must evaluate the whole horizon in one piece
    (:func:`full_horizon`): a window's sequence does not start at sample 0.
    """

    def __init__(self, model: Any, bias_m: np.ndarray) -> None:
        self.model = model
        self.bias_m = np.asarray(bias_m, dtype=float).reshape(-1)
        if not np.all(np.isfinite(self.bias_m)):
            raise PrecompError("ILC: the model correction has NaN or infinite values")
        band = "dense" in _parameters(model.jacobian)
        self.jacobian: Callable[..., np.ndarray] = self._band_jacobian if band else self._dense_jacobian
        if hasattr(model, "jacobian_windows") and hasattr(model, "windows"):
            self.windows = model.windows
            self.jacobian_windows = self._jacobian_windows

    def __getattr__(self, name: str) -> Any:
        if name == "model":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.model, name)

    def _bias(self, n: int) -> np.ndarray:
        if n != self.bias_m.size:
            raise PrecompError(
                f"ILC: a corrected model predicts references of {self.bias_m.size} samples, got {n} "
                "(stage 2 must solve the whole horizon in one window)"
            )
        return self.bias_m

    def predict(self, r: np.ndarray) -> np.ndarray:
        """γ(r) + bias (N,), m."""
        out = np.asarray(self.model.predict(r), dtype=float)
        return out + self._bias(out.size)

    def _band_jacobian(self, r: np.ndarray, dense: bool = True) -> np.ndarray:
        return self.model.jacobian(r, dense=dense)

    def _dense_jacobian(self, r: np.ndarray) -> np.ndarray:
        return self.model.jacobian(r)

    def _jacobian_windows(self, windows_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, band = self.model.jacobian_windows(windows_m)
        y = np.asarray(y, dtype=float)
        return y + self._bias(y.size), band


def _parameters(fn: Any) -> Sequence[str]:
    import inspect

    try:
        return list(inspect.signature(fn).parameters)
    except (TypeError, ValueError):
        return []


def full_horizon(settings: OptimizerSettings, n: int) -> OptimizerSettings:
    """``settings`` with stage 2 solving ``n`` samples in one window (what a :class:`CorrectedModel` needs)."""
    if n <= settings.stage2.full_horizon_max_samples:
        return settings
    return settings.with_stage2(full_horizon_max_samples=n)


# --------------------------------------------------------------------------- filters and errors


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float, order: int) -> np.ndarray:
    """Zero-phase Butterworth low-pass of ``x`` (N,) or (N, axes) along time (forward-backward, scipy's
    ``sosfiltfilt``, odd extension at the ends); ``cutoff_hz`` 0 or at/above Nyquist returns ``x`` unchanged."""
    from scipy.signal import butter, sosfiltfilt

    x = np.asarray(x, dtype=float)
    if cutoff_hz <= 0 or cutoff_hz >= 0.5 * rate_hz:
        return x.copy()
    sos = butter(order, cutoff_hz, fs=rate_hz, output="sos")
    pad = min(3 * (2 * len(sos) + 1), x.shape[0] - 1)
    return np.asarray(sosfiltfilt(sos, x, axis=0, padlen=max(pad, 0)))


# The slow window's edges are blurred over this long (a Gaussian's σ), the scale of the 40 Hz filter's impulse
# response, so that blending the two filters does not put a step into the update.
_WINDOW_EDGE_S = 0.01


def _blurred(mask: np.ndarray, rate_hz: float) -> np.ndarray:
    """A 0/1 mask (N,) or (N, axes) along time as weights in [0, 1]: its edges blurred over ``_WINDOW_EDGE_S`` (a
    Gaussian, doubled and clipped, so that the inside stays 1 and the mask's span does not shrink)."""
    from scipy.ndimage import gaussian_filter1d

    return np.clip(2.0 * gaussian_filter1d(np.asarray(mask, dtype=float), _WINDOW_EDGE_S * rate_hz, axis=0), 0.0, 1.0)


def path_speed(target_m: np.ndarray, rate_hz: float) -> np.ndarray:
    """The speed along a sampled path (N,), m/s, of its samples (N, 2), m, at ``rate_hz`` (central differences)."""
    return np.linalg.norm(np.gradient(np.asarray(target_m, dtype=float), axis=0), axis=1) * rate_hz


class RobustnessFilter:
    """The update's zero-phase low-pass Q, its cut-off raised where the target is slow (m in, m out).

    Q(x) = L(x) + w ⊙ (L_c(x) − L(x)), L the Butterworth low-pass at ``cutoff_hz`` (:func:`lowpass`), L_c the
    same at ``corner_cutoff_hz``, w (N,) in [0, 1] one where the target's path speed is below ``corner_speed_m_s``
    (corners and reversals), zero where it is faster, its edges blurred over ``_WINDOW_EDGE_S``. Why: the models
    mispredict the machine's response above about 40 Hz (without a low-pass the loop diverges, and 100 Hz along the
    whole path measured worse than 40), while at a corner the error is a spike of a few samples that 40 Hz cannot
    follow; the high-frequency change stays local.
    ``corner_cutoff_hz`` 0 (or a speed of 0) gives L alone. ``target_m`` (N, 2) is stage 2's target Ξ̄.
    """

    def __init__(
        self,
        target_m: np.ndarray,
        rate_hz: float,
        cutoff_hz: float,
        order: int,
        corner_cutoff_hz: float = 0.0,
        corner_speed_m_s: float = 0.0,
    ) -> None:
        self.rate_hz, self.cutoff_hz, self.order, self.corner_cutoff_hz = rate_hz, cutoff_hz, order, corner_cutoff_hz
        w = _blurred(path_speed(target_m, rate_hz) < corner_speed_m_s, rate_hz)
        self.weight = w if corner_cutoff_hz > cutoff_hz > 0 and corner_speed_m_s > 0 else np.zeros_like(w)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Q(x) for x (N,) or (N, axes) on the target's N samples."""
        plain = lowpass(x, self.rate_hz, self.cutoff_hz, self.order)
        if not self.weight.any():
            return plain
        w = self.weight if np.ndim(x) == 1 else self.weight[:, None]
        return plain + w * (lowpass(x, self.rate_hz, self.corner_cutoff_hz, self.order) - plain)


def contour_error(output_m: np.ndarray, contour: Contour) -> np.ndarray:
    """Each output sample's nearest contour point minus the sample (N, 2), m: the contour error as a vector."""
    c = closest(output_m, contour)
    return contour.at(c.progress_m) - np.asarray(output_m, dtype=float)


def mean_residual(
    references: Sequence[np.ndarray], measured: Sequence[np.ndarray], models: Sequence[Any]
) -> np.ndarray:
    """ē (N, 2) m: the mean over trials of y_j − γ(r_j), γ the (uncorrected) models' prediction."""
    if not references or len(references) != len(measured):
        raise PrecompError(f"ILC: need one measured output per reference, got {len(references)} and {len(measured)}")
    res = [
        np.asarray(y, dtype=float) - predict(models, np.asarray(r, dtype=float))
        for r, y in zip(references, measured, strict=True)
    ]
    return np.mean(res, axis=0)


# --------------------------------------------------------------------------- the step's safeguard


@dataclass(frozen=True)
class Update:
    """One ILC update: the next reference r (N, 2) m, the least share α of the proposed step kept at any sample (1:
    the whole step everywhere; 0: the previous reference again somewhere), its predicted output (N, 2) m (the
    corrected model's or the LTI's) and a note."""

    r: np.ndarray
    alpha: float
    predicted: np.ndarray
    note: str = ""


@dataclass(frozen=True)
class Rejection:
    """Why a reference is refused (one line), and the samples (indices) that break the limits or the tolerance."""

    why: str
    samples: np.ndarray


def influence_window(samples: np.ndarray, n: int, rate_hz: float, influence_s: float) -> np.ndarray:
    """(n,) weights in [0, 1]: one from ``influence_s`` before to ``_WINDOW_EDGE_S`` after each of ``samples`` (the
    changes of a causal system's input that move an output sample lie before it), zero elsewhere, the edges blurred
    over ``_WINDOW_EDGE_S`` (so that a step weighted by it has no jump)."""
    w = np.zeros(n)
    before, after = int(round(influence_s * rate_hz)), int(round(_WINDOW_EDGE_S * rate_hz))
    for j in np.unique(np.asarray(samples, dtype=int)):
        w[max(0, j - before) : j + after + 1] = 1.0
    return _blurred(w, rate_hz) if w.any() else w


def axes_moving(target_m: np.ndarray, rate_hz: float, rest_m_s: float) -> np.ndarray:
    """(N, axes) weights in [0, 1]: one where that axis's target (N × axes, m) moves at ``rest_m_s`` (m/s) or faster
    (``[stage2] start_rest_m_s``), zero where it rests, the edges blurred over ``_WINDOW_EDGE_S``."""
    return _blurred(np.abs(np.gradient(np.asarray(target_m, dtype=float), axis=0)) * rate_hz >= rest_m_s, rate_hz)


def _cut_regions(share: np.ndarray, rate_hz: float) -> str:
    """Where ``share`` (N,) is visibly below 1 (by more than 0.1 %), as up to three time spans, s."""
    cut = share < 0.999
    edges = np.flatnonzero(np.diff(np.concatenate([[0], cut.astype(int), [0]])))
    spans = [f"{a / rate_hz:.3f}-{(b - 1) / rate_hz:.3f} s" for a, b in zip(edges[::2], edges[1::2], strict=True)]
    return ", ".join(spans[:3]) + (f" and {len(spans) - 3} more" if len(spans) > 3 else "")


def backtrack(
    r_old: np.ndarray,
    r_new: np.ndarray,
    rejects: Callable[[np.ndarray], Rejection | None],
    max_halvings: int,
    window: Callable[[np.ndarray], np.ndarray],
    rate_hz: float,
) -> tuple[np.ndarray, np.ndarray, str]:
    """r_old + s ⊙ (r_new − r_old), s (N,) the share of the step kept at each sample: 1 where ``rejects`` finds
    nothing wrong; where it refuses (a :class:`Rejection`), s is halved over ``window(samples)`` ((N,) weights in
    [0, 1]: fractional halvings at its edges) and tried again, at most ``max_halvings`` times per sample, after
    which s is 0 there (the previous reference). If that is refused too, r_old everywhere. A step that breaks the
    tolerance at one corner no longer shrinks everywhere else. Returns (r, s, note): the note names the first
    rejection and where the step was cut (times at ``rate_hz``) when any s < 1."""
    halvings = np.zeros(r_old.shape[0])
    first = ""
    for _ in range(4 * (max_halvings + 1)):  # each round cuts where it is refused; a few places may take turns
        share = np.where(halvings > max_halvings + 1e-9, 0.0, 0.5**halvings)
        r = r_old + share[:, None] * (r_new - r_old)
        rejection = rejects(r)
        if rejection is None:
            if share.min() >= 1.0:
                return r, share, ""
            return r, share, f"step cut to {share.min():.3g} of it at {_cut_regions(share, rate_hz)} ({first})"
        first = first or rejection.why
        halvings += window(rejection.samples)
    return r_old.copy(), np.zeros_like(halvings), f"no step kept, the previous reference is played again ({first})"


def _limits_and_tolerance(
    problem: ContourProblem, output_of: Callable[[np.ndarray], np.ndarray], current: np.ndarray
) -> Callable[[np.ndarray], Rejection | None]:
    """A ``rejects`` for :func:`backtrack`: the machine's limits on r, then the predicted output within μ, or,
    where the current reference's output (``current``, N × 2 m) is already outside μ, not further out than it."""
    allowed = max(problem.tol_m, float(np.max(deviation(current, problem.contour)))) * 1.001

    def rejects(r: np.ndarray) -> Rejection | None:
        viol = check_limits(Trajectory(r, rate_hz=problem.rate_hz), problem.limits)
        if viol:
            return Rejection(viol[0].describe(), np.array([min(v.sample, r.shape[0] - 1) for v in viol]))
        dev = deviation(output_of(r), problem.contour)
        if float(np.max(dev)) > allowed:
            return Rejection(
                f"predicted L∞ {float(np.max(dev)) * 1e6:.1f} µm above the tolerance {allowed * 1e6:.1f} µm",
                np.flatnonzero(dev > allowed),
            )
        return None

    return rejects


def _held_step(
    problem: ContourProblem,
    settings: RefineSettings,
    r_k: np.ndarray,
    r_new: np.ndarray,
    rejects: Callable[[np.ndarray], Rejection | None],
) -> tuple[np.ndarray, float, str]:
    """:func:`backtrack` with ``refine.toml [trials]``'s halvings and window: (r, least share kept, note)."""
    n, rate = r_k.shape[0], problem.rate_hz

    def window(samples: np.ndarray) -> np.ndarray:
        return influence_window(samples, n, rate, settings.trials.influence_s)

    r, share, note = backtrack(r_k, r_new, rejects, settings.trials.max_backtracks, window, rate)
    return r, float(share.min()), note


# --------------------------------------------------------------------------- model-based ILC


class AnnILC:
    """The model-based update: stage 2 again, through the ANNs corrected by the trials' mean residual.

    ``start`` gives stage 2's target Ξ̄ and tangent angles (stage 1's time law resampled, as for the first try);
    the reference is warm-started at the latest one. ``settings`` is ``refine.toml``, ``optimizer`` the
    optimizer's settings (stage 2's, made to solve the whole horizon in one window).
    """

    def __init__(
        self,
        problem: ContourProblem,
        models: Sequence[Any],
        start: Stage2Start,
        settings: RefineSettings | None = None,
        optimizer: OptimizerSettings | None = None,
    ) -> None:
        self.problem, self.models, self.start = problem, tuple(models), start
        self.settings = settings if settings is not None else refine_settings()
        base = optimizer if optimizer is not None else default_settings()
        self.optimizer = full_horizon(base, start.target.shape[0])
        cfg = self.settings.ilc
        self.q = RobustnessFilter(
            start.target, problem.rate_hz, cfg.lowpass_hz, cfg.lowpass_order, cfg.corner_lowpass_hz,
            cfg.corner_speed_m_s,
        )  # fmt: skip
        self.moving = axes_moving(start.target, problem.rate_hz, self.optimizer.stage2.start_rest_m_s)

    def bias(self, references: Sequence[np.ndarray], measured: Sequence[np.ndarray]) -> np.ndarray:
        """b = Q(ē) (N, 2), m (Q the :class:`RobustnessFilter`), times ``[ilc] step`` for the stage-2 update (the
        Gauss-Newton one scales its step on r instead)."""
        cfg = self.settings.ilc
        m = len(references) if cfg.memory <= 0 else cfg.memory
        e = mean_residual(references[-m:], measured[-m:], self.models)
        scale = cfg.step if cfg.update == "stage2" else 1.0
        return scale * self.q(e)

    def update(
        self,
        references: Sequence[np.ndarray],
        measured: Sequence[np.ndarray],
        progress: Callable[[str], None] | None = None,
    ) -> Update:
        """The next reference after the trials so far (``references[j]`` played, ``measured[j]`` its output)."""
        b = self.bias(references, measured)
        corrected = tuple(CorrectedModel(m, b[:, a]) for a, m in enumerate(self.models))
        r_k = np.asarray(references[-1], dtype=float)
        if self.settings.ilc.update == "stage2":
            r_new, note = self._stage2(corrected, r_k, progress)
        else:
            r_new, note = self._gauss_newton(corrected, r_k, np.asarray(measured[-1], dtype=float)), ""
        rejects = _limits_and_tolerance(self.problem, lambda r: predict(corrected, r), predict(corrected, r_k))
        r, alpha, why = _held_step(self.problem, self.settings, r_k, r_new, rejects)
        if note:  # stage 2 kept its warm start: no step
            alpha = 0.0
        return Update(r, alpha, predict(corrected, r), "; ".join(n for n in (note, why) if n))

    def _stage2(
        self, corrected: Sequence[CorrectedModel], r_k: np.ndarray, progress: Callable[[str], None] | None
    ) -> tuple[np.ndarray, str]:
        """Stage 2 solved again through the corrected models, warm-started at r_k: (r, note)."""
        start = Stage2Start(self.start.target, r_k, self.start.alpha)

        def on_iter(iterations: int, done: int, total: int) -> None:
            if progress is not None:
                progress(f"ILC stage 2: iteration {iterations}")

        s2 = solve_stage2(self.problem, corrected, start, self.optimizer, progress=on_iter)
        return (s2.r, "") if s2.improved else (r_k.copy(), f"stage 2: {s2.message}")

    def _gauss_newton(self, corrected: Sequence[CorrectedModel], r_k: np.ndarray, latest_m: np.ndarray) -> np.ndarray:
        """r_k + β ⊙ Q[(JᵀJ + w λ_max I)⁻¹ Jᵀ e] per axis: e the corrected models' error at r_k (``[ilc]
        target``: to stage 2's target Ξ̄, "time_law", or each sample to its nearest contour point, "contour"), J the
        ANN's Jacobian at r_k, Q the :class:`RobustnessFilter` (``[ilc] lowpass_hz``, ``corner_lowpass_hz`` where the
        target is slow: the models do not predict the machine's response above them), β (N × 2) the step: ``[ilc]
        step``, and ``out_of_tolerance_step`` over the :func:`influence_window` of the samples where the latest
        trial's output (``latest_m``, N × 2 m) left the tolerance, on each axis where its target moves
        (:func:`axes_moving`): there the error is no run-to-run noise, whose learning the smaller step limits; an
        axis at rest keeps ``step``, since friction holds it where a pulse of its reference leaves it, which the
        networks do not predict."""
        cfg = self.settings.ilc
        y = predict(corrected, r_k)
        e = contour_error(y, self.problem.contour) if cfg.target == "contour" else self.start.target - y
        dr = self.direction(corrected, r_k, e)
        out = np.flatnonzero(deviation(latest_m, self.problem.contour) > self.problem.tol_m)
        w = influence_window(out, r_k.shape[0], self.problem.rate_hz, self.settings.trials.influence_s)
        beta = cfg.step + (cfg.out_of_tolerance_step - cfg.step) * w[:, None] * self.moving
        return r_k + beta * self.q(dr)

    def direction(self, corrected: Sequence[CorrectedModel], r_k: np.ndarray, e: np.ndarray) -> np.ndarray:
        """The Gauss-Newton change of r (N × 2, m) that moves the corrected models' output at r_k by e (N × 2, m),
        each axis through its own ANN's Jacobian, before the filter and the step."""
        w = self.settings.ilc.weight_input
        return np.column_stack(
            [gauss_newton_step(dense_jacobian(m, r_k[:, a]), e[:, a], w) for a, m in enumerate(corrected)]
        )


def dense_jacobian(model: Any, r: np.ndarray) -> np.ndarray:
    """d predict / d r (N × N) of a sequence model at r (N,), whether its ``jacobian`` has a band form or not."""
    if "dense" in _parameters(model.jacobian):
        return np.asarray(model.jacobian(r, dense=True), dtype=float)
    return np.asarray(model.jacobian(r), dtype=float)


def gauss_newton_step(J: np.ndarray, e: np.ndarray, weight: float) -> np.ndarray:
    """(JᵀJ + w λ_max I)⁻¹ Jᵀ e: the regularised least-squares change of the input that moves the output by e
    (J N × N, e (N,)); ``weight`` w is relative to λ_max, the largest eigenvalue of JᵀJ."""
    import scipy.linalg

    JtJ = J.T @ J
    lam = float(np.linalg.norm(J, 2)) ** 2
    return np.asarray(scipy.linalg.solve(JtJ + weight * lam * np.eye(J.shape[1]), J.T @ e, assume_a="pos"))


# --------------------------------------------------------------------------- lifted LTI ILC


def lifted_response(lti: Any, n: int, rate_hz: float) -> np.ndarray:
    """The LTI model's lifted map from the reference to the output over ``n`` samples, (n·ny × n·nu), blocks
    ordered axis by axis (x samples, then y samples), m/m.

    Zero-order hold at ``rate_hz``, from rest at r_0 (as :meth:`LTIModel.simulate`): y_i = D r_i +
    Σ_{j<i} C A^{i-1-j} B r_j + C A^i x_ss(r_0), x_ss = (I − A)⁻¹ B r_0, so column 0 also collects the initial
    state's response.
    """
    Ad, Bd, C, D = lti.discretize(rate_hz)
    nx, nu, ny = Ad.shape[0], Bd.shape[1], C.shape[0]
    markov = np.empty((n, ny, nu))  # h_0 = D, h_k = C A^{k-1} B
    free = np.empty((n, ny, nu))  # C A^i (I - A)^-1 B: the initial state's response to r_0
    markov[0] = D
    x_ss = np.linalg.solve(np.eye(nx) - Ad, Bd)
    AkB, Akx = Bd.copy(), x_ss.copy()
    for k in range(n):
        free[k] = C @ Akx
        Akx = Ad @ Akx
        if k + 1 < n:
            markov[k + 1] = C @ AkB
            AkB = Ad @ AkB
    i = np.arange(n)[:, None] - np.arange(n)[None, :]
    G = np.where((i >= 0)[:, :, None, None], markov[np.clip(i, 0, None)], 0.0)  # (n, n, ny, nu)
    G[:, 0] += free
    return G.transpose(2, 0, 3, 1).reshape(ny * n, nu * n)


def lifted_ilc_update(G: np.ndarray, e: np.ndarray, weight: float, step: float = 1.0) -> np.ndarray:
    """The norm-optimal step Δr = step · (GᵀG + w λ_max I)⁻¹ Gᵀ e (N, 2), m, for the error e (N, 2), m (both
    axes stacked as ``G``'s blocks); ``weight`` w is relative to λ_max, the largest eigenvalue of GᵀG."""
    import scipy.linalg

    n = e.shape[0]
    GtG = G.T @ G
    lam = float(np.linalg.norm(G, 2)) ** 2
    rhs = G.T @ e.T.reshape(-1)
    dr = scipy.linalg.solve(GtG + weight * lam * np.eye(GtG.shape[0]), rhs, assume_a="pos")
    return step * dr.reshape(-1, n).T


class LiftedILC:
    """The classic comparison: lifted norm-optimal ILC on the LTI model, from each trial's measured contour error.

    Only the latest trial enters an update (the textbook law); its error is low-passed first. The predicted output
    of a step is y_k + G Δr (the measured output moved by the model's response), checked against the tolerance.
    """

    def __init__(self, problem: ContourProblem, lti: Any, n: int, settings: RefineSettings | None = None) -> None:
        if lti is None:
            raise PrecompError("ILC --method lti: the models have no LTI model (lti.json)")
        self.problem = problem
        self.settings = settings if settings is not None else refine_settings()
        self.G = lifted_response(lti, n, problem.rate_hz)

    def update(
        self,
        references: Sequence[np.ndarray],
        measured: Sequence[np.ndarray],
        progress: Callable[[str], None] | None = None,
    ) -> Update:
        """The next reference after the latest trial (``references[-1]`` played, ``measured[-1]`` its output)."""
        cfg = self.settings.lti
        r_k, y_k = np.asarray(references[-1], dtype=float), np.asarray(measured[-1], dtype=float)
        e = lowpass(contour_error(y_k, self.problem.contour), self.problem.rate_hz, cfg.lowpass_hz, cfg.lowpass_order)
        dr = lifted_ilc_update(self.G, e, cfg.weight_input, cfg.step)
        n = r_k.shape[0]

        def output_of(r: np.ndarray) -> np.ndarray:
            return y_k + (self.G @ (r - r_k).T.reshape(-1)).reshape(-1, n).T

        rejects = _limits_and_tolerance(self.problem, output_of, y_k)
        r, alpha, note = _held_step(self.problem, self.settings, r_k, r_k + dr, rejects)
        return Update(r, alpha, output_of(r), note)
