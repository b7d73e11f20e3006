"""Stage 1: the minimum-time contouring problem on the LTI model (paper §4.1, eq. 5–8).

The contour is sampled at N points Ξ_k equally spaced in arc length. Decision variables, per point k:
the model state z_k (of a block-diagonal realization of the model, ``modal_realization``) and the input r_k;
per interval k: the step Δτ_k ≥ 0 and the output's chord
velocity v_k (lifted, v_k·Δτ_k = γ_{k+1} - γ_k, so |v| ≤ v_max are bounds and the acceleration limit
|v_k - v_{k-1}| ≤ a_max·(Δτ_{k-1} + Δτ_k)/2 is linear). The output γ_k = C z_k + D r_k is written in the
local frame of eq. (6–7) (rotation by the tangent angle α_k): its tangential component is zero and
|normal| ≤ μ_k, a band narrower than the tolerance μ (μ_k = plan_band_fraction · μ, optimize.toml).
The dynamics are RK4 of the continuous model with step Δτ_k (sub-steps, input linear
inside the interval). Start at rest; at the end, with the input held, the output must settle within μ of the
last point (``end_condition``; all states at rest is an option). The acceleration operator is the chord one
by default, the paper's literal (8j) as an option (``acceleration_operator``; why in docs/optimization.md).
Initial guess: the kinematic time law with the model inverse along it (nearly feasible), solved with a
monotone barrier from a small μ. Cost: Σ Δτ_k + the smoothness term of r (optimize.toml). CasADi Opti, vectorised
MX (RK4 as whole-matrix operations over all intervals), IPOPT with the exact Hessian and MUMPS; variables are
scaled to O(1) (positions in mm from the contour's centre, time in units of the typical step).

All inputs and outputs are SI (m, s). ``solve_stage1(problem, lti, settings)`` solves the whole contour at once;
``solve_stage1_receding`` solves overlapping windows one after the other (paper Fig. 12) for long parts. The
problem (:class:`~precomp.optimize.problem.ContourProblem`) was validated where it was built; the NLP is built
once per window (:class:`_NLP`, ``setup``) and solved from one or more initial guesses (``solve``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from precomp._workers import interruptible
from precomp.errors import PrecompError
from precomp.geometry import Contour
from precomp.optimize import ipopt
from precomp.optimize.problem import ContourProblem
from precomp.optimize.settings import OptimizerSettings, Stage1Settings, default_settings
from precomp.timelaw import discrete_kinematics, kinematic_time_law

Progress = Callable[[str], None]


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class Stage1Result:
    """Stage 1's solution at the N path points (SI).

    ``s`` (N,) arc length m; ``dtau`` (N-1,) steps s; ``t`` (N,) times s; ``r`` (N, 2) model input m;
    ``gamma`` (N, 2) predicted output m; ``deviation`` (N,) predicted signed normal error m (positive to
    the left of the direction of travel); ``T_s`` total time s. ``status``/``iterations``/``solve_s``
    are IPOPT's (summed over windows for the receding horizon), ``success`` whether IPOPT converged and
    the predicted deviation is within the band ``mu_m``. Also: ``xy`` (N, 2) the target points, ``z`` (N, n) model
    states, ``velocity`` (N-1, 2) output chord velocities m/s, ``acceleration`` (N, 2) m/s² (the
    discrete operators of :mod:`precomp.optimize.timelaw`), ``mu_m`` (N,) the band planned within
    (``plan_band_fraction`` · μ),
    ``model_error_m`` the largest difference between the RK4 prediction and the exact
    (matrix-exponential) response to the same r, ``windows`` the number of solves, ``guess_T_s`` the
    kinematic time law's duration, ``message`` a one-line summary.
    """

    s: np.ndarray
    dtau: np.ndarray
    t: np.ndarray
    r: np.ndarray
    gamma: np.ndarray
    deviation: np.ndarray
    T_s: float
    status: str
    iterations: int
    solve_s: float
    success: bool
    xy: np.ndarray
    z: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    mu_m: np.ndarray
    model_error_m: float
    windows: int = 1
    guess_T_s: float = float("nan")
    message: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        """Number of path points N."""
        return int(self.s.shape[0])

    @property
    def max_deviation_m(self) -> float:
        """Largest predicted |normal error| in m."""
        return float(np.max(np.abs(self.deviation)))


class Stage1Error(PrecompError):
    """Stage 1 found no trajectory within the tolerance; ``result`` holds the best iterate (success=False)."""

    def __init__(self, message: str, result: Stage1Result | None = None) -> None:
        super().__init__(message)
        self.result = result


# --------------------------------------------------------------------------- model helpers


def _model_arrays(lti: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) as float arrays, checked for shapes (n×n, n×2, 2×n, 2×2) and stability."""
    A, B, C = (np.atleast_2d(np.asarray(getattr(lti, k), dtype=float)) for k in "ABC")
    D = np.asarray(getattr(lti, "D", np.zeros((2, 2))), dtype=float).reshape(2, 2)
    n = A.shape[0]
    if A.shape != (n, n) or B.shape != (n, 2) or C.shape != (2, n):
        raise PrecompError(f"stage 1: LTI model needs A n×n, B n×2, C 2×n; got {A.shape}, {B.shape}, {C.shape}")
    if not np.all(np.isfinite(A)) or np.max(np.linalg.eigvals(A).real) >= 0:
        raise PrecompError("stage 1: the LTI model must be a stable closed loop (all poles in the left half-plane)")
    return A, B, C, D


def modal_realization(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, max_condition: float = 1e6
) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The same model with A block-diagonal (one block per real pole, complex pair or cluster): ((A, B, C, D), X).

    The states of the result are X⁻¹ z: A_m = X⁻¹ A X, B_m = X⁻¹ B, C_m = C X (the input-output behaviour is the
    model's). Stage 1 solves in these states because RK4's Jacobian then has the blocks' nonzeros instead of n²
    per interval (an order-8 model, as ``precomp learn`` chooses on every zoo machine, has 16 instead of 64).
    The block-diagonalising similarity is SLICOT's ``MB03RD`` (slycot; python-control's ``bdschur`` does the same)
    after the real Schur form, each of its elementary transformations bounded by √``max_condition`` (poles too
    close to be separated so share a block); an X still worse conditioned than ``max_condition`` is not used:
    the model is returned as it is (X = I).
    """
    from scipy.linalg import block_diag, schur
    from slycot import mb03rd

    n = A.shape[0]
    T, Z = schur(A, output="real")
    try:
        A_m, X, blocks, _ = mb03rd(n, T, Z, "U", "N", max(1.0, math.sqrt(max_condition)))
    except RuntimeError:  # slycot's SlycotError: the realization is only a speed-up, the model as it is still works
        X = None
    if X is None or not np.all(np.isfinite(X)) or np.linalg.cond(X) > max_condition:
        return (A, B, C, D), np.eye(n)
    in_blocks = block_diag(*(np.ones((size, size)) for size in blocks)).astype(bool)
    return (np.where(in_blocks, A_m, 0.0), np.linalg.solve(X, B), C @ X, D), X


def simulate_foh(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, t: np.ndarray, r: np.ndarray, z0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact response of ẋ = Az + Br, γ = Cz + Dr to r (N, 2) linear between the times t (N,) s, from z0.

    Returns (z (N, n), γ (N, 2)); matrix exponentials of the first-order-hold augmented system.
    """
    n = A.shape[0]
    m = B.shape[1]
    h = np.diff(np.asarray(t, dtype=float))
    from scipy.linalg import expm

    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = A
    big[:n, n : n + m] = B
    big[n : n + m, n + m :] = np.eye(m)
    E = expm(big[None, :, :] * h[:, None, None])
    phi, g0, g1 = E[:, :n, :n], E[:, :n, n : n + m], E[:, :n, n + m :]
    z = np.empty((len(t), n))
    z[0] = z0
    du = np.diff(r, axis=0) / h[:, None]
    for k in range(len(h)):
        z[k + 1] = phi[k] @ z[k] + g0[k] @ r[k] + g1[k] @ du[k]
    return z, z @ C.T + r @ D.T


def _rk4_vectorised(A: np.ndarray, B: np.ndarray, substeps: int, z: Any, r0: Any, r1: Any, h: Any) -> Any:
    """RK4 of ż = Az + Br over K intervals at once: columns of z (n, K), r0, r1 (2, K), steps h (1, K).

    The input is linear from r0 to r1 inside each interval (first-order hold). A few whole-matrix MX
    operations: evaluating and differentiating them costs a handful of small matrix products, where a
    scalar RK4 function mapped over the K intervals made IPOPT's Jacobian and Hessian 4x slower.
    """
    import casadi as ca

    n = A.shape[0]
    Am, Bm = ca.sparsify(ca.DM(A)), ca.DM(B)  # A block-diagonal (modal): its zeros stay out of the Jacobian
    dt = ca.repmat(h / substeps, n, 1)
    Bu0, dBu = ca.mtimes(Bm, r0), ca.mtimes(Bm, r1 - r0) / substeps
    x = z
    for j in range(substeps):
        ua, um, ub = Bu0 + dBu * j, Bu0 + dBu * (j + 0.5), Bu0 + dBu * (j + 1)
        k1 = ca.mtimes(Am, x) + ua
        k2 = ca.mtimes(Am, x + 0.5 * dt * k1) + um
        k3 = ca.mtimes(Am, x + 0.5 * dt * k2) + um
        k4 = ca.mtimes(Am, x + dt * k3) + ub
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _rk4_squaring_function(A: np.ndarray, B: np.ndarray, substeps: int) -> Any:
    """CasADi function (z, r0, r1, h) -> z after one interval of length h, the input linear from r0 to r1.

    RK4 with ``substeps`` = q·2^j sub-steps, evaluated as T4(M/substeps)^q squared j times.

    In the interval's own time σ ∈ [0, 1], the state w = (z, u, δ) with u = r0 + δσ, δ = r1 - r0 obeys
    w' = M w, M = [[hA, hB, 0], [0, 0, I], [0, 0, 0]]: autonomous and linear, so an RK4 step of size 1/m
    is the Taylor polynomial T4(M/m), and m steps are its m-th power. For stiff models (many sub-steps)
    this costs j matrix squarings instead of m RK4 stages, and keeps the expression (and its Hessian) small.
    """
    import casadi as ca

    n = A.shape[0]
    z, r0, r1, h = ca.SX.sym("z", n), ca.SX.sym("r0", 2), ca.SX.sym("r1", 2), ca.SX.sym("h")
    q, j = substeps, 0
    while q % 2 == 0:
        q //= 2
        j += 1
    m = n + 4
    M = ca.SX.zeros(m, m)
    M[:n, :n] = h * ca.DM(A)
    M[:n, n : n + 2] = h * ca.DM(B)
    M[n : n + 2, n + 2 : n + 4] = ca.DM.eye(2)
    X = M / substeps
    eye = ca.DM.eye(m)
    P = eye + ca.mtimes(X, eye + ca.mtimes(X / 2, eye + ca.mtimes(X / 3, eye + X / 4)))
    E = P
    for _ in range(q - 1):
        E = ca.mtimes(E, P)
    for _ in range(j):
        E = ca.mtimes(E, E)
    x = ca.mtimes(E[:n, :n], z) + ca.mtimes(E[:n, n : n + 2], r0) + ca.mtimes(E[:n, n + 2 : n + 4], r1 - r0)
    return ca.Function(f"rk4sq_{substeps}", [z, r0, r1, h], [x])


# --------------------------------------------------------------------------- problem data


@dataclass(frozen=True)
class _Scale:
    """Variable scaling: r = c + L r̂, z = z_c + Sz ẑ, Δτ = T0 Δτ̂, v_i = v_max_i v̂_i."""

    c: np.ndarray
    L: float
    z_c: np.ndarray
    Sz: np.ndarray
    T0: float


@dataclass(frozen=True)
class _Path:
    """The sampled contour and everything fixed before the solve."""

    s: np.ndarray
    xy: np.ndarray
    tan: np.ndarray
    nrm: np.ndarray
    mu: np.ndarray
    spacing: float
    a: np.ndarray
    vmax: np.ndarray
    r_box: np.ndarray | None  # (2, 2) workspace for r and γ, or None
    settle_mu: float  # how far (m) the held output may drift from the last point after the end


@dataclass
class _Guess:
    """Initial values (SI) for one solve."""

    dtau: np.ndarray
    r: np.ndarray
    z: np.ndarray
    v: np.ndarray


@dataclass
class _Boundary:
    """How a window starts and ends. ``z0``/``r0`` None: start at rest; else fixed, with the previous
    interval's velocity ``v_prev`` and step ``dtau_prev`` and the previous input ``r_prev``."""

    z0: np.ndarray | None = None
    r0: np.ndarray | None = None
    v_prev: np.ndarray | None = None
    dtau_prev: float = 0.0
    r_prev: np.ndarray | None = None
    end_at_rest: bool = True
    min_last_dtau: float | None = None


def n_points_for(length_m: float, tol_m: float, config: Stage1Settings) -> int:
    """N from the contour length and the tolerance: Δs = spacing_per_tolerance·μ at any length, at least
    ``min_points`` (longer contours than ``full_horizon_max_points`` are solved in receding windows)."""
    n = math.ceil(length_m / (config.spacing_per_tolerance * tol_m)) + 1
    return int(max(n, config.min_points))


def corner_arc_lengths(contour: Contour, min_turn_deg: float) -> np.ndarray:
    """Arc lengths (m) of the contour's vertices where its direction turns by more than ``min_turn_deg``."""
    start, end = contour.segments()
    d = end - start
    theta = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs(np.angle(np.exp(1j * (theta - np.roll(theta, 1)))))  # at vertex i, between segments i-1 and i
    seg_len = np.hypot(d[:, 0], d[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    return cum[turn > math.radians(min_turn_deg)]


def snap_to_corners(s: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """``s`` (increasing, m) with the interior point nearest each corner moved onto it (one corner per point)."""
    out = s.copy()
    taken = np.zeros(len(s), dtype=bool)
    taken[[0, -1]] = True  # the start/end point stays where the part starts
    for c in corners:
        k = int(np.argmin(np.abs(s - c)))
        if not taken[k] and s[k - 1] < c < s[k + 1]:
            out[k] = c
            taken[k] = True
    return out


def _sample_path(problem: ContourProblem, n_points: int, cfg: Stage1Settings) -> _Path:
    """N points from s = 0 to s = length (the start point again: a closed contour is traced once).

    The output is to stay within ``plan_band_fraction`` · μ of each point, and within μ of the last one while it
    comes to rest after the end; a_max and v_max are the problem's less ``output_limit_margin``.

    Equally spaced in arc length, except that with ``corner_snap_deg`` > 0 the point nearest each sharper
    corner is moved onto it: between two points the output may cut a corner unseen, by up to
    ~Δs/2 · cos(θ/2) for a corner of interior angle θ (32 µm at Δs = 90 µm and 90°).
    """
    contour, tol_m = problem.contour, problem.tol_m
    length = float(contour.length)
    samples = contour.sample(length / (n_points - 1))
    if samples.s.shape[0] != n_points - 1:
        raise PrecompError(f"stage 1: contour sampling gave {samples.s.shape[0]} points, expected {n_points - 1}")
    s = np.append(samples.s, length)
    if cfg.corner_snap_deg > 0:
        s = snap_to_corners(s, corner_arc_lengths(contour, cfg.corner_snap_deg))
    xy = np.vstack([contour.at(s[:-1]), np.asarray(contour.at(length), dtype=float).reshape(1, 2)])
    alpha = contour.tangent_angle(s[:-1])
    alpha = np.append(alpha, alpha[0])
    tan = np.column_stack([np.cos(alpha), np.sin(alpha)])
    nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
    box = np.asarray(problem.limits.position_m, dtype=float)
    band = np.full(n_points, cfg.plan_band_fraction * tol_m)
    keep = 1 - cfg.output_limit_margin
    a, v = problem.a_max_m_s2 * keep, problem.v_max_m_s * keep
    return _Path(s, xy, tan, nrm, band, length / (n_points - 1), a, v, box, settle_mu=tol_m)


def settle_times(A: np.ndarray, cfg: Stage1Settings) -> np.ndarray:
    """Times (s) after the last point at which the held-input drift is checked: ``settle_samples`` log-spaced
    from 1/ρ(A) to ``settle_span`` slowest time constants."""
    lam = np.abs(np.linalg.eigvals(A).real)
    return np.geomspace(
        1.0 / float(np.max(np.abs(np.linalg.eigvals(A)))),
        cfg.settle_span / float(lam.min()),
        max(cfg.settle_samples, 1),
    )


def settle_maps(model: tuple[np.ndarray, ...], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Output drift after the last point with the input held: e(t_j) = Ez_j z + Er_j r, as (J, 2, n), (J, 2, 2).

    With r held, γ(t) = C e^{At}(z - z_ss) + G0 r, z_ss = -A⁻¹B r, so γ(t) - G0 r = C e^{At}(z + A⁻¹B r).
    """
    from scipy.linalg import expm

    A, B, C, _ = model
    AiB = np.linalg.solve(A, B)
    Ez = np.stack([C @ expm(A * t) for t in times])
    return Ez, Ez @ AiB


def held_drift(model: tuple[np.ndarray, ...], z: np.ndarray, r: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Output (J, 2) m at ``times`` after the last point, input held at ``r`` from state ``z`` (exact)."""
    A, B, C, D = model
    Ez, Er = settle_maps(model, times)
    G0 = D - C @ np.linalg.solve(A, B)
    return Ez @ z + Er @ r + G0 @ r


def paper_acceleration(gamma: np.ndarray, dtau: np.ndarray) -> np.ndarray:
    """|∂²γ_k| (N-2, 2) m/s² with the paper's operator (γ_{k+1} - 2γ_k + γ_{k-1}) / (Δτ_{k-1} Δτ_k), eq. (8j)."""
    d2 = gamma[2:] - 2 * gamma[1:-1] + gamma[:-2]
    return np.abs(d2) / (dtau[:-1] * dtau[1:])[:, None]


def _foh_matrices(A: np.ndarray, B: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact first-order-hold discretization per step h (K,): z+ = Φ z + P r_0 + Q r_1, as (K, ...) arrays."""
    from scipy.linalg import expm

    n, m = B.shape
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = A
    big[:n, n : n + m] = B
    big[n : n + m, n + m :] = np.eye(m)
    E = expm(big[None, :, :] * h[:, None, None])
    phi, g0, g1 = E[:, :n, :n], E[:, :n, n : n + m], E[:, :n, n + m :]
    q = g1 / h[:, None, None]
    return phi, g0 - q, q


def _inverse_guess(
    model: tuple[np.ndarray, ...], path: _Path, t: np.ndarray, scale: _Scale, cfg: Stage1Settings
) -> tuple[np.ndarray, np.ndarray]:
    """States and inputs (SI) whose exact model output follows Ξ_k at the times t_k as closely as possible.

    Equality-constrained least squares (sparse KKT, one solve): the FOH dynamics exactly, rest at the
    start (and the end), minimise Σ‖γ_k - Ξ_k‖²/μ² + guess_smooth·Σ‖Δ²r_k/Δs‖²/ε² with ε = 0.01
    (a turning of 0.01 per point costs as much as a μ of error). The model inverse the optimizer would
    otherwise have to find from a lagging output, so IPOPT starts next to a feasible point.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    A, B, C, D = model
    N = path.xy.shape[0]
    n = A.shape[0]
    Sz, L = scale.Sz, scale.L
    A_s = (A * Sz[None, :]) / Sz[:, None]
    B_s = L * B / Sz[:, None]
    C_s = C * Sz[None, :] / L
    g_off = (C @ scale.z_c + D @ scale.c - scale.c) / L
    phi, P, Q = _foh_matrices(A_s, B_s, np.diff(t))
    nz, nr = N * n, N * 2
    sel0_z = sp.eye(n * (N - 1), nz, format="csr")
    sel1_z = sp.eye(n * (N - 1), nz, k=n, format="csr")
    sel0_r = sp.eye(2 * (N - 1), nr, format="csr")
    sel1_r = sp.eye(2 * (N - 1), nr, k=2, format="csr")
    dyn = sp.hstack(
        [
            sel1_z - sp.block_diag(list(phi), format="csr") @ sel0_z,
            -(sp.block_diag(list(P), format="csr") @ sel0_r) - sp.block_diag(list(Q), format="csr") @ sel1_r,
        ]
    )

    def at_point(k: int, mz: np.ndarray, mr: np.ndarray) -> Any:
        """Rows acting on (z_k, r_k) only."""
        rows = mz.shape[0]
        ez = sp.hstack([sp.csr_matrix((rows, k * n)), sp.csr_matrix(mz), sp.csr_matrix((rows, (N - 1 - k) * n))])
        er = sp.hstack([sp.csr_matrix((rows, k * 2)), sp.csr_matrix(mr), sp.csr_matrix((rows, (N - 1 - k) * 2))])
        return sp.hstack([ez, er])

    rest = [at_point(0, A_s, B_s)]
    rest_rhs = [np.zeros(n)]
    w_track = L / path.mu.max()
    extra_w, extra_y = [], []
    if cfg.end_at_rest and cfg.end_condition == "rest":
        rest.append(at_point(N - 1, A_s, B_s))
        rest_rhs.append(np.zeros(n))
    elif cfg.end_at_rest:
        # settle: the output with the input held after the end (its steady state included) is kept near
        # the last point, as tracking terms
        G0 = D - C @ np.linalg.solve(A, B)
        Ez, Er = settle_maps(model, settle_times(A, cfg))
        target = ((path.xy[-1] - G0 @ scale.c) / L) * w_track
        for ez, er in [*zip(Ez, Er, strict=True), (np.zeros((2, n)), np.zeros((2, 2)))]:
            extra_w.append(at_point(N - 1, ez * Sz[None, :] / L, er + G0) * w_track)
            extra_y.append(target)
    E = sp.vstack([dyn, *rest], format="csr")
    track = sp.hstack([sp.kron(sp.eye(N), C_s), sp.kron(sp.eye(N), D)]) * w_track
    y_track = ((path.xy - scale.c) / L - g_off).reshape(-1) * w_track
    d2 = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(N - 2, N))
    w_smooth = math.sqrt(cfg.guess_smooth) * (L / path.spacing) / 0.01
    smooth = sp.hstack([sp.csr_matrix((2 * (N - 2), nz)), sp.kron(d2, sp.eye(2)) * w_smooth])
    W = sp.vstack([track, smooth, *extra_w], format="csr")
    y = np.concatenate([y_track, np.zeros(2 * (N - 2)), *extra_y])
    H = (W.T @ W).tocsc()
    kkt = sp.bmat([[H, E.T], [E, None]], format="csc")
    rhs = np.concatenate([W.T @ y, np.zeros(dyn.shape[0]), *rest_rhs])
    x = spsolve(kkt, rhs)
    if not np.all(np.isfinite(x)):
        raise PrecompError(
            "stage 1: the model-inverse initial guess failed (singular system); use guess_state = 'simulate'"
        )
    z = x[:nz].reshape(N, n) * Sz + scale.z_c
    r = x[nz : nz + nr].reshape(N, 2) * L + scale.c
    return z, r


def _initial_guess(path: _Path, model: tuple[np.ndarray, ...], cfg: Stage1Settings) -> tuple[_Guess, _Scale]:
    """Kinematic time law, r and z per ``cfg.guess_state``, and the variable scaling."""
    A, B, C, D = model
    law = kinematic_time_law(path.s, path.xy, path.a, path.vmax, margin=cfg.guess_limit_margin)
    G0 = D - C @ np.linalg.solve(A, B)
    r = np.linalg.solve(G0, path.xy.T).T  # the output sits on Ξ at rest
    z_sim, g_sim = simulate_foh(A, B, C, D, law.t, r, np.linalg.solve(A, -B @ r[0]))
    lo, hi = path.xy.min(axis=0), path.xy.max(axis=0)
    c = 0.5 * (lo + hi)
    z_c = np.linalg.solve(A, -B @ c)
    # state scale from the simulated response (the static guess has no velocity-like states)
    zs = np.max(np.abs(z_sim - z_c), axis=0)
    zs = np.maximum(zs, 1e-6 * max(float(zs.max()), 1e-12))
    scale = _Scale(c=c, L=1e-3, z_c=z_c, Sz=zs, T0=float(np.median(law.dtau)))
    if cfg.guess_state == "inverse":
        z, r = _inverse_guess(model, path, law.t, scale, cfg)
        gamma = z @ C.T + r @ D.T
    elif cfg.guess_state == "simulate":
        z, gamma = z_sim, g_sim
    else:
        z = np.linalg.solve(A, -B @ r.T).T
        gamma = z @ C.T + r @ D.T
    v = np.diff(gamma, axis=0) / law.dtau[:, None]
    return _Guess(law.dtau, r, z, v), scale


def _substep_groups(A: np.ndarray, dtau_guess: np.ndarray, cfg: Stage1Settings) -> tuple[np.ndarray, np.ndarray]:
    """Per interval: RK4 sub-steps (N-1,) and the upper bound of Δτ (N-1,) s that keeps h·ρ(A) bounded."""
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    h_max = cfg.rk4_max_lambda_h / rho
    base = cfg.rk4_substeps
    growth = np.full(dtau_guess.shape, cfg.dtau_growth)
    ends = min(cfg.rest_intervals, len(growth))
    growth[:ends] = growth[-ends:] = max(cfg.dtau_growth, cfg.dtau_growth_at_rest)
    need = np.ceil(growth * dtau_guess / h_max).astype(int)
    # round the extra sub-steps up to base·2^j, so only a few distinct RK4 functions are built
    steps = np.full(dtau_guess.shape, base)
    more = need > base
    if more.any():
        steps[more] = base * 2 ** np.ceil(np.log2(need[more] / base)).astype(int)
    return steps, steps * h_max


# --------------------------------------------------------------------------- one NLP


class _NLP:
    """Eq. (8) on the points ``idx`` (contiguous) of the path, in scaled variables.

    :meth:`setup` builds the CasADi Opti problem once; :meth:`solve` solves it from an initial guess with a
    barrier strategy (a retry from another guess reuses the build). Results are SI arrays.
    """

    def __init__(
        self,
        path: _Path,
        idx: np.ndarray,
        model: tuple[np.ndarray, ...],
        scale: _Scale,
        bnd: _Boundary,
        cfg: Stage1Settings,
        t_norm: float,
        dtau_guess: np.ndarray,
    ) -> None:
        self.path, self.idx, self.model, self.scale, self.bnd, self.cfg = path, idx, model, scale, bnd, cfg
        self.t_norm = t_norm
        steps, dtau_ub = _substep_groups(model[0], dtau_guess, cfg)
        self.steps, self.dtau_ub = steps[idx[:-1]], dtau_ub[idx[:-1]]

    def setup(self) -> _NLP:
        """Build the variables, constraints (8b–8j) and cost (8a)."""
        import casadi as ca

        A, B, C, D = self.model
        sc, M, n = self.scale, len(self.idx), self.model[0].shape[0]
        self.A_h = sc.T0 * (A * sc.Sz[None, :]) / sc.Sz[:, None]
        self.B_h = sc.T0 * sc.L * B / sc.Sz[:, None]
        self.opti = ca.Opti()
        self.Z, self.R = self.opti.variable(n, M), self.opti.variable(2, M)
        self.DT, self.V = self.opti.variable(1, M - 1), self.opti.variable(2, M - 1)
        self._dynamics()
        G = ca.mtimes(ca.DM(C * sc.Sz[None, :] / sc.L), self.Z) + ca.mtimes(ca.DM(D), self.R)
        G = G + ca.repmat(ca.DM((C @ sc.z_c + D @ sc.c - sc.c) / sc.L), 1, M)
        self._band(G)
        self._kinematics(G)
        self._ends()
        self._workspace(G)
        self._cost()
        return self

    def _dynamics(self) -> None:
        """(8b): per sub-step count, RK4 over all its intervals at once."""
        Z, R, DT = self.Z, self.R, self.DT
        for ns in np.unique(self.steps):
            cols = np.nonzero(self.steps == ns)[0]
            if len(cols) == cols[-1] - cols[0] + 1:
                c0: Any = slice(int(cols[0]), int(cols[-1]) + 1)
                c1: Any = slice(int(cols[0]) + 1, int(cols[-1]) + 2)
            else:
                c0 = [int(c) for c in cols]
                c1 = [c + 1 for c in c0]
            if ns >= self.cfg.squaring_from and ns % 2 == 0:
                f = _rk4_squaring_function(self.A_h, self.B_h, int(ns)).map(len(cols))
                z_next = f(Z[:, c0], R[:, c0], R[:, c1], DT[:, c0])
            else:
                z_next = _rk4_vectorised(self.A_h, self.B_h, int(ns), Z[:, c0], R[:, c0], R[:, c1], DT[:, c0])
            self.opti.subject_to(z_next - Z[:, c1] == 0)

    def _band(self, G: Any) -> None:
        """(8c, 8f–h): the output in the local frame, zero tangential and |normal| within the band."""
        import casadi as ca

        path, L = self.path, self.scale.L
        xi = (path.xy[self.idx] - self.scale.c) / L
        tan, nrm, mu = path.tan[self.idx], path.nrm[self.idx], path.mu[self.idx]
        E = G - ca.DM(xi.T)
        self.opti.subject_to(ca.sum1(ca.DM((tan * (L / mu)[:, None]).T) * E) == 0)
        self.opti.subject_to(self.opti.bounded(-1, ca.vec(ca.sum1(ca.DM((nrm * (L / mu)[:, None]).T) * E)), 1))

    def _kinematics(self, G: Any) -> None:
        """(8i, 8j): the lifted chord velocity v_k Δτ_k = γ_{k+1} − γ_k within v_max, the acceleration linear in it."""
        import casadi as ca

        path, L, T0, M = self.path, self.scale.L, self.scale.T0, len(self.idx)
        V, DT, opti = self.V, self.DT, self.opti
        vT = ca.DM((path.vmax * T0 / path.spacing).reshape(2, 1))
        opti.subject_to(
            ca.repmat(vT, 1, M - 1) * V * ca.repmat(DT, 2, 1) - (L / path.spacing) * (G[:, 1:] - G[:, :-1]) == 0
        )
        opti.subject_to(opti.bounded(-1, ca.vec(V), 1))
        self.K = ca.DM((path.vmax / (path.a * T0)).reshape(2, 1))
        if M > 2 and self.cfg.acceleration_operator == "paper":
            # the paper's operator (γ_{k+1} - 2γ_k + γ_{k-1}) / (Δτ_{k-1} Δτ_k): on points equally spaced in arc
            # length it sees the path's turning only, not the tangential acceleration (docs/optimization.md)
            Ka = ca.DM((L / (path.a * T0 * T0)).reshape(2, 1))
            d2 = ca.repmat(Ka, 1, M - 2) * (G[:, 2:] - 2 * G[:, 1:-1] + G[:, :-2])
            prod = ca.repmat(DT[:, :-1] * DT[:, 1:], 2, 1)
            opti.subject_to(ca.vec(d2 - prod) <= 0)
            opti.subject_to(ca.vec(-d2 - prod) <= 0)
        elif M > 2:
            dV = ca.repmat(self.K, 1, M - 2) * (V[:, 1:] - V[:, :-1])
            half = ca.repmat(0.5 * (DT[:, :-1] + DT[:, 1:]), 2, 1)
            opti.subject_to(ca.vec(dV - half) <= 0)
            opti.subject_to(ca.vec(-dV - half) <= 0)

    def _ends(self) -> None:
        """The first interval's acceleration from rest (or the previous window), the end at rest or settled."""
        import casadi as ca

        bnd, K, V, DT, opti, T0 = self.bnd, self.K, self.V, self.DT, self.opti, self.scale.T0
        if bnd.z0 is None:
            first, first_half = K * V[:, 0], 0.5 * DT[0, 0]
        else:
            first = K * (V[:, 0] - ca.DM((bnd.v_prev / self.path.vmax).reshape(2, 1)))
            first_half = 0.5 * (bnd.dtau_prev / T0 + DT[0, 0])
        opti.subject_to(opti.bounded(-first_half, first, first_half))
        if bnd.end_at_rest:
            opti.subject_to(opti.bounded(-0.5 * DT[0, -1], K * V[:, -1], 0.5 * DT[0, -1]))
            if self.cfg.end_condition == "rest":
                opti.subject_to(self._steady(-1) == 0)
            else:
                self._settle()
        if bnd.min_last_dtau is not None:
            opti.subject_to(DT[0, -1] >= bnd.min_last_dtau / T0)
        if bnd.z0 is None:  # start at rest: the steady state of r_0
            opti.subject_to(self._steady(0) == 0)
        else:  # fixed to the previous window's point
            opti.subject_to(self.Z[:, 0] == ca.DM((bnd.z0 - self.scale.z_c) / self.scale.Sz))
            opti.subject_to(self.R[:, 0] == ca.DM((bnd.r0 - self.scale.c) / self.scale.L))

    def _steady(self, k: int) -> Any:
        """ż at point ``k`` (zero: the state is the steady state of the input there)."""
        import casadi as ca

        return ca.mtimes(ca.sparsify(ca.DM(self.A_h)), self.Z[:, k]) + ca.mtimes(ca.DM(self.B_h), self.R[:, k])

    def _settle(self) -> None:
        """With r held after the last point, the output comes to rest on it and stays within μ of it on the way.

        (All states at rest would also pin slow modes the output hardly sees, e.g. a pole next to a zero, at the
        price of a long stop; the steady state, t = ∞, is one of the samples: Ez = Er = 0 there.)
        """
        import casadi as ca

        A, B, C, D = self.model
        path, sc = self.path, self.scale
        G0 = D - C @ np.linalg.solve(A, B)
        Ez, Er = settle_maps(self.model, settle_times(A, self.cfg))
        Ez = np.concatenate([Ez, np.zeros((1, *Ez.shape[1:]))])
        Er = np.concatenate([Er, np.zeros((1, 2, 2))])
        frame = np.vstack([path.tan[self.idx[-1]], path.nrm[self.idx[-1]]]) * (sc.L / path.settle_mu)
        Mz = np.vstack([frame @ ez * sc.Sz[None, :] / sc.L for ez in Ez])
        Mr = np.vstack([frame @ (er + G0) for er in Er])
        off = np.tile(frame @ ((G0 @ sc.c - path.xy[self.idx[-1]]) / sc.L), len(Ez))
        drift = ca.mtimes(ca.DM(Mz), self.Z[:, -1]) + ca.mtimes(ca.DM(Mr), self.R[:, -1]) + ca.DM(off)
        self.opti.subject_to(self.opti.bounded(-1, drift, 1))

    def _workspace(self, G: Any) -> None:
        """(8d, 8e): time steps bounded above where RK4 would lose accuracy; r and γ in the workspace."""
        import casadi as ca

        opti, M, sc, box = self.opti, len(self.idx), self.scale, self.path.r_box
        opti.subject_to(opti.bounded(0, ca.vec(self.DT), ca.DM(self.dtau_ub / sc.T0)))
        lo = ca.vec(ca.repmat(ca.DM(((box[:, 0] - sc.c) / sc.L).reshape(2, 1)), 1, M))
        hi = ca.vec(ca.repmat(ca.DM(((box[:, 1] - sc.c) / sc.L).reshape(2, 1)), 1, M))
        opti.subject_to(opti.bounded(lo, ca.vec(self.R), hi))
        opti.subject_to(opti.bounded(lo, ca.vec(G), hi))

    def _cost(self) -> None:
        """(8a): total time + input smoothness, normalised by the guess's duration."""
        import casadi as ca

        sc, bnd = self.scale, self.bnd
        r_all = self.R
        if bnd.r_prev is not None:
            r_all = ca.horzcat(ca.DM((bnd.r_prev - sc.c) / sc.L), self.R)
        n_terms = max(int(r_all.shape[1]) - 2, 1)
        d2 = (r_all[:, 2:] - 2 * r_all[:, 1:-1] + r_all[:, :-2]) * (sc.L / self.path.spacing)
        smooth = ca.sumsqr(d2) / n_terms
        self.opti.minimize((sc.T0 * ca.sum2(self.DT) + self.cfg.smooth_weight_s * smooth) / self.t_norm)

    def solve(
        self, guess: _Guess, mu_strategy: str, mu_init: float, progress: Progress | None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Solve from ``guess``; returns the SI arrays (z, r, dtau, v) and IPOPT's status, iterations, seconds."""
        sc, idx, opti = self.scale, self.idx, self.opti
        n, M = self.model[0].shape[0], len(idx)
        opti.set_initial(self.Z, ((guess.z[idx] - sc.z_c) / sc.Sz).T)
        opti.set_initial(self.R, ((guess.r[idx] - sc.c) / sc.L).T)
        opti.set_initial(self.DT, (np.minimum(guess.dtau[idx[:-1]], self.dtau_ub) / sc.T0).reshape(1, -1))
        opti.set_initial(self.V, np.clip(guess.v[idx[:-1]] / self.path.vmax, -1, 1).T)
        opti.solver("ipopt", ipopt.stage1_options(self.cfg, mu_strategy, mu_init))
        if progress is not None:
            opti.callback(lambda i: progress(f"stage 1: IPOPT iteration {i}"))
        t0 = time.perf_counter()
        with interruptible():  # CasADi turns Ctrl-C into a failed solve: stop instead of keeping its iterate
            try:
                value = opti.solve().value
            except RuntimeError:
                value = opti.debug.value
        seconds = time.perf_counter() - t0
        status, iterations, converged = ipopt.outcome(opti.stats())
        sol = {
            "z": (np.atleast_2d(value(self.Z)).reshape(n, M).T * sc.Sz) + sc.z_c,
            "r": np.atleast_2d(value(self.R)).reshape(2, M).T * sc.L + sc.c,
            "dtau": np.atleast_1d(value(self.DT)).reshape(-1) * sc.T0,
            "v": np.atleast_2d(value(self.V)).reshape(2, M - 1).T * self.path.vmax,
        }
        info = {"status": status, "iterations": iterations, "solve_s": seconds, "ipopt_success": converged}
        return sol, info


# --------------------------------------------------------------------------- result assembly


def _assemble(
    path: _Path,
    model: tuple[np.ndarray, ...],
    states: np.ndarray,
    sol: dict[str, np.ndarray],
    info: dict[str, Any],
    cfg: Stage1Settings,
    windows: int,
    guess_T: float,
) -> Stage1Result:
    """Stage1Result from the SI solution arrays, with the exact-model check and the success decision.

    ``model`` is the one solved (:func:`modal_realization`), ``states`` its X: the result's z is X z, the states
    of the model the caller gave.
    """
    A, B, C, D = model
    status, iterations, solve_s = info["status"], info["iterations"], info["solve_s"]
    z, r, dtau = sol["z"], sol["r"], np.maximum(sol["dtau"], 0.0)
    gamma = z @ C.T + r @ D.T
    err = gamma - path.xy
    deviation = np.sum(err * path.nrm, axis=1)
    tangential = np.sum(err * path.tan, axis=1)
    t = np.concatenate([[0.0], np.cumsum(dtau)])
    positive = bool(np.all(dtau > 0))
    if positive:
        _, g_exact = simulate_foh(A, B, C, D, t, r, z[0])
        model_error = float(np.max(np.hypot(*(g_exact - gamma).T)))
    else:
        g_exact, model_error = gamma, float("nan")
    within = bool(np.all(np.abs(deviation) <= path.mu * (1 + cfg.deviation_rtol)))
    flat = bool(np.all(np.abs(tangential) <= path.mu * cfg.deviation_rtol + 1e-9))
    success = info["ipopt_success"] and within and flat and positive and bool(np.all(np.isfinite(r)))
    if not success:
        # an unconverged iterate need not satisfy the dynamics: report what the model does with its r
        gamma = g_exact
        deviation = np.sum((gamma - path.xy) * path.nrm, axis=1)
    if positive:
        vel, acc = discrete_kinematics(gamma, dtau)
    else:
        vel = np.full((len(dtau), 2), np.nan)
        acc = np.full((len(t), 2), np.nan)
    mu_um = float(path.mu.max()) * 1e6
    message = (
        f"stage 1 {'solved' if success else 'FAILED'} ({status}, {iterations} iterations, {solve_s:.2f} s): "
        f"T = {t[-1]:.4f} s, N = {len(t)}, max predicted deviation {np.max(np.abs(deviation)) * 1e6:.2f} µm "
        f"(tolerance {mu_um:g} µm)"
    )
    return Stage1Result(
        s=path.s.copy(),
        dtau=dtau,
        t=t,
        r=r,
        gamma=gamma,
        deviation=deviation,
        T_s=float(t[-1]),
        status=status,
        iterations=iterations,
        solve_s=solve_s,
        success=success,
        xy=path.xy.copy(),
        z=z @ states.T,
        velocity=vel,
        acceleration=acc,
        mu_m=path.mu.copy(),
        model_error_m=model_error,
        windows=windows,
        guess_T_s=guess_T,
        message=message,
        meta={
            "a_max_m_s2": path.a.tolist(),
            "v_max_m_s": path.vmax.tolist(),
            "spacing_m": path.spacing,
            "acceleration_operator": cfg.acceleration_operator,
            "paper_acceleration_max_m_s2": paper_acceleration(gamma, dtau).max(axis=0).tolist() if positive else [],
            "chord_acceleration_max_m_s2": np.abs(acc).max(axis=0).tolist(),
        },
    )


def _raise_if_failed(result: Stage1Result) -> Stage1Result:
    """Return a successful result; otherwise raise :class:`Stage1Error` carrying it."""
    if result.success:
        return result
    raise Stage1Error(
        f"stage 1: {ipopt.failure_reason(result.status)}; best iterate: max predicted normal deviation "
        f"{result.max_deviation_m * 1e6:.1f} µm for a band of {result.mu_m.max() * 1e6:g} µm, T = {result.T_s:.4f} s",
        replace(result, success=False),
    )


def _settings(settings: OptimizerSettings | Stage1Settings | None) -> Stage1Settings:
    """Stage 1's table of ``settings`` (default: the package's ``optimize.toml``)."""
    if settings is None:
        return default_settings().stage1
    return settings.stage1 if isinstance(settings, OptimizerSettings) else settings


def _setup(
    problem: ContourProblem, lti: Any, cfg: Stage1Settings, n_points: int | None
) -> tuple[tuple[np.ndarray, ...], np.ndarray, _Path, _Guess, _Scale]:
    """The model's arrays in block-diagonal states and their X (:func:`modal_realization`), the sampled path,
    initial guess and scaling, shared by both solvers."""
    model, states = modal_realization(*_model_arrays(lti))
    if n_points is None:
        n_points = n_points_for(float(problem.contour.length), problem.tol_m, cfg)
    if int(n_points) < 3:
        raise PrecompError(f"stage 1: need at least 3 points, got {n_points}")
    path = _sample_path(problem, int(n_points), cfg)
    guess, scale = _initial_guess(path, model, cfg)
    return model, states, path, guess, scale


# --------------------------------------------------------------------------- public API


def solve_stage1(
    problem: ContourProblem,
    lti: Any,
    settings: OptimizerSettings | Stage1Settings | None = None,
    *,
    n_points: int | None = None,
    progress: Progress | None = None,
    on_commit: Callable[[Committed], None] | None = None,
) -> Stage1Result:
    """Minimum-time trajectory of the LTI model ``lti`` (continuous A, B, C, D; SI) along the problem's contour.

    The output is planned within ``plan_band_fraction`` · μ of the contour and within the problem's a_max and
    v_max per axis; the workspace bounds r and γ. ``n_points`` overrides N (default from the length and μ, see
    ``optimize.toml``). ``progress`` receives one-line status strings (per IPOPT iteration). Raises
    :class:`Stage1Error` (a PrecompError) when no trajectory within the tolerance is found; its ``result``
    holds the best iterate flagged ``success=False``. A contour of more than ``full_horizon_max_points`` points
    is solved in receding windows (:func:`solve_stage1_receding`).
    """
    cfg = _settings(settings)
    n = n_points if n_points is not None else n_points_for(float(problem.contour.length), problem.tol_m, cfg)
    if n > cfg.full_horizon_max_points:
        return solve_stage1_receding(problem, lti, cfg, n_points=n, progress=progress, on_commit=on_commit)
    model, states, path, guess, scale = _setup(problem, lti, cfg, n)
    idx = np.arange(path.s.shape[0])
    guess_T = float(np.sum(guess.dtau))
    nlp = _NLP(path, idx, model, scale, _Boundary(end_at_rest=cfg.end_at_rest), cfg, guess_T, guess.dtau).setup()
    best: Stage1Result | None = None
    for attempt, state in enumerate((cfg.guess_state, *cfg.retry_guess_states)):
        if attempt > 0:
            if progress is not None:
                progress(f"stage 1: {best.message}; retrying from the {state!r} initial guess")
            guess, _ = _initial_guess(path, model, replace(cfg, guess_state=state))
        # a retry also changes the barrier strategy (the default is tuned for a nearly feasible start)
        mu = (cfg.mu_strategy, cfg.mu_init) if attempt == 0 else (cfg.retry_mu_strategy, 0.1)
        sol, info = nlp.solve(guess, *mu, progress)
        result = _assemble(path, model, states, sol, info, cfg, 1, guess_T)
        if best is not None:  # keep the better of the attempts, with the solve effort of all of them
            effort = {"iterations": best.iterations + result.iterations, "solve_s": best.solve_s + result.solve_s}
            better = result if (result.success, -result.T_s) > (best.success, -best.T_s) else best
            result = replace(better, **effort, meta={**better.meta, "attempts": attempt + 1})
        best = result
        # IPOPT finds local optima: one far slower than the kinematic law is worth another start, and so is
        # running out of iterations (an infeasible problem is not: it would only fail again, slowly)
        slow = best.success and best.T_s > cfg.retry_slower_than * guess_T
        if not (slow or (not best.success and best.status == "Maximum_Iterations_Exceeded")):
            break
    assert best is not None
    if progress is not None:
        progress(best.message)
    return _raise_if_failed(best)


def _window_guess(
    model: tuple[np.ndarray, ...], guess: _Guess, prev: tuple[int, dict[str, np.ndarray]], k1: int
) -> _Guess:
    """A window's initial guess: the previous window's solution where they overlap, then the model's
    response to the global guess's input from there (so the guess obeys the dynamics throughout)."""
    A, B, C, D = model
    p0, sol = prev
    p1 = p0 + sol["r"].shape[0] - 1
    g = _Guess(guess.dtau.copy(), guess.r.copy(), guess.z.copy(), guess.v.copy())
    g.z[p0 : p1 + 1], g.r[p0 : p1 + 1] = sol["z"], sol["r"]
    g.dtau[p0:p1], g.v[p0:p1] = np.maximum(sol["dtau"], 1e-12), sol["v"]
    if k1 > p1:
        t = np.concatenate([[0.0], np.cumsum(g.dtau[p1:k1])])
        zs, gs = simulate_foh(A, B, C, D, t, g.r[p1 : k1 + 1], g.z[p1])
        g.z[p1 : k1 + 1] = zs
        g.v[p1:k1] = np.diff(gs, axis=0) / g.dtau[p1:k1, None]
    return g


@dataclass(frozen=True)
class Committed:
    """The points a receding horizon has committed so far: arc length ``s`` (n,) m, time ``t`` (n,) s and model
    input ``r`` (n, 2) m, as the final :class:`Stage1Result` holds them unless a later window backtracks;
    ``guess_T_s`` the whole contour's duration on the kinematic time law of the initial guess, s."""

    s: np.ndarray
    t: np.ndarray
    r: np.ndarray
    guess_T_s: float


@dataclass
class _Receding:
    """The solution assembled window by window (SI arrays over all N points) and the solve effort so far."""

    z: np.ndarray
    r: np.ndarray
    dtau: np.ndarray
    v: np.ndarray
    statuses: list[str] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    windows: int = 0
    ok: bool = True

    def commit(self, k0: int, keep: int, sol: dict[str, np.ndarray]) -> None:
        """Take the first ``keep`` points of a window's solution starting at point ``k0``."""
        sl = slice(k0, k0 + keep)
        self.z[sl], self.r[sl] = sol["z"][:keep], sol["r"][:keep]
        self.dtau[k0 : k0 + keep - 1] = sol["dtau"][: keep - 1]
        self.v[k0 : k0 + keep - 1] = sol["v"][: keep - 1]

    def committed(self, s: np.ndarray, n: int, guess_T_s: float) -> Committed:
        """Copies of the first ``n`` points' time law and input (the time as :func:`_assemble` makes it)."""
        t = np.concatenate([[0.0], np.cumsum(np.maximum(self.dtau[: n - 1], 0.0))])
        return Committed(s=s[:n].copy(), t=t, r=self.r[:n].copy(), guess_T_s=guess_T_s)

    def boundary(self, k0: int, end_at_rest: bool) -> _Boundary:
        """How a window starting at point ``k0`` starts: at rest, or where the committed solution is."""
        if k0 == 0:
            return _Boundary(end_at_rest=end_at_rest)
        return _Boundary(
            z0=self.z[k0],
            r0=self.r[k0],
            v_prev=self.v[k0 - 1],
            dtau_prev=float(self.dtau[k0 - 1]),
            r_prev=self.r[k0 - 1],
            end_at_rest=end_at_rest,
        )


def solve_stage1_receding(
    problem: ContourProblem,
    lti: Any,
    settings: OptimizerSettings | Stage1Settings | None = None,
    *,
    n_points: int | None = None,
    progress: Progress | None = None,
    on_commit: Callable[[Committed], None] | None = None,
) -> Stage1Result:
    """Stage 1 solved over windows of ``horizon_points`` points, consecutive windows sharing ``overlap_points``.

    Each window starts from the state, input and velocity the previous one reached at its first point
    (fixed), and keeps its first ``horizon_points - overlap_points`` points; the overlap lets a window see what
    follows before committing. A window that does not reach the end may not leave its last interval
    faster than the kinematic time law allows there, so the next window can always brake (kinematically).
    A window that fails is solved again together with the previous one (from that one's start; at most
    ``max_backtracks`` times), since the state committed before may leave no feasible way on.
    Same arguments and result as :func:`solve_stage1` (``windows``: solves made; IPOPT figures summed).
    ``on_commit`` receives the committed points after each window that does not reach the end (a backtrack may
    still change them: a consumer checks what it read against the result).
    """
    cfg = _settings(settings)
    model, states, path, guess, scale = _setup(problem, lti, cfg, n_points)
    H, ov, N = cfg.horizon_points, cfg.overlap_points, path.s.shape[0]
    acc = _Receding(np.zeros((N, model[0].shape[0])), np.zeros((N, 2)), np.zeros(N - 1), np.zeros((N - 1, 2)))
    starts: list[int] = []  # first points of the committed windows
    k0, span, backtracks = 0, H, 0
    prev: tuple[int, dict[str, np.ndarray]] | None = None
    while True:
        k1 = min(k0 + span - 1, N - 1)
        last = k1 == N - 1
        idx = np.arange(k0, k1 + 1)
        bnd = acc.boundary(k0, cfg.end_at_rest and last)
        if not last:
            bnd.min_last_dtau = float(guess.dtau[k1 - 1])
        window_guess = guess if prev is None else _window_guess(model, guess, prev, k1)
        t_norm = float(np.sum(guess.dtau[k0:k1]))
        nlp = _NLP(path, idx, model, scale, bnd, cfg, t_norm, window_guess.dtau).setup()
        sol, info = nlp.solve(window_guess, cfg.mu_strategy, cfg.mu_init, None)
        acc.windows += 1
        acc.iterations += info["iterations"]
        acc.seconds += info["solve_s"]
        if progress is not None:
            progress(f"stage 1: window {acc.windows} (points {k0}-{k1} of {N - 1}): {info['status']}")
        if not info["ipopt_success"] and starts and backtracks < cfg.max_backtracks:
            # the committed state may leave no way on (it was chosen without seeing this far):
            # solve again from the previous window's start, over both windows
            backtracks += 1
            k0 = starts.pop()
            span, prev = k1 - k0 + 1, None
            continue
        acc.statuses.append(info["status"])
        acc.ok = acc.ok and info["ipopt_success"]
        keep = len(idx) if last or not info["ipopt_success"] else len(idx) - ov
        prev = (k0, sol)
        starts.append(k0)
        acc.commit(k0, keep, sol)
        if on_commit is not None and not last and info["ipopt_success"]:
            on_commit(acc.committed(path.s, k0 + keep, float(np.sum(guess.dtau))))
        if last or not info["ipopt_success"]:
            if not last:  # flagged: the rest is the initial guess
                acc.z[k0 + keep :], acc.r[k0 + keep :] = guess.z[k0 + keep :], guess.r[k0 + keep :]
                acc.dtau[k0 + keep - 1 :] = guess.dtau[k0 + keep - 1 :]
            break
        k0, span = k0 + keep - 1, H
    status = next((s for s in acc.statuses if s not in ipopt.SUCCESS), acc.statuses[-1])
    info = {"status": status, "iterations": acc.iterations, "solve_s": acc.seconds, "ipopt_success": acc.ok}
    sol_all = {"z": acc.z, "r": acc.r, "dtau": acc.dtau, "v": acc.v}
    result = _assemble(path, model, states, sol_all, info, cfg, acc.windows, float(np.sum(guess.dtau)))
    if progress is not None:
        progress(result.message)
    return _raise_if_failed(result)
