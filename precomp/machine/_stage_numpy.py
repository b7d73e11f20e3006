"""Plain-NumPy reference implementation of the simulated stage's fixed-step core.

It computes exactly what :func:`precomp.machine._stage_numba.simulate` computes, with NumPy
operations over both axes at once and a Python loop over controller steps, so that tests can
check the compiled core against it. It is ~1000x slower; use it only on short runs.

The layout of the per-axis parameter vector and of the state vector is defined here and shared
with the compiled core.
"""

from __future__ import annotations

import numpy as np

# --- per-axis parameter vector (float64), index names -------------------------------------------------------
KP, KI, KD, MHAT, VF_ALPHA, FSAT, CL_ON = 0, 1, 2, 3, 4, 5, 6
FRIC_ON, FC, FS, VS, SIGMA0, SIGMA1, SIGMA2 = 7, 8, 9, 10, 11, 12, 13
COG_A, COG_K, COG_PHI, END_A, END_L, END_LO, END_HI = 14, 15, 16, 17, 18, 19, 20
RIP_A, RIP_K, RIP_PHI = 21, 22, 23
CAB_K, CAB_P0, CAB_F0, CAB_D, CAB_SLOPE, CAB_V = 24, 25, 26, 27, 28, 29
ENC_Q, ENC_A, ENC_K = 30, 31, 32  # *_K: periods per m; *_PHI: phase in periods
COUPLE, TAB_LO, TAB_INV_STEP = 33, 34, 35
N_PARAMS = 36

# --- per-axis state vector -------------------------------------------------------------------------------------
# plant: rigid position p (m), velocity v (m/s), modal displacement q (m) and velocity qd (m/s), motor force f (N),
# LuGre bristle deflection z (m); controller: integrator (N), filtered velocity (m/s), last measurement (m),
# command waiting for the next step (N, the one-sample delay).
S_P, S_V, S_Q, S_QD, S_F, S_Z, S_I, S_VF, S_YPREV, S_UPREV = range(10)
N_STATE = 10

# --- periodic shapes (2 axes × 3 × SHAPE_POINTS + 1): one period of cogging, ripple and encoder error ----------
SHAPE_COG, SHAPE_RIP, SHAPE_ENC = 0, 1, 2
SHAPE_POINTS = 1024

#: the end effect is evaluated only within this many decay lengths of a track end (exp(-20) ~ 2e-9)
END_RANGE = 20.0
#: beyond |v| = 6 Stribeck velocities exp(-(v/vs)^2) < 3e-16 is taken as 0
STRIBECK_CUT = 6.0
#: beyond beta*h = 40 the bristle transient exp(-beta*h) < 5e-18 is taken as 0
BRISTLE_CUT = 40.0


def periodic(shapes: np.ndarray, kind: int, cycles: np.ndarray) -> np.ndarray:
    """One value per axis of the periodic shape ``kind`` at ``cycles`` (periods), linear between table points."""
    frac = cycles - np.floor(cycles)
    pos = frac * SHAPE_POINTS
    i = np.minimum(pos.astype(np.int64), SHAPE_POINTS - 1)
    w = pos - i
    row = shapes[np.arange(2), kind]
    return (1.0 - w) * row[np.arange(2), i] + w * row[np.arange(2), i + 1]


def encoder(par: np.ndarray, shapes: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Encoder reading (m) of carriage positions ``pos`` (one per axis): interpolation error, then quantisation."""
    val = pos + par[:, ENC_A] * periodic(shapes, SHAPE_ENC, par[:, ENC_K] * pos)
    quant = par[:, ENC_Q]
    q = np.where(quant > 0, quant, 1.0)
    return np.where(quant > 0, np.floor(val / q + 0.5) * q, val)


def nonlinear_force(
    par: np.ndarray, shapes: np.ndarray, st: np.ndarray, dist: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Force (N) on each carriage from everything that is not the motor, held over a sub-step of ``h`` s.

    Returns the force and the bristle state at the end of the sub-step (exact exponential update for the
    velocity at its start).
    """
    p, v, f, z = st[:, S_P], st[:, S_V], st[:, S_F], st[:, S_Z]
    # LuGre friction with the exact solution of dz/dt = v - sigma0 |v| z / g(v) for constant v
    ratio = v / par[:, VS]
    ev = np.where(np.abs(ratio) < STRIBECK_CUT, np.exp(-(ratio * ratio)), 0.0)
    g = par[:, FC] + (par[:, FS] - par[:, FC]) * ev
    moving = np.abs(v) > 1e-15
    beta = np.where(moving, par[:, SIGMA0] * np.abs(v) / g, 1.0)
    bh = beta * h
    em = np.where(bh < BRISTLE_CUT, np.expm1(-bh), -1.0)
    zss = v / beta
    z_new = np.where(moving, zss + (z - zss) * (1.0 + em), z + v * h)
    z_avg = np.where(moving, zss + (z - zss) * (-em) / bh, z + 0.5 * v * h)
    f_fric = par[:, SIGMA0] * z_avg + par[:, SIGMA1] * ev * (z_new - z) / h + par[:, SIGMA2] * v
    on = par[:, FRIC_ON] > 0
    f_fric = np.where(on, f_fric, 0.0)
    z_new = np.where(on, z_new, z)
    # cogging and the magnet track's end effect
    f_cog = par[:, COG_A] * periodic(shapes, SHAPE_COG, par[:, COG_K] * p + par[:, COG_PHI])
    d_lo = p - par[:, END_LO]
    d_hi = par[:, END_HI] - p
    near = np.minimum(d_lo, d_hi) < END_RANGE * par[:, END_L]
    end = par[:, END_A] * (np.exp(-d_hi / par[:, END_L]) - np.exp(-d_lo / par[:, END_L]))
    f_cog = f_cog + np.where(near & (par[:, END_A] != 0.0), end, 0.0)
    # force ripple proportional to the motor force
    f_rip = f * par[:, RIP_A] * periodic(shapes, SHAPE_RIP, par[:, RIP_K] * p + par[:, RIP_PHI])
    # cable carrier: bending (position) and drag (direction)
    f_cab = -(par[:, CAB_K] * (p - par[:, CAB_P0]) + par[:, CAB_F0]) - par[:, CAB_D] * (
        1.0 + par[:, CAB_SLOPE] * p
    ) * v / np.sqrt(v * v + par[:, CAB_V] ** 2)
    # x -> y coupling: a fraction of the x motor force acts on y
    f_cpl = np.array([0.0, par[1, COUPLE] * f[0]])
    return -f_fric + f_cog + f_rip + f_cab + dist + f_cpl, z_new


def step_matrices(par: np.ndarray, tables: np.ndarray, p_y: float) -> np.ndarray:
    """The sub-step transition [A | B_u | B_n] (2 × 5 × 7) of each axis at the y position ``p_y`` (m).

    Rows of the rigid body and the current loop do not depend on the mode frequency and come from
    the first table entry; the mode rows are interpolated linearly in y (where ``TAB_INV_STEP`` is not 0).
    """
    n_tab = tables.shape[1]
    out = tables[:, 0].copy()
    for a in range(2):
        if par[a, TAB_INV_STEP] == 0.0:  # the mode frequency does not vary: first entry
            continue
        pos = (p_y - par[a, TAB_LO]) * par[a, TAB_INV_STEP]
        i = min(max(int(np.floor(pos)), 0), n_tab - 2)
        w = min(max(pos - i, 0.0), 1.0)
        out[a, 2:4] = (1.0 - w) * tables[a, i, 2:4] + w * tables[a, i + 1, 2:4]
    return out


def setpoint_at(r: np.ndarray, rate_hz: float, delay: float, j: int, dt_c: float) -> np.ndarray:
    """Setpoint (2 × 3: position m, velocity m/s, acceleration m/s²) at controller step ``j``.

    The uniform cubic B-spline of the samples ``r`` (N × 2) delayed by ``delay`` samples; held outside.
    """
    n_ref = r.shape[0]
    s = j * (rate_hz * dt_c) - delay
    m = np.floor(s)
    tau = s - m
    idx = np.clip(int(m) + np.arange(-1, 3), 0, n_ref - 1)
    p0, p1, p2, p3 = r[idx[0]], r[idx[1]], r[idx[2]], r[idx[3]]
    t2, t3, u1 = tau * tau, tau * tau * tau, 1.0 - tau
    pos = (u1 * u1 * u1 * p0 + (3 * t3 - 6 * t2 + 4) * p1 + (-3 * t3 + 3 * t2 + 3 * tau + 1) * p2 + t3 * p3) / 6.0
    vel = (-(u1 * u1) * p0 + (3 * t2 - 4 * tau) * p1 + (-3 * t2 + 2 * tau + 1) * p2 + t2 * p3) * (0.5 * rate_hz)
    acc = (u1 * p0 + (3 * tau - 2) * p1 + (1 - 3 * tau) * p2 + tau * p3) * (rate_hz * rate_hz)
    return np.stack([pos, vel, acc], axis=1)


def simulate(
    r: np.ndarray,
    rate_hz: float,
    delay: float,
    dist: np.ndarray,
    dist_rate_hz: float,
    par: np.ndarray,
    tables: np.ndarray,
    shapes: np.ndarray,
    state: np.ndarray,
    substeps: int,
    dt_c: float,
    n_steps: int,
) -> np.ndarray:
    """Run the controller and plant for ``n_steps`` controller steps; the NumPy twin of the compiled core.

    ``r``: the (limited) reference samples, N × 2 (m) at ``rate_hz``, turned into setpoints by
    :func:`setpoint_at` with ``delay`` samples; ``dist``: the slow disturbance force (N) sampled at
    ``dist_rate_hz`` from t0 on (at least n_steps * dist_rate_hz * dt_c + 2 samples), linear in between;
    ``par`` 2 × N_PARAMS, ``tables`` 2 × T × 5 × 7, ``shapes`` 2 × 3 × (SHAPE_POINTS + 1),
    ``state`` 2 × N_STATE (updated in place).
    Returns the encoder reading (m), n_steps × 2, at each controller instant t0 + j dt_c.
    """
    h = dt_c / substeps
    meas = np.empty((n_steps, 2))
    st = state
    for j in range(n_steps):
        sp = setpoint_at(r, rate_hz, delay, j, dt_c)
        c_d = j * (dist_rate_hz * dt_c)
        k_d = int(np.floor(c_d))
        w_d = c_d - k_d
        d_now = (1.0 - w_d) * dist[k_d] + w_d * dist[k_d + 1]
        # controller at t_j: measure, PID + feedforward, saturate; the command is applied one step later
        y = encoder(par, shapes, st[:, S_P] + st[:, S_Q])
        meas[j] = y
        e = sp[:, 0] - y
        st[:, S_VF] = par[:, VF_ALPHA] * st[:, S_VF] + (1.0 - par[:, VF_ALPHA]) * (y - st[:, S_YPREV]) / dt_c
        st[:, S_YPREV] = y
        i_new = st[:, S_I] + par[:, KI] * dt_c * e
        u = par[:, KP] * e + i_new + par[:, KD] * (sp[:, 1] - st[:, S_VF]) + par[:, MHAT] * sp[:, 2]
        sat = np.abs(u) > par[:, FSAT]
        st[:, S_I] = np.where(sat & (e * u > 0.0), st[:, S_I], i_new)
        u = np.clip(u, -par[:, FSAT], par[:, FSAT])
        u_apply = st[:, S_UPREV].copy()
        st[:, S_UPREV] = u
        st[:, S_F] = np.where(par[:, CL_ON] > 0, st[:, S_F], u_apply)
        for _ in range(substeps):
            f_nl, z_new = nonlinear_force(par, shapes, st, d_now, h)
            m = step_matrices(par, tables, st[1, S_P])
            lin = st[:, :5].copy()
            for a in range(2):
                st[a, :5] = m[a, :, :5] @ lin[a] + m[a, :, 5] * u_apply[a] + m[a, :, 6] * f_nl[a]
            st[:, S_Z] = z_new
    return meas
