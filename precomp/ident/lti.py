"""Closed-loop LTI model of the machine, reference -> measured position, by subspace identification.

The paper (§3.1) models the closed loop as a continuous-time state-space model
``dz/dt = A z + B r``, ``gamma = C z + D r`` with a 4-state hidden ``z`` (chosen "empirically, noting that
increasing the model order further has diminishing returns"), identified with MATLAB's n4sid. Here:

0. **The order** is chosen by that rule on each machine's data unless it is given: each candidate of
   ``lti.toml [order]`` is identified on the runs less a held-out share and the smallest one whose free-run
   error on the held-out runs is within a tolerance of the best is kept (:meth:`SubspaceIdentifier.select_order`).

1. **PO-MOESP** (past-outputs MOESP, Verhaegen 1994) estimates the extended observability matrix,
   hence A and C, from the R factor of the block-Hankel data matrix ``[U_f; U_p; Y_p; Y_f]``.
   That R factor is accumulated by block-wise QR over all runs, chunk by chunk
   (``R = qr([R; new rows])``), so memory does not grow with the amount of data and runs of any
   length are stacked as separate experiments. PO-MOESP rather than N4SID: its weighting gives a
   consistent A, C for white output noise and for the coloured process noise of a closed loop
   seen from the reference (the reference is uncorrelated with the noise), and it needs only
   one SVD of one block of the R factor.
2. **B and D** by linear least squares on the simulation error (streamed QR again), with each run
   starting at rest: the initial state is the steady state of the run's first reference sample,
   which is linear in B, so no initial state per run is estimated.
3. Optionally (default) an **output-error refinement**: scipy ``least_squares`` on the free-run
   simulation error, from the subspace model, on a bounded subset of whole runs.
4. **Continuous time** by the exact inverse of the zero-order hold (matrix logarithm of the
   augmented ``[[Ad, Bd], [0, I]]``); discrete poles on the negative real axis have no real
   logarithm and are refused.

All signals are absolute positions in m (the closed loop's DC gain is about I); times in s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from precomp import _config
from precomp._files import atomic_write
from precomp.errors import PrecompError
from precomp.ident.io import check_machine
from precomp.logs import Run
from precomp.machine import setpoints
from precomp.trajectory import DEFAULT_RATE_HZ

FORMAT = "precomp.lti/1"
CONFIG_PATH = Path(__file__).with_name("lti.toml")

#: samples per block of the block-wise simulator (one Python step per block)
_SIM_BLOCK = 64
#: samples per chunk when streaming a run through a simulation
_SIM_CHUNK = 1 << 16

Pair = tuple[np.ndarray, np.ndarray]


# --------------------------------------------------------------------------- discrete simulation


def _block_operators(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, L: int) -> tuple[np.ndarray, ...]:
    """Lifted operators of a batch of discrete systems over blocks of L samples.

    Shapes: A (p,n,n), B (p,n,nu), C (p,ny,n), D (p,ny,nu). Returns
    ``AL`` (p,n,n) = A^L, ``G`` (p,n,L*nu) mapping a block's inputs to the next block's start state,
    ``O`` (p,L*ny,n) mapping a block's start state to its outputs and ``T`` (p,L*ny,L*nu), the
    block Toeplitz matrix of Markov parameters (D on the diagonal).
    """
    p, n, nu = B.shape
    ny = C.shape[1]
    powers = np.empty((p, L + 1, n, n))
    powers[:, 0] = np.eye(n)
    for k in range(1, L + 1):
        powers[:, k] = powers[:, k - 1] @ A
    O = np.einsum("pyn,pknm->pkym", C, powers[:, :L]).reshape(p, L * ny, n)  # noqa: E741
    AB = powers[:, :L] @ B[:, None]  # (p, L, n, nu): A^k B
    G = AB[:, ::-1].transpose(0, 2, 1, 3).reshape(p, n, L * nu)  # input s -> A^(L-1-s) B
    markov = np.concatenate([D[:, None], np.einsum("pyn,pknu->pkyu", C, AB[:, : L - 1])], axis=1)  # (p,L,ny,nu)
    k_idx, s_idx = np.meshgrid(np.arange(L), np.arange(L), indexing="ij")
    lag = k_idx - s_idx
    T = markov[:, np.clip(lag, 0, None)]  # (p, L, L, ny, nu) indexed [k, s]
    T = np.where((lag >= 0)[None, :, :, None, None], T, 0.0)
    T = T.transpose(0, 1, 3, 2, 4).reshape(p, L * ny, L * nu)
    return powers[:, L], G, O, T


def simulate_discrete_batch(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, u: np.ndarray, x0: np.ndarray, block: int = _SIM_BLOCK
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate p discrete systems ``x+ = A x + B u``, ``y = C x + D u`` on one input sequence.

    ``u`` is N × nu, ``x0`` is p × n. Returns outputs (p, N, ny) and final states (p, n) (the state
    after the last sample, to continue a simulation chunk by chunk). Exact (up to rounding): the
    recursion runs block by block (one Python step per ``block`` samples), inside a block it is a
    matrix product with the lifted operators.
    """
    u = np.asarray(u, dtype=float)
    N, nu = u.shape
    p, n, _ = A.shape
    ny = C.shape[1]
    L = max(1, min(block, N))
    nb = -(-N // L)
    upad = np.concatenate([u, np.repeat(u[-1:], nb * L - N, axis=0)]) if nb * L > N else u
    U = upad.reshape(nb, L * nu)
    AL, G, O, T = _block_operators(A, B, C, D, L)  # noqa: E741
    V = np.einsum("bj,pnj->pbn", U, G)
    X = np.empty((p, nb + 1, n))
    X[:, 0] = x0
    ALt = AL.transpose(0, 2, 1)
    for b in range(nb):
        X[:, b + 1] = np.einsum("pn,pnm->pm", X[:, b], ALt) + V[:, b]
    Y = np.einsum("pbn,pkn->pbk", X[:, :nb], O) + np.einsum("bj,pkj->pbk", U, T)
    Y = Y.reshape(p, nb * L, ny)[:, :N]
    if nb * L == N:
        x_end = X[:, nb]
    else:  # the padded tail ran past the end: step from the last block's start to sample N
        m = N - (nb - 1) * L
        x_end = X[:, nb - 1]
        ub = u[(nb - 1) * L :]
        for k in range(m):
            x_end = np.einsum("pnm,pm->pn", A, x_end) + B @ ub[k]
    return Y, x_end


def simulate_discrete(
    Ad: np.ndarray, Bd: np.ndarray, C: np.ndarray, D: np.ndarray, u: np.ndarray, x0: np.ndarray | None = None
) -> np.ndarray:
    """Outputs (N × ny) of one discrete system from ``x0`` (default: the steady state of ``u[0]``)."""
    u = _as_2d(u)
    if x0 is None:
        x0 = steady_state(Ad, Bd, u[0])
    y, _ = simulate_discrete_batch(Ad[None], Bd[None], C[None], D[None], u, np.asarray(x0, float)[None])
    return y[0]


def steady_state(Ad: np.ndarray, Bd: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """The discrete state at rest under the constant input ``u0``: (I - Ad) x = Bd u0."""
    n = Ad.shape[-1]
    return np.linalg.solve(np.eye(n) - Ad, Bd @ np.asarray(u0, float))


# --------------------------------------------------------------------------- continuous <-> discrete


def c2d(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation at period ``dt_s``: (Ad, Bd)."""
    n, nu = B.shape
    M = np.zeros((n + nu, n + nu))
    M[:n, :n] = A
    M[:n, n:] = B
    E = scipy.linalg.expm(M * dt_s)
    return E[:n, :n], E[:n, n:]


def d2c(Ad: np.ndarray, Bd: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`c2d` (matrix logarithm of the augmented ZOH matrix): continuous (A, B).

    Raises PrecompError when Ad has eigenvalues on or near the negative real axis (no real
    continuous-time model has them) or near 0.
    """
    n, nu = Bd.shape
    lam = np.linalg.eigvals(Ad)
    bad = lam[(np.abs(lam.imag) < 1e-6 * np.maximum(1.0, np.abs(lam))) & (lam.real <= 1e-9)]
    if bad.size:
        raise PrecompError(
            "the identified discrete model has poles on the negative real axis or at 0 "
            f"({', '.join(f'{z.real:.4g}' for z in bad)}): no continuous-time equivalent; "
            "try a lower --order or a longer --horizon"
        )
    M = np.eye(n + nu)
    M[:n, :n] = Ad
    M[:n, n:] = Bd
    Lg = scipy.linalg.logm(M) / dt_s
    if np.iscomplexobj(Lg):
        if np.max(np.abs(Lg.imag)) > 1e-8 * max(1.0, float(np.max(np.abs(Lg.real)))):
            raise PrecompError("the identified discrete model has no real matrix logarithm (no continuous equivalent)")
        Lg = Lg.real
    return Lg[:n, :n].copy(), Lg[:n, n:].copy()


# --------------------------------------------------------------------------- the model


@dataclass(frozen=True, eq=False)
class LTIModel:
    """A continuous-time closed-loop model ``dz/dt = A z + B r``, ``gamma = C z + D r`` (SI units).

    ``r`` is the reference (n_u = number of axes, m), ``gamma`` the position (n_y, m). ``dt_s`` is the
    sample period of the data it was identified from; ``axes`` names the outputs (default x, y, z);
    ``singular_values`` are those of PO-MOESP that justify the order; ``report`` is the fit report;
    ``meta`` holds provenance (machine preset and hash, data-set hash, precomp version).
    The model has no stored initial state: every simulation starts at rest at its first input.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt_s: float
    axes: tuple[str, ...] = ()
    singular_values: tuple[float, ...] = ()
    report: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        mats = {k: np.array(getattr(self, k), dtype=float, ndmin=2) for k in "ABCD"}
        n = mats["A"].shape[0]
        nu = mats["B"].shape[1] if mats["B"].size else 0
        ny = mats["C"].shape[0]
        if mats["A"].shape != (n, n) or mats["B"].shape != (n, nu) or mats["C"].shape != (ny, n):
            raise PrecompError(f"LTI model: inconsistent shapes {[m.shape for m in mats.values()]}")
        if mats["D"].shape != (ny, nu):
            raise PrecompError(f"LTI model: D must be {ny} x {nu}, got {mats['D'].shape}")
        if not all(np.all(np.isfinite(m)) for m in mats.values()):
            raise PrecompError("LTI model: non-finite matrix entries")
        if not (self.dt_s > 0 and math.isfinite(self.dt_s)):
            raise PrecompError(f"LTI model: sample period must be positive, got {self.dt_s}")
        for k, m in mats.items():
            m.setflags(write=False)
            object.__setattr__(self, k, m)
        axes = tuple(str(a) for a in self.axes) or _default_axes(ny)
        if len(axes) != ny:
            raise PrecompError(f"LTI model: {len(axes)} axis names for {ny} outputs")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "singular_values", tuple(float(s) for s in self.singular_values))

    @property
    def order(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of inputs (reference axes)."""
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        """Number of outputs (measured axes)."""
        return self.C.shape[0]

    def discretize(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretisation at ``rate_hz``: (Ad, Bd, C, D)."""
        Ad, Bd = c2d(self.A, self.B, 1.0 / rate_hz)
        return Ad, Bd, np.array(self.C), np.array(self.D)

    def simulate(self, u: np.ndarray, rate_hz: float | None = None) -> np.ndarray:
        """Positions (N × n_y, m) for the reference ``u`` (N × n_u, m) held constant over each sample.

        Zero-order hold at ``rate_hz`` (default: the data's rate); starts at rest at ``u[0]`` (the
        machine waits at the first reference point before it starts).
        """
        u = _as_2d(u)
        if u.shape[1] != self.n_inputs:
            raise PrecompError(f"LTI model has {self.n_inputs} inputs, reference has {u.shape[1]} axes")
        rate = 1.0 / self.dt_s if rate_hz is None else float(rate_hz)
        Ad, Bd, C, D = self.discretize(rate)
        return simulate_discrete(Ad, Bd, C, D, u)

    def steady_state(self, r0: np.ndarray) -> np.ndarray:
        """Continuous state at rest under the constant reference ``r0``: A z + B r0 = 0."""
        return np.linalg.solve(self.A, -self.B @ np.asarray(r0, float))

    def dc_gain(self) -> np.ndarray:
        """Static gain D - C A^-1 B (n_y × n_u); about I for a position loop."""
        return self.D - self.C @ np.linalg.solve(self.A, self.B)

    def poles(self) -> np.ndarray:
        """Continuous-time poles (rad/s, complex), sorted by magnitude."""
        lam = np.linalg.eigvals(self.A)
        return lam[np.argsort(np.abs(lam), kind="stable")]

    def is_stable(self) -> bool:
        """All poles strictly in the left half plane."""
        return bool(np.all(self.poles().real < 0))

    def fit_report(self) -> dict[str, Any]:
        """Singular values, poles (Hz, damping), DC gain and the fit per axis, as a JSON-able dict."""
        return {**_model_summary(self), **self.report}

    # ---- files

    def to_json(self) -> dict[str, Any]:
        """The model as a JSON-able dict (the ``models/lti.json`` format)."""
        return {
            "format": FORMAT,
            "A": self.A.tolist(),
            "B": self.B.tolist(),
            "C": self.C.tolist(),
            "D": self.D.tolist(),
            "dt_s": self.dt_s,
            "order": self.order,
            "axes": list(self.axes),
            "singular_values": list(self.singular_values),
            "report": self.report,
            "meta": self.meta,
        }

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> LTIModel:
        """Inverse of :meth:`to_json`; PrecompError on anything else (a ``checksum`` present must match)."""
        if not isinstance(obj, dict) or obj.get("format") != FORMAT:
            raise PrecompError(f"not an LTI model file (expected format {FORMAT!r})")
        unknown = sorted(set(obj) - _FILE_KEYS)
        if unknown:  # a damaged key name (of the checksum too) is refused, not taken as absent
            raise PrecompError(f"invalid LTI model file (unknown key(s) {', '.join(map(repr, unknown))})")
        if "checksum" in obj and obj["checksum"] != json_checksum(obj):
            raise PrecompError("the model's content does not match its own checksum (a damaged file)")
        for key in ("report", "meta"):
            if not isinstance(obj.get(key, {}), dict):
                raise PrecompError(f"invalid LTI model file ({key} must be a JSON object)")
        try:
            return cls(
                A=np.array(obj["A"], dtype=float, ndmin=2),
                B=np.array(obj["B"], dtype=float, ndmin=2),
                C=np.array(obj["C"], dtype=float, ndmin=2),
                D=np.array(obj["D"], dtype=float, ndmin=2),
                dt_s=float(obj["dt_s"]),
                axes=tuple(obj.get("axes", ())),
                singular_values=tuple(obj.get("singular_values", ())),
                report=dict(obj.get("report", {})),
                meta=dict(obj.get("meta", {})),
            )
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise PrecompError(f"invalid LTI model file ({exc})") from None

    def save(self, path: str | Path) -> Path:
        """Write the model as JSON (temporary name, then renamed), with its :func:`json_checksum`. Returns the
        path."""
        path = Path(path)
        obj = json.loads(json.dumps(self.to_json()))  # plain JSON values, as load will see them
        obj["checksum"] = json_checksum(obj)
        with atomic_write(path, "w") as fh:
            json.dump(obj, fh, indent=1)
            fh.write("\n")
        return path

    def with_meta(self, **meta: Any) -> LTIModel:
        """A copy with ``meta`` updated."""
        return dataclasses.replace(self, meta={**self.meta, **meta})

    @classmethod
    def load(cls, path: str | Path, machine: Any = None) -> LTIModel:
        """Read a model written by :meth:`save`; with ``machine`` (a Machine, preset dict or name),
        refuse a model made for another machine preset (see :func:`precomp.ident.io.check_machine`)."""
        path = Path(path)
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise PrecompError(f"{path}: no such model file") from None
        except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise PrecompError(f"{path}: cannot read LTI model ({type(exc).__name__}: {str(exc)[:200]})") from None
        try:
            model = cls.from_json(obj)
            if machine is not None:
                check_machine(model.meta, machine)
        except PrecompError as exc:
            raise PrecompError(f"{path}: {exc}") from None
        return model


_FILE_KEYS = {"format", "A", "B", "C", "D", "dt_s", "order", "axes", "singular_values", "report", "meta", "checksum"}


def json_checksum(obj: dict[str, Any]) -> str:
    """``"sha256:<hex>"`` of a model file's JSON object without its ``checksum`` key (keys sorted, compact)."""
    rest = {k: v for k, v in obj.items() if k != "checksum"}
    text = json.dumps(rest, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def _default_axes(n: int) -> tuple[str, ...]:
    return ("x", "y", "z")[:n] if n <= 3 else tuple(f"y{i}" for i in range(n))


def _model_summary(model: LTIModel) -> dict[str, Any]:
    lam = model.poles()
    wn = np.abs(lam)
    zeta = np.where(wn > 0, -lam.real / np.where(wn > 0, wn, 1), 1.0)
    G0 = model.dc_gain()
    n = min(G0.shape)
    dev = G0.copy()
    dev[np.arange(n), np.arange(n)] -= 1.0
    return {
        "order": model.order,
        "rate_hz": 1.0 / model.dt_s,
        "poles": [
            {"re": float(z.real), "im": float(z.imag), "freq_hz": float(w / (2 * np.pi)), "damping": float(d)}
            for z, w, d in zip(lam, wn, zeta, strict=True)
        ],
        "stable": model.is_stable(),
        "dc_gain": G0.tolist(),
        "dc_gain_error": float(np.max(np.abs(dev))),
        "singular_values": list(model.singular_values),
    }


# --------------------------------------------------------------------------- data handling


def _as_2d(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


def _pairs_from(data: Any) -> tuple[list[Pair], float | None, tuple[str, ...] | None]:
    """Normalise ``data`` (Runs, (u, y) pairs, or one of either) into (u, y) arrays, the rate and axes."""
    if isinstance(data, Run) or (isinstance(data, tuple) and len(data) == 2 and isinstance(data[0], np.ndarray)):
        data = [data]
    pairs: list[Pair] = []
    rate: float | None = None
    axes: tuple[str, ...] | None = None
    for i, item in enumerate(data):
        if isinstance(item, Run):
            # what the closed loop followed: the setpoints after the machine's limiter
            u, y = setpoints(item), item.measured
            r_hz, ax = float(item.reference.rate_hz), tuple(item.reference.axes)
            if rate is not None and not math.isclose(r_hz, rate, rel_tol=1e-9):
                raise PrecompError(f"run {i}: sampled at {r_hz:g} Hz, the others at {rate:g} Hz")
            if axes is not None and ax != axes:
                raise PrecompError(f"run {i}: axes {ax}, the others {axes}")
            rate, axes = r_hz, ax
        else:
            u, y = item
        u, y = _as_2d(u), _as_2d(y)
        if u.shape[0] != y.shape[0]:
            raise PrecompError(f"run {i}: {u.shape[0]} reference samples but {y.shape[0]} measured")
        if pairs and (u.shape[1] != pairs[0][0].shape[1] or y.shape[1] != pairs[0][1].shape[1]):
            raise PrecompError(f"run {i}: {u.shape[1]} inputs / {y.shape[1]} outputs, unlike the first run")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise PrecompError(f"run {i}: non-finite samples")
        pairs.append((u, y))
    if not pairs:
        raise PrecompError("no identification data")
    return pairs, rate, axes


def _chunks(n: int, size: int) -> Iterator[tuple[int, int]]:
    for a in range(0, n, size):
        yield a, min(n, a + size)


class StreamedR:
    """The R factor of a tall matrix given block of rows by block of rows: R = qr([R; rows]).

    Only the (ncols × ncols) triangle is kept, so memory is that of one block; R^T R equals the
    Gram matrix of all rows seen, without ever forming it (no squared condition number).
    """

    def __init__(self, ncols: int) -> None:
        self.R = np.zeros((0, ncols))
        self.rows = 0

    def add(self, rows: np.ndarray) -> None:
        """Fold more rows into R."""
        if rows.shape[0] == 0:
            return
        self.R = np.linalg.qr(np.vstack([self.R, rows]), mode="r")
        self.rows += rows.shape[0]

    def merged(self, other: StreamedR) -> StreamedR:
        """The R factor of both matrices' rows together (R^T R of the two added), without their rows."""
        both = StreamedR(self.R.shape[1])
        both.add(np.vstack([self.R, other.R]))
        both.rows = self.rows + other.rows
        return both


def _hankel_rows(u: np.ndarray, y: np.ndarray, p: int, f: int, a: int, b: int) -> np.ndarray:
    """Rows j = a..b-1 of the transposed block-Hankel matrix ``[U_f; U_p; Y_p; Y_f]^T``.

    Row j uses samples j .. j+p+f-1: past = the first p, future = the last f, each time-major.
    """
    w = p + f
    U = np.lib.stride_tricks.sliding_window_view(u[a : b + w - 1], w, axis=0)  # (b-a, nu, w)
    Y = np.lib.stride_tricks.sliding_window_view(y[a : b + w - 1], w, axis=0)
    m = b - a

    def flat(X: np.ndarray, lo: int, hi: int) -> np.ndarray:
        return X[:, :, lo:hi].transpose(0, 2, 1).reshape(m, -1)

    return np.hstack([flat(U, p, w), flat(U, 0, p), flat(Y, 0, p), flat(Y, p, w)])


# --------------------------------------------------------------------------- the identifier


@dataclass(frozen=True)
class SubspaceSettings:
    """``lti.toml [subspace]``: Hankel block rows (samples), feedthrough, rows per QR update, and whether each axis
    is identified on its own (``per_axis``)."""

    horizon: int
    feedthrough: bool
    chunk_rows: int
    per_axis: bool


@dataclass(frozen=True)
class OrderSettings:
    """``lti.toml [order]``: the state dimensions tried, the held-out share of runs and its seed, the tolerance of
    the rule that keeps the smallest order within ``select_rtol`` of the best held-out error."""

    candidates: tuple[int, ...]
    holdout_fraction: float
    seed: int
    select_rtol: float


@dataclass(frozen=True)
class RefineSettings:
    """``lti.toml [refine]``: the output-error refinement, its sample and evaluation bounds and time bound (s)."""

    enabled: bool
    max_samples: int
    max_nfev: int
    max_time_s: float


@dataclass(frozen=True)
class CheckSettings:
    """``lti.toml [checks]``: bounds on |G(0) - I| for a warning and for an error."""

    warn_dc_gain: float
    max_dc_gain: float


@dataclass(frozen=True)
class LTISettings:
    """All of ``lti.toml``: the defaults of :class:`SubspaceIdentifier`."""

    subspace: SubspaceSettings
    order: OrderSettings
    refine: RefineSettings
    checks: CheckSettings

    @classmethod
    def load(cls, path: str | Path = CONFIG_PATH) -> LTISettings:
        """The settings of ``path`` (default: the package's ``lti.toml``), validated."""
        return _config.load(cls, path)

    def validate(self) -> None:
        """Refuse values that cannot work, in one line (the identifier checks its own values again)."""
        sub, order = self.subspace, self.order
        if sub.horizon < 2 or sub.chunk_rows < 1:
            raise PrecompError("lti.toml [subspace]: need horizon >= 2 and chunk_rows >= 1")
        if not order.candidates or any(not 1 <= n < sub.horizon for n in order.candidates):
            raise PrecompError(f"lti.toml [order]: candidates must be between 1 and horizon - 1 ({sub.horizon - 1})")
        if not 0 < order.holdout_fraction < 1 or order.select_rtol < 0:
            raise PrecompError("lti.toml [order]: need 0 < holdout_fraction < 1 and select_rtol >= 0")
        if self.refine.max_samples < 1 or self.refine.max_nfev < 1 or not self.refine.max_time_s > 0:
            raise PrecompError("lti.toml [refine]: max_samples, max_nfev and max_time_s must be positive")
        if not 0 < self.checks.warn_dc_gain <= self.checks.max_dc_gain:
            raise PrecompError("lti.toml [checks]: need 0 < warn_dc_gain <= max_dc_gain")


#: the package's ``lti.toml``, read once: the identifier's defaults
DEFAULTS = LTISettings.load()


@dataclass
class SubspaceIdentifier:
    """PO-MOESP identification of a closed loop from (reference, measured position) runs.

    ``order``: state dimension, or None: the smallest of ``order_candidates`` whose free-run error on the held-out
    runs (``holdout_fraction`` of them, drawn with ``order_seed``) is within ``select_rtol`` of the best candidate's
    (:meth:`select_order`); ``horizon``: past = future block rows (samples, > order);
    ``feedthrough``: estimate D (else D = 0); ``refine``: output-error refinement on at most
    ``refine_max_samples`` samples (whole runs from their start), ``refine_max_nfev`` residual
    evaluations and ``refine_max_time_s`` seconds (then the best parameters so far are kept);
    ``chunk_rows``: Hankel rows per QR update; ``per_axis``: one model per axis from its own reference to its own
    position (``order``: each axis's), joined block-diagonally, so that the model has no coupling between the
    axes (:meth:`fit_per_axis`). Defaults: ``precomp/ident/lti.toml``.
    After :meth:`fit`: ``model_`` (an :class:`LTIModel`), ``singular_values_``, ``timing_`` (s) and, where the
    order was chosen, ``order_selection_`` (also in the model's report).
    """

    order: int | None = None
    horizon: int = DEFAULTS.subspace.horizon
    feedthrough: bool = DEFAULTS.subspace.feedthrough
    refine: bool = DEFAULTS.refine.enabled
    refine_max_samples: int = DEFAULTS.refine.max_samples
    refine_max_nfev: int = DEFAULTS.refine.max_nfev
    refine_max_time_s: float = DEFAULTS.refine.max_time_s
    chunk_rows: int = DEFAULTS.subspace.chunk_rows
    per_axis: bool = DEFAULTS.subspace.per_axis
    warn_dc_gain: float = DEFAULTS.checks.warn_dc_gain
    max_dc_gain: float = DEFAULTS.checks.max_dc_gain
    order_candidates: tuple[int, ...] = DEFAULTS.order.candidates
    holdout_fraction: float = DEFAULTS.order.holdout_fraction
    order_seed: int = DEFAULTS.order.seed
    select_rtol: float = DEFAULTS.order.select_rtol
    progress: bool = False

    def validate(self) -> None:
        """Refuse settings that cannot work, in one line (``fit`` calls it; a caller may call it before costly work)."""
        if self.order is None:
            if not self._candidates():
                raise PrecompError(
                    f"no candidate order between 1 and horizon - 1 ({self.horizon - 1}): {list(self.order_candidates)}"
                )
        elif self.order < 1:
            raise PrecompError(f"order must be at least 1, got {self.order}")
        elif self.horizon <= self.order:
            raise PrecompError(f"horizon ({self.horizon}) must exceed the order ({self.order})")
        if self.chunk_rows < 1:
            raise PrecompError("chunk_rows must be positive")

    def _candidates(self) -> list[int]:
        """The candidate orders that the horizon can resolve (1 ≤ n < horizon), ascending."""
        return sorted({n for n in self.order_candidates if 1 <= n < self.horizon})

    # ---- steps, public so that tests and benchmarks can use them one by one

    def r_factor(self, pairs: Sequence[Pair]) -> StreamedR:
        """Accumulate the R factor of the block-Hankel matrix over all runs (block-wise QR)."""
        return self._enough(self._hankel_r(pairs))

    def _hankel_r(self, pairs: Sequence[Pair]) -> StreamedR:
        k = self.horizon
        nu, ny = pairs[0][0].shape[1], pairs[0][1].shape[1]
        acc = StreamedR(2 * k * (nu + ny))
        for u, y in _progress(pairs, self.progress, "Hankel QR"):
            rows = u.shape[0] - 2 * k + 1
            for a, b in _chunks(max(rows, 0), self.chunk_rows):
                acc.add(_hankel_rows(u, y, k, k, a, b))
        return acc

    def _enough(self, acc: StreamedR) -> StreamedR:
        k = self.horizon
        if acc.rows < acc.R.shape[1]:
            raise PrecompError(
                f"too little data: {acc.rows} Hankel columns for {acc.R.shape[1]} rows "
                f"(runs need more than {2 * k} samples each; lower --horizon or add data)"
            )
        return acc

    def observability(self, R: np.ndarray, nu: int, ny: int, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, C, all singular values) from the R factor by PO-MOESP, for ``order`` states."""
        k, n = self.horizon, order
        L = R.T  # H = L Q^T, lower triangular
        i1, i2 = k * nu, k * nu + k * (nu + ny)
        L32 = L[i2:, i1:i2]
        Us, s, _ = np.linalg.svd(L32, full_matrices=False)
        if n > len(s):
            raise PrecompError(f"order {n} exceeds what horizon {k} can resolve ({len(s)})")
        Gam = Us[:, :n] * np.sqrt(s[:n])
        C = Gam[:ny]
        A = np.linalg.lstsq(Gam[:-ny], Gam[ny:], rcond=None)[0]
        return A, C, s

    @staticmethod
    def stabilize(A: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Reflect discrete poles outside the unit circle to 1/conj(pole); returns (A, what was done).

        A weakly excited mode (a singular value near the noise floor) can come out slightly unstable;
        the data cannot tell it from its mirror image inside the circle, the optimizer needs stability.
        """
        lam, V = np.linalg.eig(A)
        bad = np.abs(lam) >= 1.0
        if not np.any(bad):
            return A, []
        new = np.where(bad, 1.0 / np.conj(lam), lam)
        A2 = (V @ np.diag(new) @ np.linalg.inv(V)).real
        notes = [f"reflected unstable discrete pole {z:.5g} into the unit circle" for z in lam[bad]]
        return A2, notes

    def input_matrices(self, A: np.ndarray, C: np.ndarray, pairs: Sequence[Pair]) -> tuple[np.ndarray, np.ndarray]:
        """(B, D) by streamed linear least squares on the simulation error, each run starting at rest."""
        n, ny, nu = A.shape[0], C.shape[0], pairs[0][0].shape[1]
        nd = ny * nu if self.feedthrough else 0
        npar = n * nu + nd
        # Batch of n systems (A, e_i, C): regressors of B[i, j] are their outputs for input u_j.
        Ab = np.repeat(A[None], n, axis=0)
        Eb = np.eye(n)[:, :, None]  # (n, n, 1): B = e_i
        Cb = np.repeat(C[None], n, axis=0)
        Db = np.zeros((n, ny, 1))
        acc = StreamedR(npar + 1)
        IA = np.eye(n) - A
        for u, y in _progress(pairs, self.progress, "B, D"):
            # x0 for input e_i u_j(0) at rest: (I - A)^-1 e_i u_j(0)
            x = {j: np.linalg.solve(IA, np.eye(n)).T * u[0, j] for j in range(nu)}
            for a, b in _chunks(u.shape[0], _SIM_CHUNK):
                cols = []
                for j in range(nu):
                    yj, x[j] = simulate_discrete_batch(Ab, Eb, Cb, Db, u[a:b, j : j + 1], x[j])
                    cols.append(yj)  # (n, m, ny): regressor of B[i, j], per output
                Phi = np.stack(cols, axis=0)  # (nu, n, m, ny) for B[i, j] at index (j, i)
                m = b - a
                X = Phi.transpose(2, 3, 1, 0).reshape(m * ny, n * nu)  # rows (t, out), cols B[i, j] C-order
                blocks = [X]
                if nd:
                    Dreg = np.zeros((m, ny, ny, nu))
                    for o in range(ny):
                        Dreg[:, o, o, :] = u[a:b]
                    blocks.append(Dreg.reshape(m * ny, ny * nu))
                blocks.append(y[a:b].reshape(m * ny, 1))
                acc.add(np.hstack(blocks))
        Rm = acc.R
        theta = scipy.linalg.lstsq(Rm[:npar, :npar], Rm[:npar, npar])[0]
        B = theta[: n * nu].reshape(n, nu)
        D = theta[n * nu :].reshape(ny, nu) if nd else np.zeros((ny, nu))
        return B, D

    def fit(self, data: Any, dt_s: float | None = None, axes: Sequence[str] | None = None) -> LTIModel:
        """Identify the model from runs (``Run`` objects or (u, y) array pairs, N × axes, m).

        ``dt_s`` is required for array pairs (Runs carry their rate). Returns the
        :class:`LTIModel` and keeps it as ``model_``.
        """
        import time

        self.validate()
        t_start = time.perf_counter()
        pairs, rate, run_axes = _pairs_from(data)
        if rate is None:
            if dt_s is None:
                raise PrecompError("dt_s is required when identifying from arrays")
            rate = 1.0 / dt_s
        dt = 1.0 / rate
        ny = pairs[0][1].shape[1]
        ax = tuple(axes) if axes is not None else (run_axes or _default_axes(ny))
        if self.per_axis and ny > 1:
            return self.fit_per_axis(pairs, dt, ax)
        if self.order is None:
            acc, order, selection = self.select_order(pairs)
        else:
            acc, order, selection = self.r_factor(pairs), self.order, None
        t_select = time.perf_counter() - t_start if selection is not None else 0.0
        A, B, C, D, s, notes = self._subspace(acc, pairs, order)
        t_subspace = time.perf_counter() - t_start - t_select  # the R factor counts here when the order was given
        subspace_rms = _rms_errors(A, B, C, D, pairs) if self.refine else None
        A, B, C, D, refine_info = self._refined(A, B, C, D, pairs)
        Ac, Bc = d2c(A, B, dt)
        model = LTIModel(Ac, Bc, C, D, dt, ax, tuple(s[: min(len(s), 4 * order + 8)]))
        rms = _rms_errors(*model.discretize(rate), pairs)
        report = {
            "method": "PO-MOESP + output-error refinement" if self.refine else "PO-MOESP",
            "horizon": self.horizon,
            "feedthrough": self.feedthrough,
            "n_runs": len(pairs),
            "n_samples": int(sum(u.shape[0] for u, _ in pairs)),
            "hankel_columns": acc.rows,
            "fit": _fit_table(rms, pairs, model.axes),
            "subspace_rms_um": [float(e * 1e6) for e in (subspace_rms or rms)[0]],
            "refine": refine_info,
            **({} if selection is None else {"order_selection": selection}),
        }
        # kept out of the model file, which should not change between identical rebuilds
        self.timing_ = {"subspace_s": t_subspace, "refine_s": refine_info.pop("time_s", 0.0)}
        if selection is not None:
            self.timing_["order_selection_s"] = t_select
        self.timing_["total_s"] = time.perf_counter() - t_start
        self.order_selection_ = selection
        model = LTIModel(Ac, Bc, C, D, dt, model.axes, model.singular_values, report)
        for note in notes:
            warnings.warn(note, stacklevel=2)
        report["warnings"] = notes + _check_model(model, self.warn_dc_gain, self.max_dc_gain)
        self.model_ = model
        self.singular_values_ = s
        return model

    def fit_per_axis(self, pairs: Sequence[Pair], dt_s: float, axes: Sequence[str]) -> LTIModel:
        """One model per axis, each identified (order chosen or given, refined) from that axis's reference to its
        position alone, joined block-diagonally: A = diag(A_x, A_y, …), B and C likewise, D = 0 off the diagonal.

        The model then has no path from one axis's reference to another's position. A MIMO model of two separate
        loops shares its modes between the axes and fits small cross terms; stage 1 inverts them, e.g. a 72 µm
        kick of a resting y axis where x stops hard (docs/identification.md, "Per-axis models"). The report
        holds each axis's own report under ``per_axis`` and the joined model's free-run error under ``fit``.
        ``pairs`` as :meth:`fit` normalised them, ``axes`` one name per output.
        """
        import time

        t_start = time.perf_counter()
        nu, ny = pairs[0][0].shape[1], pairs[0][1].shape[1]
        if nu != ny:
            raise PrecompError(f"per-axis identification needs one reference per measured axis, got {nu} and {ny}")
        names = tuple(axes)
        single = dataclasses.replace(self, per_axis=False)
        parts: list[LTIModel] = []
        timing: dict[str, float] = {}
        for j, name in enumerate(names):
            parts.append(single.fit([(u[:, [j]], y[:, [j]]) for u, y in pairs], dt_s, axes=(name,)))
            timing.update({f"{name}_{k}": v for k, v in single.timing_.items()})
        A, B, C, D = (scipy.linalg.block_diag(*(getattr(m, k) for m in parts)) for k in "ABCD")
        model = LTIModel(A, B, C, D, dt_s, names)
        rms = _rms_errors(*model.discretize(1.0 / dt_s), pairs)
        report = {
            "method": parts[0].report["method"] + ", per axis",
            "horizon": self.horizon,
            "feedthrough": self.feedthrough,
            "n_runs": len(pairs),
            "n_samples": int(sum(u.shape[0] for u, _ in pairs)),
            "fit": _fit_table(rms, pairs, names),
            "per_axis": {name: {**m.report, "order": m.order} for name, m in zip(names, parts, strict=True)},
        }
        model = LTIModel(A, B, C, D, dt_s, names, (), report)
        notes = [f"{name}: {w}" for name, m in zip(names, parts, strict=True) for w in m.report.get("warnings", [])]
        report["warnings"] = notes + _check_model(model, self.warn_dc_gain, self.max_dc_gain)
        self.timing_ = {**timing, "total_s": time.perf_counter() - t_start}
        self.order_selection_ = None
        self.model_ = model
        self.singular_values_ = np.array([])
        return model

    def _subspace(self, acc: StreamedR, pairs: Sequence[Pair], order: int) -> tuple[Any, ...]:
        """Discrete (A, B, C, D) of ``order`` states from the R factor ``acc`` of ``pairs``, with all singular
        values and the stabilisation notes."""
        nu, ny = pairs[0][0].shape[1], pairs[0][1].shape[1]
        A, C, s = self.observability(acc.R, nu, ny, order)
        A, notes = self.stabilize(A)
        B, D = self.input_matrices(A, C, pairs)
        return A, B, C, D, s, notes

    def _refined(
        self, A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, pairs: Sequence[Pair]
    ) -> tuple[Any, ...]:
        """(A, B, C, D) after the output-error refinement on ``pairs`` (as they are when it is off), and its report."""
        if not self.refine:
            return A, B, C, D, {"enabled": False}
        A, B, C, D, info = _refine_output_error(
            A,
            B,
            C,
            D,
            pairs,
            self.feedthrough,
            self.refine_max_samples,
            self.refine_max_nfev,
            self.refine_max_time_s,
        )
        return A, B, C, D, {**info, "enabled": True}

    def select_order(self, pairs: Sequence[Pair]) -> tuple[StreamedR, int, dict[str, Any]]:
        """Choose the state dimension from the data: the ``order_candidates`` below the horizon, in ascending order,
        each identified on the runs less the held-out ones and its free-run error (µm RMS per axis) measured on the
        held-out runs, until one lowers the best error so far (RMS over the axes) by less than ``select_rtol``; the
        smallest candidate tried whose error is within ``select_rtol`` of the best is chosen.

        Returns the R factor of all runs (the two parts' merged, so the data are read once), the order and the
        selection's report. Needs at least two runs (whole runs are held out, as they start at rest).
        """
        from precomp.ident.ann import split_runs

        if len(pairs) < 2:
            raise PrecompError(
                f"choosing the model order holds out whole runs: need at least 2 runs, got {len(pairs)} "
                "(or give the order, --order N)"
            )
        fit_idx, held_idx = split_runs(len(pairs), self.holdout_fraction, self.order_seed)
        fit = [pairs[i] for i in fit_idx]
        held = [pairs[i] for i in held_idx]
        acc_fit = self._enough(self._hankel_r(fit))
        errors: dict[int, np.ndarray] = {}
        score: dict[int, float] = {}
        for n in self._candidates():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a candidate's stabilisation notes; the chosen one's are reported
                A, B, C, D, *_ = self._subspace(acc_fit, fit, n)
                A, B, C, D, _ = self._refined(A, B, C, D, fit)
            errors[n] = _rms_errors(A, B, C, D, held)[0]
            before = min(score.values(), default=math.inf)
            score[n] = float(np.sqrt(np.mean(errors[n] ** 2)))
            if score[n] >= before * (1.0 - self.select_rtol):
                break  # diminishing returns: the larger candidates are not tried (their fits cost the most)
        best = min(score.values())
        chosen = min(n for n, v in score.items() if v <= best * (1.0 + self.select_rtol))
        report = {
            "chosen": chosen,
            "candidates": sorted(score),  # those tried
            "holdout_runs": len(held),
            "holdout_rms_um": {str(n): [float(v * 1e6) for v in e] for n, e in errors.items()},
            "select_rtol": self.select_rtol,
        }
        return acc_fit.merged(self._hankel_r(held)), chosen, report


def identify(data: Any, dt_s: float | None = None, **options: Any) -> LTIModel:
    """Shorthand for ``SubspaceIdentifier(**options).fit(data, dt_s)``."""
    return SubspaceIdentifier(**options).fit(data, dt_s)


def _progress(items: Sequence[Any], enabled: bool, desc: str) -> Iterable[Any]:
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="run", leave=False)


def _check_model(model: LTIModel, warn_dc: float, max_dc: float) -> list[str]:
    """Refuse unstable models and DC gains far from I; return the warnings for milder deviations."""
    out: list[str] = []
    if not model.is_stable():
        worst = max(model.poles().real)
        raise PrecompError(f"the identified model is unstable (pole with real part {worst:.3g} rad/s)")
    summary = _model_summary(model)
    err = summary["dc_gain_error"]
    gain = np.array2string(np.asarray(summary["dc_gain"]), precision=4)
    if model.n_inputs == model.n_outputs and err > max_dc:
        raise PrecompError(
            f"the identified closed loop has DC gain {gain}, far from I (max deviation {err:.3g}); "
            "check the data's units and axes"
        )
    if model.n_inputs == model.n_outputs and err > warn_dc:
        msg = f"DC gain {gain} deviates from I by {err:.3g}"
        warnings.warn(msg, stacklevel=3)
        out.append(msg)
    return out


def _rms_errors(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, pairs: Sequence[Pair]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Free-run simulation over all runs: (RMS error per axis, sum of squared errors, sum of squared deviations)."""
    ny = C.shape[0]
    sse = np.zeros(ny)
    n = 0
    s1 = np.zeros(ny)
    s2 = np.zeros(ny)
    for u, y in pairs:
        x = steady_state(A, B, u[0])[None]
        for a, b in _chunks(u.shape[0], _SIM_CHUNK):
            yh, x = simulate_discrete_batch(A[None], B[None], C[None], D[None], u[a:b], x)
            sse += np.sum((y[a:b] - yh[0]) ** 2, axis=0)
            s1 += y[a:b].sum(axis=0)
            s2 += np.sum(y[a:b] ** 2, axis=0)
        n += u.shape[0]
    sst = s2 - s1**2 / n
    return np.sqrt(sse / n), sse, sst


def _fit_table(rms: tuple[np.ndarray, np.ndarray, np.ndarray], pairs: Sequence[Pair], axes: Sequence[str]) -> dict:
    e, sse, sst = rms
    fit = 100.0 * (1.0 - np.sqrt(sse / np.maximum(sst, 1e-300)))
    return {ax: {"rms_um": float(e[i] * 1e6), "fit_percent": float(fit[i])} for i, ax in enumerate(axes)}


# --------------------------------------------------------------------------- output-error refinement


def _balance(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A balanced realization (equal, diagonal gramians), so that parameters are of similar size."""
    try:
        Wc = scipy.linalg.solve_discrete_lyapunov(A, B @ B.T)
        Wo = scipy.linalg.solve_discrete_lyapunov(A.T, C.T @ C)
        Lc = np.linalg.cholesky(Wc)
        Lo = np.linalg.cholesky(Wo)
        U, s, Vt = np.linalg.svd(Lo.T @ Lc)
        T = Lc @ Vt.T / np.sqrt(s)
        Ti = (U / np.sqrt(s)).T @ Lo.T
        return Ti @ A @ T, Ti @ B, C @ T
    except (np.linalg.LinAlgError, ValueError):
        return A, B, C


def _segments(pairs: Sequence[Pair], max_samples: int) -> list[Pair]:
    """Whole runs from their start (they start at rest), the first ones first, at most max_samples in all."""
    out: list[Pair] = []
    left = max_samples
    for u, y in pairs:
        if left <= 0:
            break
        m = min(u.shape[0], left)
        out.append((u[:m], y[:m]))
        left -= m
    return out


class _OutOfTime(Exception):
    pass


#: re-centrings of the local coordinates during the output-error refinement
_REFINE_ROUNDS = 8


def _ddlc_basis(theta: np.ndarray, n: int, nu: int, ny: int, sizes: tuple[int, ...]) -> np.ndarray:
    """Orthonormal basis of the parameter directions orthogonal to the similarity orbit at ``theta``.

    A similarity x -> (I + X) x moves (A, B, C) by (XA - AX, XB, -CX); those n^2 directions leave the
    input-output behaviour unchanged.
    """
    i = np.cumsum((0,) + sizes)
    A = theta[i[0] : i[1]].reshape(n, n)
    B = theta[i[1] : i[2]].reshape(n, nu)
    C = theta[i[2] : i[3]].reshape(ny, n)
    T = np.zeros((theta.size, n * n))
    for k in range(n * n):
        X = np.zeros((n, n))
        X.flat[k] = 1.0
        T[:, k] = np.concatenate([(X @ A - A @ X).ravel(), (X @ B).ravel(), (-C @ X).ravel(), np.zeros(sizes[3])])
    U, sv, _ = np.linalg.svd(T, full_matrices=True)
    rank = int(np.sum(sv > 1e-10 * sv[0])) if sv.size and sv[0] > 0 else 0
    return U[:, rank:]


def _refine_output_error(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray,
    pairs: Sequence[Pair],
    feedthrough: bool,
    max_samples: int,
    max_nfev: int,
    max_time_s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """Minimise the free-run simulation error over (A, B, C[, D]) from the subspace estimate.

    The Jacobian is by forward differences, all perturbed systems simulated as one batch.
    Falls back to the start model if the result is unstable or not better.
    """
    import time

    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    A, B, C = _balance(A, B, C)
    n, nu = B.shape
    ny = C.shape[0]
    segs = _segments(pairs, max_samples)
    sizes = (n * n, n * nu, ny * n, ny * nu if feedthrough else 0)
    scale = float(np.sqrt(np.mean(np.concatenate([y.ravel() - y.mean() for _, y in segs]) ** 2))) or 1.0

    def unpack(theta: np.ndarray) -> tuple[np.ndarray, ...]:
        P = theta.shape[0]
        i = np.cumsum((0,) + sizes)
        Ab = theta[:, i[0] : i[1]].reshape(P, n, n)
        Bb = theta[:, i[1] : i[2]].reshape(P, n, nu)
        Cb = theta[:, i[2] : i[3]].reshape(P, ny, n)
        Db = theta[:, i[3] : i[4]].reshape(P, ny, nu) if feedthrough else np.broadcast_to(D, (P, ny, nu))
        return Ab, Bb, Cb, Db

    def residuals_batch(theta: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            return _residuals_batch(theta)

    def _residuals_batch(theta: np.ndarray) -> np.ndarray:
        Ab, Bb, Cb, Db = unpack(theta)
        out = []
        for u, y in segs:
            try:
                x0 = np.linalg.solve(np.eye(n) - Ab, (Bb @ u[0])[..., None])[..., 0]
            except np.linalg.LinAlgError:
                x0 = np.zeros((theta.shape[0], n))
            yh, _ = simulate_discrete_batch(Ab, Bb, Cb, np.ascontiguousarray(Db), u, x0, block=32)
            out.append((yh - y[None]).reshape(theta.shape[0], -1))
        r = np.concatenate(out, axis=1) / scale
        return np.nan_to_num(r, nan=1e6, posinf=1e6, neginf=-1e6)

    best: dict[str, Any] = {"cost": np.inf, "theta": None}
    nfev = 0

    def count() -> None:
        nonlocal nfev
        if time.perf_counter() - t0 > max_time_s or nfev >= max_nfev:
            raise _OutOfTime
        nfev += 1

    def fun_full(theta: np.ndarray) -> np.ndarray:
        count()
        r = residuals_batch(theta[None])[0]
        cost = 0.5 * float(np.sum(np.square(r, dtype=np.longdouble)))
        if cost < best["cost"]:
            best.update(cost=cost, theta=theta.copy())
        return r

    theta0 = np.concatenate([A.ravel(), B.ravel(), C.ravel()] + ([D.ravel()] if feedthrough else []))
    cost0 = 0.5 * float(np.sum(fun_full(theta0) ** 2))
    status: Any = "not started"
    centre = theta0
    try:
        # Data-driven local coordinates (McKelvey): search only across the similarity orbit, in
        # coordinates re-centred on the current model each round (a full parameterisation has
        # n^2 directions that change nothing, which slows the search and wastes Jacobian columns).
        for _ in range(_REFINE_ROUNDS):
            Q = _ddlc_basis(centre, n, nu, ny, sizes)

            def fun(beta: np.ndarray, Q: np.ndarray = Q, c: np.ndarray = centre) -> np.ndarray:
                return fun_full(c + Q @ beta)

            def jac(beta: np.ndarray, Q: np.ndarray = Q, c: np.ndarray = centre) -> np.ndarray:
                h = 1e-7 * max(1.0, float(np.max(np.abs(c))))
                P = np.repeat((c + Q @ beta)[None], Q.shape[1] + 1, axis=0)
                P[1:] += h * Q.T
                R = residuals_batch(P)
                count()
                return ((R[1:] - R[0]) / h).T

            before = best["cost"]
            res = least_squares(fun, np.zeros(Q.shape[1]), jac=jac, method="lm", xtol=1e-8, ftol=1e-6)
            status = int(res.status)
            centre = best["theta"]
            if best["cost"] > before * (1 - 1e-6):
                break
    except _OutOfTime:
        status = "budget reached"
    theta, cost = best["theta"], best["cost"]
    A1, B1, C1, D1 = (m[0] for m in unpack(theta[None]))
    stable = bool(np.all(np.abs(np.linalg.eigvals(A1)) < 1.0))
    info = {
        "samples": int(sum(u.shape[0] for u, _ in segs)),
        "nfev": nfev,
        "status": status,
        "cost_ratio": float(cost / cost0) if cost0 > 0 else 1.0,
        "time_s": time.perf_counter() - t0,
    }
    if not stable or not np.isfinite(cost) or cost >= cost0:
        info["kept_subspace_model"] = True
        return A, B, C, D, info
    return A1, B1, C1, np.array(D1), info


def example_system(rate_hz: float = DEFAULT_RATE_HZ) -> LTIModel:
    """A known closed loop for tests and benchmarks: two cross-coupled second-order loops
    (15 Hz / ζ 0.6 and 25 Hz / ζ 0.4), DC gain scaled to I, tagged with the data period 1 / ``rate_hz``."""

    def axis(f_hz: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
        w = 2 * np.pi * f_hz
        return np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]]), np.array([0.0, w * w])

    A = np.zeros((4, 4))
    B = np.zeros((4, 2))
    A[:2, :2], B[:2, 0] = axis(15.0, 0.6)
    A[2:, 2:], B[2:, 1] = axis(25.0, 0.4)
    A[1, 2], A[3, 0] = 30.0, -50.0
    C = np.zeros((2, 4))
    C[0, 0] = C[1, 2] = 1.0
    G0 = -C @ np.linalg.solve(A, B)
    return LTIModel(A, B @ np.linalg.inv(G0), C, np.zeros((2, 2)), 1 / rate_hz)
