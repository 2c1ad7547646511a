"""The paper's speed profile: a piecewise-quartic s(t) from a small QP, solved exactly (KKT system,
active set) and by OSQP where that does not settle.

Formulation
-----------
The horizon [0, T] is split into ``n`` segments of equal duration D = T/n. Each segment is a
quartic written in *normalised* time tau = t_local / D in [0, 1]:

    s_i(tau) = c_i0 + c_i1 tau + c_i2 tau^2 + c_i3 tau^3 + c_i4 tau^4        (all c_ik in metres)

so the paper's coefficients are a_i = c_i0, b_i = c_i1 / D, c_i = c_i2 / D^2, d_i = c_i3 / D^3,
e_i = c_i4 / D^4, and ds/dt = s'/D, d2s/dt2 = s''/D^2, d3s/dt3 = s'''/D^3.

Variables (5n + 2n): the coefficients, and per segment one speed slack sigma_i (units D*m/s) and
one acceleration slack rho_i (D^2*m/s^2), all >= 0.

Cost, in physical units (in the normalised variables it is a fixed pattern scaled by powers of D):

    sum_i int_0^D (w_acc sdd^2 + w_jerk sddd^2) dt      = sum_i w_acc/D^3 c_i'H2 c_i + w_jerk/D^5 c_i'H3 c_i
  + w_fit sum_{k=1..n} (s(kD) - s_fit_k)^2
  + sum_i w_slack_lin sigma_i/D + w_slack_quad (sigma_i/D)^2
  + sum_i w_slack_acc_lin rho_i/D^2 + w_slack_acc_quad (rho_i/D^2)^2

H2, H3 are the closed-form Gram matrices of the 2nd and 3rd derivatives of 1, tau, ..., tau^4 on
[0, 1] (``_gram``). Constraints: s(0) = 0, ds/dt(0) = v_now, d2s/dt2(0) = a_now, ds/dt(T) = v_goal,
d2s/dt2(T) = 0 (``terminal_accel_zero``; not in the paper, it makes the constant-v_goal continuation
after T continuous in acceleration), continuity of s, s', s'' at every inner knot, and the soft
bounds

    0 - sigma_i <= ds/dt <= v_limit + sigma_i,     a_min - rho_i <= d2s/dt2 <= a_max + rho_i

imposed on the Bernstein coefficients of s' (cubic: 4 per segment) and s'' (quadratic: 3 per
segment). A polynomial lies inside the hull of its Bernstein coefficients, so the bounds hold on the
*whole* continuous profile, not only at the knots and midpoints (point checks at knots and midpoints
let the profile overshoot between them by up to 0.25 m/s^2). Shared end coefficients are bounded
once; the first one is the initial state and gets no row.

The linear slack weights act as an exact penalty: they exceed the bounds' Lagrange multipliers of
the hard problem (measured below 15 per m/s or m/s^2 over random instances, against weights of
1e3 and 1e4), so whenever the hard problem is feasible the soft optimum *is* the hard optimum
(checked against an independent solver in the tests); when it is not (the ego already faster than
the limit, braking at standstill) the QP still returns the least violating profile, and
``bound_violation`` says by how much. Acceleration slack costs ten times speed slack: from above the
limit the profile brakes at a_min (not harder) and stays above the limit as briefly as that allows.

Fitting targets and time (our reading of "sample points from the Bezier with a temporal unit")
---------------------------------------------------------------------------------------------
The Bezier parameter u acts as normalised time. The goal (the Bezier's arc length l) is to be
reached at t_goal = 2 l / (v_now + v_goal), the time a linear speed change from v_now to v_goal
needs to cover l. The QP horizon is T = t_goal clipped to [t_min, t_max] = [1 s, 8 s] by default,
but first stretched to |v_goal - v_now| / (accel_usage * limit) when the speed change needs longer
(otherwise v(T) = v_goal would force the acceleration bound to be broken), and finally rounded up
to a multiple of ``t_quantum`` (0.1 s; see "Time handling"). The target at knot time t_k = kT/n is

    s_fit_k = arc length at Bezier parameter u = t_k / t_goal       (t_k <= t_goal)
            = l + v_goal (t_k - t_goal)                              (after the goal: onward at v_goal)

clipped to the band reachable from v_now with ``accel_usage`` of the acceleration limits. When
T = t_goal these are exactly the path's arc lengths at u = k/n. Why: the paper's control points
(handles of chord/3) make the parameterisation near-uniform (exactly uniform on a straight line),
so equal steps of u are an even progression through the manoeuvre, and the fit keeps the profile
from lingering or rushing while the boundary conditions set the speeds. Continuing at v_goal and
clipping to the reachable band keep the targets consistent with the boundary speeds and limits, so
the fit never fights the bounds (which would need an ever larger penalty to stay exact). After T
the output continues at constant v_goal until ``horizon_s``: every plan has the same length.

Time handling: fixed matrices
-----------------------------
In normalised time every constraint row is independent of D: the continuity rows are the same for
all D and the initial/terminal/bound rows only scale their right-hand sides (D*v_now, D^2*a_max, ...).
So A is built once and never changes. P depends on D (D^-3 acceleration, D^-5 jerk, D^-2 / D^-4 the
quadratic slack weights) but its sparsity does not: its values are a fixed combination of
precomputed component vectors on one pattern, pushed with ``update(Px=...)`` when D changed (OSQP
then refactors its KKT matrix, tens of microseconds; a new workspace costs about a millisecond).
T is rounded up to a multiple of ``t_quantum`` so that consecutive plans usually share D: in the
planning benchmark's closed loop, P then changes in about a quarter of the cycles instead of all.
Warm starting also works across different T because the normalised coefficients of consecutive
plans are similar (~25 ADMM iterations per replanning cycle, then polishing).

The exact path: the equality-constrained optimum
-------------------------------------------------
Most plans leave every soft bound inactive. Their optimum is then the optimum of the problem with
only the equalities (slacks at zero, the bounds dropped): one linear KKT system in the 5n
coefficients, whose matrix depends on D alone. ``solve`` factors that matrix once per D (D takes
few values: T is quantised) into a linear map from the request's vectors to the coefficients,
applies it, and accepts the answer when every Bernstein bound holds
with the slacks at zero; the answer then satisfies the full problem's KKT conditions (inactive
bounds have zero multipliers; each slack sits at its bound 0 with multiplier equal to its positive
linear weight) and is its optimum exactly, not to OSQP's tolerance.

A plan with an active bound is answered by an active-set solve of the same soft QP
(``active_set``): from that optimum, with every slack held at zero, the most violated inequality
(a Bernstein row at its bound with its segment's slack, or a slack's own ``>= 0``) is made an
equality and one whose multiplier turns negative is dropped, until all hold with every multiplier
>= 0, which are the QP's KKT conditions met exactly. Each step is one small solve: the equalities'
KKT inverse is kept per D, so a set of active rows costs a system of their number only (the Schur
complement). A row the start alone sets (above the limit at once) can only give through its slack,
which is then let go of zero; plans that start above the limit come out with the slack OSQP would
give them, exactly. It takes a median of 5-6 solves (decision inference on overtaking and the
roundabout; 90 % within 16-24); OSQP answers only a plan it does not settle within
``active_set_iterations``. ``SpeedProfile.solver`` says which one answered. ``solve_many`` does the
same for many plans from one state at once (decision inference plans every legal decision of a
tick): one batched product for all of them, whatever their D.

Solver outcome
--------------
The status is always checked. ``solved`` is accepted; ``solved inaccurate`` only if the solution
passes a sanity check (finite, initial state met within 1e-3). Anything else (maximum iterations,
time limit, "infeasible" from numerical trouble) gives the fallback: a jerk-limited ramp from
(v_now, a_now) toward min(v_goal, v_limit) within the acceleration limits, ignoring the fitting
targets. ``SpeedProfile.used_fallback`` and ``status`` say which one was used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.linalg as sla
import scipy.sparse as sp

_SOLVED = osqp.SolverStatus.OSQP_SOLVED
_SOLVED_INACCURATE = osqp.SolverStatus.OSQP_SOLVED_INACCURATE
_D1 = np.array([0.0, 1.0, 2.0, 3.0, 4.0])      # s'(1) row
_D2 = np.array([0.0, 0.0, 2.0, 6.0, 12.0])     # s''(1) row
_POWERS = np.arange(5.0)
# _DERIV[j, 5*d + k] = perm(k, d) if j == k - d: tau^j (row) -> the d-th derivative of tau^k (column)
_DERIV = np.zeros((5, 20))
for _d in range(4):
    for _k in range(_d, 5):
        _DERIV[_k - _d, 5 * _d + _k] = math.perm(_k, _d)


def _inv_powers(D: float) -> np.ndarray:
    """1, 1/D, 1/D^2, 1/D^3: normalised-time derivatives to physical ones."""
    return np.array([1.0, 1.0 / D, 1.0 / (D * D), 1.0 / (D * D * D)])


# Bernstein coefficients of s'(tau) (cubic) and s''(tau) (quadratic) as rows acting on c_0..c_4: the
# polynomial lies in the hull of its coefficients, so bounding them bounds the whole segment
_BERN_V = np.array([[0.0, 1.0, 0.0, 0.0, 0.0],
                    [0.0, 1.0, 2.0 / 3.0, 0.0, 0.0],
                    [0.0, 1.0, 4.0 / 3.0, 1.0, 0.0],
                    [0.0, 1.0, 2.0, 3.0, 4.0]])
_BERN_A = np.array([[0.0, 0.0, 2.0, 0.0, 0.0],
                    [0.0, 0.0, 2.0, 3.0, 0.0],
                    [0.0, 0.0, 2.0, 6.0, 12.0]])


@dataclass(frozen=True)
class SpeedQPConfig:
    n_segments: int = 10
    a_min: float = -4.0                   # m/s^2
    a_max: float = 2.0                    # m/s^2
    w_acc: float = 1.0
    w_jerk: float = 1.0
    w_fit: float = 1.0                    # per fitting point, 1/m^2
    # slack penalties per segment; the acceleration bounds (what the vehicle can do) weigh ten times
    # the speed bounds (a rule), so a start above the limit brakes at a_min rather than harder
    w_slack_lin: float = 1e3              # per m/s over a speed bound
    w_slack_quad: float = 10.0            # per (m/s)^2
    w_slack_acc_lin: float = 1e4          # per m/s^2 over an acceleration bound
    w_slack_acc_quad: float = 1e4         # per (m/s^2)^2
    terminal_accel_zero: bool = True
    t_min: float = 1.0                    # s, clip range of the QP horizon T
    t_max: float = 8.0
    t_quantum: float = 0.1                # s: T is rounded up to a multiple, so consecutive plans mostly
    # share D and with it P (OSQP then takes new vectors only, no refactorisation); 0 = exact T
    accel_usage: float = 0.7              # share of a_max / -a_min a speed change may plan with (see timing)
    horizon_s: float = 8.0                # s, length of the output profile (>= t_max)
    dt: float = 0.05                      # s, output sampling
    fallback_jerk: float = 2.0            # m/s^3
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    refine_eps: float = 1e-9              # tolerance of the follow-up solve when polishing fails; 0 = none
    max_iter: int = 4000
    check_termination: int = 5            # OSQP checks convergence every k iterations (warm solves take ~25)
    time_limit_s: float | None = None     # OSQP time limit per solve (s); None = none
    exact_path: bool = True               # answer from the equality-constrained KKT system when no bound is
    # active (the exact optimum, see the module's docstring); False: OSQP for every plan
    kkt_tolerance: float = 1e-9           # m/s or m/s^2 a bound may be exceeded by on that path (rounding)
    active_set: bool = True               # with exact_path: a plan with an active bound is answered by an
    # active-set solve of the same soft QP (its optimum exactly, slacks included); OSQP only where that
    # does not settle within active_set_iterations
    active_set_iterations: int = 30       # rows it may add or drop before handing the plan to OSQP

    def __post_init__(self) -> None:
        if self.n_segments < 1:
            raise ValueError("n_segments must be >= 1")
        if not self.a_min < 0.0 < self.a_max:
            raise ValueError(f"need a_min < 0 < a_max, got {self.a_min}, {self.a_max}")
        if not 0.0 < self.t_min <= self.t_max <= self.horizon_s:
            raise ValueError("need 0 < t_min <= t_max <= horizon_s")
        if self.dt <= 0.0 or self.fallback_jerk <= 0.0:
            raise ValueError("dt and fallback_jerk must be > 0")
        if self.t_quantum < 0.0:
            raise ValueError(f"t_quantum must be >= 0, got {self.t_quantum}")
        if not 0.0 < self.accel_usage <= 1.0:
            raise ValueError(f"accel_usage must be in (0, 1], got {self.accel_usage}")


@dataclass(frozen=True)
class SpeedProfile:
    """s(t) sampled every ``dt`` over the whole horizon; ``T`` is the QP (polynomial) horizon,
    ``t_goal`` when the fitting targets reach the goal."""

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    jerk: np.ndarray
    T: float
    t_goal: float
    status: str
    used_fallback: bool
    coefficients: np.ndarray | None    # (n, 5) paper's a..e per segment (local t); None for the fallback
    iterations: int = 0
    bound_violation: float = 0.0       # largest relaxation of a soft bound (m/s or m/s^2); 0 if all hold
    solver: str = "osqp"               # "kkt": the exact equality-constrained optimum (no bound active),
    # "active-set": the exact optimum with the active bounds as equalities, "osqp": OSQP with the soft
    # bounds, "fallback": the ramp


def _gram(order: int) -> np.ndarray:
    """int_0^1 (d^order tau^j)(d^order tau^k) dtau for j, k = 0..4."""
    g = np.zeros((5, 5))
    for j in range(order, 5):
        for k in range(order, 5):
            fj = math.perm(j, order)
            fk = math.perm(k, order)
            g[j, k] = fj * fk / (j + k - 2 * order + 1)
    return g


def timing(goal_length: float, v_now: float, v_goal: float, cfg: SpeedQPConfig) -> tuple[float, float]:
    """(t_goal, T): when the fitting targets reach the goal, and the QP horizon.

    t_goal = 2 l / (v_now + v_goal), the time a linear speed change from v_now to v_goal needs to
    cover l (infinite when both are 0). T = t_goal clipped to [t_min, t_max], stretched first (up to
    t_max) to |v_goal - v_now| / (accel_usage * limit) when the speed change needs longer, so that
    v(T) = v_goal stays reachable within the bounds, and rounded up to a multiple of ``t_quantum``
    (at most t_max; see the config). t_goal itself is not clipped: the targets then
    stay consistent with the boundary speeds (see ``fit_targets``).
    """
    vsum = v_now + v_goal
    t_goal = math.inf if vsum <= 1e-9 else 2.0 * goal_length / vsum
    dv = v_goal - v_now
    a_lim = cfg.a_max if dv > 0.0 else -cfg.a_min
    t_dyn = abs(dv) / (cfg.accel_usage * a_lim)
    T = max(t_goal, t_dyn, cfg.t_min)
    if cfg.t_quantum > 0.0 and T < cfg.t_max:
        T = cfg.t_quantum * math.ceil(T / cfg.t_quantum - 1e-9)
    return float(t_goal), float(min(T, cfg.t_max))


def fit_targets(t: np.ndarray, t_goal: float, ref_u: np.ndarray, ref_s: np.ndarray, v_now: float,
                v_goal: float, v_limit: float, cfg: SpeedQPConfig) -> np.ndarray:
    """Reference distance at times t: the path's arc length at Bezier parameter t / t_goal up to the
    goal, then onward at v_goal; clipped to the band reachable from v_now with ``accel_usage`` of the
    acceleration limits (speeding up to at most max(v_limit, v_now), braking down to standstill).

    The clip keeps the fit from pulling against the bounds when the request is out of reach (a
    short goal with a large speed change): the bounds' multipliers then stay well below the slack
    penalty, so the soft bounds remain exact.
    """
    u = t / t_goal
    onward = ref_s[-1] + v_goal * np.maximum(t - t_goal, 0.0)   # (t_goal may be infinite)
    s = np.where(u <= 1.0, np.interp(np.minimum(u, 1.0), ref_u, ref_s), onward)
    acc, brake = cfg.accel_usage * cfg.a_max, -cfg.accel_usage * cfg.a_min
    v_top = max(v_limit, v_now)
    t_up = np.minimum(t, (v_top - v_now) / acc)
    s_hi = v_now * t_up + 0.5 * acc * t_up * t_up + v_top * (t - t_up)
    t_dn = np.minimum(t, v_now / brake)
    s_lo = v_now * t_dn - 0.5 * brake * t_dn * t_dn
    return np.minimum(np.maximum(s, s_lo), s_hi)


def _check_state(v_now: float, a_now: float) -> None:
    for name, val in (("v_now", v_now), ("a_now", a_now)):
        if not math.isfinite(val):
            raise ValueError(f"{name} is not finite: {val}")
    if v_now < 0.0:
        raise ValueError(f"need v_now >= 0, got {v_now}")


class SpeedQP:
    """Holds the OSQP workspace; one instance per planner (it carries the warm start)."""

    def __init__(self, cfg: SpeedQPConfig = SpeedQPConfig()) -> None:
        self.cfg = cfg
        n = self.n = cfg.n_segments
        # bound rows: Bernstein coefficients of s' (cubic: b0, b1, b2 per segment + the last b3) and
        # of s'' (quadratic: b0, b1 per segment + the last b2); the segment-end coefficient equals the
        # next segment's b0 by continuity, so it is bounded only once; the very first b0 is the initial
        # state (fixed by the equalities), so it gets no row: a start outside the bounds is not a
        # violation the QP could reduce
        self.v_rows = np.concatenate([np.tile(_BERN_V[:3], (n, 1, 1)).reshape(-1, 5), _BERN_V[3:]])[1:]
        self.a_rows = np.concatenate([np.tile(_BERN_A[:2], (n, 1, 1)).reshape(-1, 5), _BERN_A[2:]])[1:]
        self.v_seg = np.concatenate([np.repeat(np.arange(n), 3), [n - 1]])[1:]
        self.a_seg = np.concatenate([np.repeat(np.arange(n), 2), [n - 1]])[1:]
        mv, ma = len(self.v_seg), len(self.a_seg)
        nc = 5 * n
        # one speed and one acceleration slack per segment, shared by that segment's rows
        self.n_var = nvar = nc + 2 * n
        iv, ia = nc, nc + n       # first speed / acceleration slack
        self._iv, self._ia = iv, ia

        # ---- A (fixed) ------------------------------------------------------------------------
        rows, cols, vals = [], [], []

        def add(row, col0, coef):
            for j, a in enumerate(coef):
                if a != 0.0:
                    rows.append(row), cols.append(col0 + j), vals.append(float(a))

        add(0, 0, [1.0])      # s(0)
        add(1, 1, [1.0])      # s'(0) = D v_now
        add(2, 2, [2.0])      # s''(0) = D^2 a_now
        r = 3
        for i in range(n - 1):
            for d_row, k in ((np.ones(5), 0), (_D1, 1), (_D2, 2)):
                add(r, 5 * i, d_row)
                add(r, 5 * (i + 1) + k, [-math.factorial(k)])
                r += 1
        self._row_vgoal = r
        add(r, 5 * (n - 1), _D1); r += 1
        if cfg.terminal_accel_zero:
            add(r, 5 * (n - 1), _D2); r += 1
        self.n_eq = r
        self._rows_v = r
        for p in range(mv):
            i = self.v_seg[p]
            add(r, 5 * i, self.v_rows[p]); add(r, iv + i, [1.0]); r += 1     # v + sigma >= 0
            add(r, 5 * i, self.v_rows[p]); add(r, iv + i, [-1.0]); r += 1    # v - sigma <= v_lim
        self._rows_a = r
        for p in range(ma):
            i = self.a_seg[p]
            add(r, 5 * i, self.a_rows[p]); add(r, ia + i, [1.0]); r += 1     # a + rho >= a_min
            add(r, 5 * i, self.a_rows[p]); add(r, ia + i, [-1.0]); r += 1    # a - rho <= a_max
        self._rows_slack = r
        for p in range(2 * n):
            add(r, iv + p, [1.0]); r += 1                                    # slacks >= 0
        self.n_con = r
        self._A = sp.csc_matrix((vals, (rows, cols)), shape=(r, nvar))
        # the exact path's pieces: equality rows and Bernstein bound rows on the coefficients alone
        dense = self._A.toarray()
        self._A_eq = dense[:self.n_eq, :nc]
        self._B_v = dense[self._rows_v:self._rows_a:2, :nc]
        self._B_a = dense[self._rows_a:self._rows_slack:2, :nc]
        self._kkt: dict[float, np.ndarray] = {}  # D -> the equality-constrained optimum's linear map
        self._act: dict[float, tuple] = {}       # D -> the active-set solve's matrices
        self._bound_slack = np.concatenate([self.v_seg, n + self.a_seg])   # each bound row's slack (speeds, then accelerations)
        self._basis: dict[tuple, tuple] = {}     # (D, T) -> the output grid's polynomial bases

        # ---- P components on one fixed upper-triangular pattern -------------------------------
        comp = np.zeros((5, nvar, nvar))   # acc, jerk, fit, speed-slack, acc-slack (dense: tiny)
        h2, h3 = 2.0 * _gram(2), 2.0 * _gram(3)
        for i in range(n):
            b = slice(5 * i, 5 * i + 5)
            comp[0, b, b] = cfg.w_acc * h2
            comp[1, b, b] = cfg.w_jerk * h3
        self._fit_rows = np.zeros((n, nvar))     # s(kD) for k = 1..n as rows of x
        for k in range(1, n):
            self._fit_rows[k - 1, 5 * k] = 1.0
        self._fit_rows[n - 1, 5 * (n - 1):5 * n] = 1.0
        comp[2] = 2.0 * cfg.w_fit * self._fit_rows.T @ self._fit_rows
        comp[3, range(iv, ia), range(iv, ia)] = 2.0 * cfg.w_slack_quad
        comp[4, range(ia, nvar), range(ia, nvar)] = 2.0 * cfg.w_slack_acc_quad
        self._Pc_comp = comp[:3, :nc, :nc].copy()   # acc, jerk, fit on the coefficients (slacks are 0 there)
        pat = np.triu(np.abs(comp).sum(axis=0)) > 0.0
        pr, pc = np.nonzero(pat)
        order = np.lexsort((pr, pc))             # CSC order: by column, then row
        pr, pc = pr[order], pc[order]
        self._P_comp = comp[:, pr, pc]           # (5, nnz) values in CSC order
        self._P_rows, self._P_cols = pr, pc
        self._D = None

        # ---- vectors; the parts that do not depend on the call are set here -------------------
        self._l = np.full(r, -np.inf)
        self._u = np.full(r, np.inf)
        self._l[:self.n_eq] = self._u[:self.n_eq] = 0.0
        self._l[self._rows_v:self._rows_a:2] = 0.0
        self._l[self._rows_slack:] = 0.0
        self._q = np.zeros(nvar)
        self._t = np.arange(0.0, cfg.horizon_s + 0.5 * cfg.dt, cfg.dt)
        self._k = np.arange(1.0, n + 1)            # knots of the fitting points, in units of D
        self._solver: osqp.OSQP | None = None
        self._settings = dict(verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, polishing=True,
                              warm_starting=True, max_iter=cfg.max_iter, adaptive_rho=True,
                              check_termination=cfg.check_termination)
        if cfg.time_limit_s is not None:
            self._settings["time_limit"] = cfg.time_limit_s

    # ---- per-call data ------------------------------------------------------------------------
    def _p_values(self, D: float) -> np.ndarray:
        scale = np.array([D ** -3, D ** -5, 1.0, D ** -2, D ** -4])
        return scale @ self._P_comp

    def _vectors(self, D, v_now, a_now, v_goal, v_limit, s_fit):
        cfg = self.cfg
        l, u, q = self._l, self._u, self._q
        l[1] = u[1] = D * v_now
        l[2] = u[2] = D * D * a_now
        l[self._row_vgoal] = u[self._row_vgoal] = D * v_goal
        u[self._rows_v + 1:self._rows_a:2] = D * v_limit
        l[self._rows_a:self._rows_slack:2] = D * D * cfg.a_min
        u[self._rows_a + 1:self._rows_slack:2] = D * D * cfg.a_max
        q[:] = (-2.0 * cfg.w_fit) * (s_fit @ self._fit_rows)
        q[self._iv:self._ia] = cfg.w_slack_lin / D
        q[self._ia:] = cfg.w_slack_acc_lin / (D * D)
        return q, l, u

    def setup(self, D: float) -> None:
        """(Re)build the OSQP workspace — the cold path; normal calls only update vectors."""
        P = sp.csc_matrix((self._p_values(D), (self._P_rows, self._P_cols)), shape=(self.n_var, self.n_var))
        self._solver = osqp.OSQP()
        self._solver.setup(P, self._q, self._A, self._l, self._u, **self._settings)
        self._D = D

    def reset(self) -> None:
        """Drop the workspace (and with it the warm start)."""
        self._solver, self._D = None, None

    # ---- the solve ----------------------------------------------------------------------------
    def solve(self, v_now: float, a_now: float, v_goal: float, v_limit: float, ref_s, ref_u=None) -> SpeedProfile:
        """Profile from the current state (v_now >= 0, a_now signed) to v_goal under v_limit.

        ``ref_s`` are path arc lengths at Bezier parameters ``ref_u`` (default: evenly spaced on
        [0, 1]; at least 2 values, increasing), ``ref_s[-1]`` being the goal distance along the path.
        """
        return self.solve_many(v_now, a_now, [(v_goal, v_limit, ref_s, ref_u)])[0]

    def solve_many(self, v_now: float, a_now: float, requests) -> list[SpeedProfile]:
        """Profiles from one state for many (v_goal, v_limit, ref_s, ref_u) requests, as ``solve``
        would give them one by one: the exact path for all requests at once, OSQP (in request order,
        carrying its warm start) for those with an active bound."""
        _check_state(v_now, a_now)
        cfg = self.cfg
        prepared = [self._prepare(v_now, *req) for req in requests]
        out: list[SpeedProfile | None] = [None] * len(prepared)
        if cfg.exact_path and prepared:
            C, ok = self._exact(v_now, a_now, prepared)
            groups: dict[tuple[float, float], list[int]] = {}
            for j in np.flatnonzero(ok):
                groups.setdefault(prepared[j][:2], []).append(j)
            for (D, T), idx in groups.items():
                for j, prof in zip(idx, self._sample_many(C[idx], D, T, [prepared[j][2] for j in idx],
                                                          [prepared[j][3] for j in idx])):
                    out[j] = prof
            if cfg.active_set:
                for j in np.flatnonzero(~ok):
                    D, T, t_goal, v_goal, v_limit, _ = prepared[j]
                    found = self._active_set(D, v_limit, C[j].ravel())
                    if found is not None:
                        c, slack, steps = found
                        out[j] = self._sample_many(c.reshape(1, self.n, 5), D, T, [t_goal], [v_goal], "solved",
                                                   steps, slack, "active-set")[0]
        for j, prof in enumerate(out):
            if prof is None:
                out[j] = self._solve_osqp(v_now, a_now, *prepared[j])
        return out

    def _prepare(self, v_now: float, v_goal: float, v_limit: float, ref_s, ref_u=None) -> tuple:
        """Check one request; (D, T, t_goal, v_goal, v_limit, s_fit)."""
        cfg = self.cfg
        for name, val in (("v_goal", v_goal), ("v_limit", v_limit)):
            if not math.isfinite(val):
                raise ValueError(f"{name} is not finite: {val}")
        if v_goal < 0.0 or v_limit <= 0.0:
            raise ValueError(f"need v_goal >= 0 and v_limit > 0, got {v_goal}, {v_limit}")
        ref_s = np.asarray(ref_s, dtype=float)
        ref_u = np.linspace(0.0, 1.0, ref_s.size) if ref_u is None else np.asarray(ref_u, dtype=float)
        if ref_s.ndim != 1 or ref_s.size < 2 or ref_u.shape != ref_s.shape:
            raise ValueError(f"ref_s must be 1-D with >= 2 values matching ref_u, got {ref_s.shape}, {ref_u.shape}")
        if not (np.all(np.isfinite(ref_s)) and ref_s[-1] > 0.0 and ref_u[0] == 0.0 and ref_u[-1] == 1.0):
            raise ValueError("ref_s must be finite with a positive goal distance, ref_u must run from 0 to 1")
        t_goal, T = timing(float(ref_s[-1]), v_now, v_goal, cfg)
        D = T / self.n
        s_fit = fit_targets(self._k * D, t_goal, ref_u, ref_s, v_now, v_goal, v_limit, cfg)
        return D, T, t_goal, v_goal, v_limit, s_fit

    def _solution_map(self, D: float) -> np.ndarray:
        """The matrix that maps (s_fit, D v_now, D^2 a_now, D v_goal) to the optimal normalised
        coefficients of the equality-constrained problem (its first 5n rows) and to the Bernstein
        bound rows in physical units, m/s and m/s^2 (the rest). The KKT matrix depends on D alone, so
        it is factored once per D (D takes few values) and kept."""
        M = self._kkt.get(D)
        if M is None:
            if len(self._kkt) >= 256:          # exact horizons (t_quantum = 0) would grow it without end
                self._kkt.clear()
            nc, ne, n = 5 * self.n, self.n_eq, self.n
            kkt = self._kkt_matrix(D)
            rhs = np.zeros((nc + ne, n + 3))       # the right-hand side's only non-zero parts, one column each
            rhs[:nc, :n] = (2.0 * self.cfg.w_fit) * self._fit_rows[:, :nc].T
            rhs[nc + 1, n] = rhs[nc + 2, n + 1] = rhs[nc + self._row_vgoal, n + 2] = 1.0
            X = sla.lu_solve(sla.lu_factor(kkt), rhs)[:nc]
            M = self._kkt[D] = np.vstack([X, (self._B_v / D) @ X, (self._B_a / (D * D)) @ X])
        return M

    def _kkt_matrix(self, D: float) -> np.ndarray:
        """The equality-constrained problem's KKT matrix on the coefficients (it depends on D alone)."""
        nc, ne = 5 * self.n, self.n_eq
        kkt = np.zeros((nc + ne, nc + ne))
        kkt[:nc, :nc] = np.tensordot([D ** -3, D ** -5, 1.0], self._Pc_comp, axes=1)
        kkt[:nc, nc:] = self._A_eq.T
        kkt[nc:, :nc] = self._A_eq
        return kkt

    def _active_map(self, D: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The soft QP's inequalities as rows ``A x <= b`` over x = (coefficients, speed slacks,
        acceleration slacks), in OSQP's normalised units: each Bernstein row's upper and lower bound
        with its segment's slack, then the slacks' own ``>= 0``. Returns A, Q A' and A Q A' (Q: the
        inverse of the Hessian on the equalities' null space, the KKT inverse's x block; the slacks
        are in no equality and no cross term, so their block is diagonal), the slacks' unconstrained
        optimum -q/p and the D-scaling of b. Per D, kept."""
        act = self._act.get(D)
        if act is None:
            if len(self._act) >= 256:
                self._act.clear()
            cfg, n, nc, ne = self.cfg, self.n, 5 * self.n, self.n_eq
            Q = sla.lu_solve(sla.lu_factor(self._kkt_matrix(D)), np.eye(nc + ne)[:, :nc])[:nc]
            p_slack = np.concatenate([np.full(n, 2.0 * cfg.w_slack_quad / D ** 2),
                                      np.full(n, 2.0 * cfg.w_slack_acc_quad / D ** 4)])
            q_slack = np.concatenate([np.full(n, cfg.w_slack_lin / D), np.full(n, cfg.w_slack_acc_lin / D ** 2)])
            mv, ma = len(self._B_v), len(self._B_a)
            nx = nc + 2 * n
            A = np.zeros((2 * (mv + ma) + 2 * n, nx))
            B, seg = np.vstack([self._B_v, self._B_a]), self._bound_slack
            rows = np.arange(mv + ma)
            A[2 * rows, :nc], A[2 * rows, nc + seg] = B, -1.0             # upper: g c - slack <= hi
            A[2 * rows + 1, :nc], A[2 * rows + 1, nc + seg] = -B, -1.0    # lower: -g c - slack <= -lo
            A[2 * (mv + ma) + np.arange(2 * n), nc + np.arange(2 * n)] = -1.0   # -slack <= 0
            Qx = np.zeros((nx, nx))
            Qx[:nc, :nc] = Q
            Qx[nc:, nc:] = np.diag(1.0 / p_slack)
            QA = Qx @ A.T
            scale = np.concatenate([np.repeat(np.concatenate([np.full(mv, D), np.full(ma, D * D)]), 2),
                                    np.zeros(2 * n)])
            act = self._act[D] = (A, QA, A @ QA, -q_slack / p_slack, scale)
        return act

    def _active_set(self, D: float, v_limit: float, c0: np.ndarray) -> tuple[np.ndarray, float, int] | None:
        """The soft QP's optimum by an active-set solve from the equality-constrained optimum ``c0``
        (flat normalised coefficients): starting with every slack held at zero (the hard problem),
        the most violated inequality is added as an equality and one whose multiplier turns
        negative is dropped (a slack let go where its bounds pull harder than its linear weight),
        until every inequality holds within ``kkt_tolerance`` with every multiplier >= 0: the KKT
        conditions of the QP OSQP solves, met exactly. Returns the coefficients, the largest slack
        (m/s or m/s^2) and the solves it took, or None (then OSQP answers)."""
        cfg, n, nc = self.cfg, self.n, 5 * self.n
        A, QA, S, slack0, scale = self._active_map(D)
        mv, ma = len(self._B_v), len(self._B_a)
        lo = np.concatenate([np.zeros(mv), np.full(ma, cfg.a_min)])
        hi = np.concatenate([np.full(mv, v_limit), np.full(ma, cfg.a_max)])
        b = np.zeros(len(A))                            # the rows' bounds, then scaled to OSQP's units
        b[0:2 * (mv + ma):2], b[1:2 * (mv + ma):2] = hi, -lo
        b *= np.where(scale > 0.0, scale, 1.0)
        x0 = np.concatenate([c0, slack0])
        ax0 = A @ x0 - b
        n_rows = 2 * (mv + ma)
        seg = self._bound_slack.repeat(2)               # each inequality row's slack
        held = list(range(n_rows, len(A)))              # every slack at zero to begin with
        x, steps = x0, 0
        while steps <= cfg.active_set_iterations:
            while held:                                 # the multipliers of the rows held, dropping negative ones
                steps += 1
                try:
                    lam = np.linalg.solve(S[np.ix_(held, held)], ax0[held])
                except np.linalg.LinAlgError:
                    # the row just added moves nothing the rows held leave free (a bound the start alone
                    # sets): only its slack can give, so that slack is let go of its zero
                    last = held[-1]
                    if last >= n_rows or n_rows + seg[last] not in held:
                        return None
                    held.remove(n_rows + seg[last])
                    continue
                k = int(np.argmin(lam))
                if lam[k] >= 0.0:
                    break
                del held[k]
            x = x0 - QA[:, held] @ lam if held else x0
            viol = A @ x - b
            viol[held] = -np.inf
            r = int(np.argmax(viol))
            if np.isnan(viol[r]):
                return None
            if viol[r] <= cfg.kkt_tolerance * (scale[r] if scale[r] > 0.0 else D):
                c = x[:nc]
                if not np.all(np.isfinite(c)):
                    return None
                slack = max(float(x[nc:nc + n].max()) / D, float(x[nc + n:].max()) / (D * D), 0.0)
                return c, slack, steps
            held.append(r)
        return None

    def _exact(self, v_now: float, a_now: float, prepared: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
        """The equality-constrained optima of prepared requests, as (m, n, 5) normalised coefficients,
        and whether each keeps every bound with the slacks at zero (then it is the QP's optimum)."""
        cfg, n, nc, mv = self.cfg, self.n, 5 * self.n, len(self._B_v)
        m = len(prepared)
        z = np.empty((m, n + 3))
        D = np.empty(m)
        v_limit = np.empty(m)
        for j, p in enumerate(prepared):
            D[j], v_limit[j] = p[0], p[4]
            z[j, :n], z[j, n + 2] = p[5], p[0] * p[3]
        z[:, n] = D * v_now
        z[:, n + 1] = D * D * a_now
        Y = np.einsum("mij,mj->mi", np.stack([self._solution_map(d) for d in D.tolist()]), z)
        speed, accel = Y[:, nc:nc + mv], Y[:, nc + mv:]
        excess = np.maximum.reduce([(-speed).max(axis=1), (speed - v_limit[:, None]).max(axis=1),
                                    (cfg.a_min - accel).max(axis=1), (accel - cfg.a_max).max(axis=1)])
        ok = excess <= cfg.kkt_tolerance       # (NaN compares False: never accepted)
        return Y[:, :nc].reshape(m, n, 5), ok

    def _solve_osqp(self, v_now, a_now, D, T, t_goal, v_goal, v_limit, s_fit) -> SpeedProfile:
        cfg = self.cfg
        q, l, u = self._vectors(D, v_now, a_now, v_goal, v_limit, s_fit)
        if self._solver is None:
            self.setup(D)
        elif D != self._D:
            self._solver.update(q=q, l=l, u=u, Px=self._p_values(D))
            self._D = D
        else:
            self._solver.update(q=q, l=l, u=u)
        res = self._solver.solve(raise_error=False)
        iters = res.info.iter
        if res.info.status_val == _SOLVED and res.info.status_polish < 0 and cfg.refine_eps > 0.0:
            # polishing failed: the ADMM iterate is only eps-accurate (~1e-4 m off the optimum);
            # continue from it to a tighter tolerance (under 1 % of solves), keeping it if that fails
            self._solver.update_settings(eps_abs=cfg.refine_eps, eps_rel=cfg.refine_eps)
            refined = self._solver.solve(raise_error=False)
            self._solver.update_settings(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel)
            iters += refined.info.iter
            if refined.info.status_val == _SOLVED:
                res = refined
        status = res.info.status_val
        x = res.x
        if status == _SOLVED or (status == _SOLVED_INACCURATE and self._sane(x, D, v_now, a_now)):
            viol = max(float(x[self._iv:self._ia].max()) / D, float(x[self._ia:].max()) / (D * D), 0.0)
            return self._sample_many(x[None, :5 * self.n].reshape(1, self.n, 5), D, T, [t_goal], [v_goal],
                                     res.info.status, iters, viol, "osqp")[0]
        # a failed solve leaves an iterate that would poison the next warm start: start it from zero
        self._solver.warm_start(x=np.zeros(self.n_var), y=np.zeros(self.n_con))
        return self._fallback(v_now, a_now, v_goal, v_limit, T, t_goal, f"fallback ({res.info.status})")

    def _sane(self, x, D, v_now, a_now) -> bool:
        return bool(np.all(np.isfinite(x)) and abs(x[0]) < 1e-3 and abs(x[1] / D - v_now) < 1e-3
                    and abs(2.0 * x[2] / D ** 2 - a_now) < 1e-3)

    def _grid(self, D: float, T: float) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """The output grid's samples before T, their segments, the derivative bases there and the
        normalised-to-physical scale; the same for every plan of equal D and T (kept)."""
        key = (D, T)
        grid = self._basis.get(key)
        if grid is None:
            if len(self._basis) >= 256:
                self._basis.clear()
            t = self._t
            k = int(np.searchsorted(t, T))                 # samples with t < T
            ti = t[:k] * (1.0 / D)
            i = np.minimum(ti.astype(np.intp), self.n - 1)
            tau = ti - i
            basis = ((tau[:, None] ** _POWERS) @ _DERIV).reshape(k, 4, 5)  # derivative bases of the monomials
            grid = self._basis[key] = (k, i, basis, _inv_powers(D)[:, None])
        return grid

    def _sample_many(self, Cs, D, T, t_goals, v_goals, status="solved", iters=0, viol=0.0,
                     solver="kkt") -> list[SpeedProfile]:
        """s, v, a, jerk on the output grid for (m, n, 5) coefficient sets sharing D and T, in one
        evaluation: the polynomials up to T, constant v_goal after it."""
        t = self._t
        k, i, basis, scale = self._grid(D, T)
        v_goal = np.asarray(v_goals, dtype=float)[:, None]
        out = np.empty((len(Cs), 4, t.size))
        out[:, :, :k] = np.einsum("mdk,bmk->bdm", basis, Cs[:, i]) * scale
        out[:, 0, k:] = Cs[:, -1].sum(axis=1)[:, None] + v_goal * (t[k:] - T)
        out[:, 1, k:] = v_goal
        out[:, 2:, k:] = 0.0
        phys = D ** -np.arange(5.0)
        return [SpeedProfile(t.copy(), o[0], o[1], o[2], o[3], T, tg, status, False, c * phys, int(iters), viol, solver)
                for o, c, tg in zip(out, Cs, t_goals)]

    def _fallback(self, v_now, a_now, v_goal, v_limit, T, t_goal, status) -> SpeedProfile:
        """Jerk-limited ramp toward min(v_goal, v_limit); speeds outside [0, v_limit] and accelerations
        outside [a_min, a_max] are brought back as fast as the jerk limit allows."""
        cfg = self.cfg
        t = self._t
        dt, jmax = cfg.dt, cfg.fallback_jerk
        target = min(max(v_goal, 0.0), v_limit)
        v, a = max(v_now, 0.0), a_now
        ss, vs, as_ = np.empty(t.size), np.empty(t.size), np.empty(t.size)
        s = 0.0
        for k in range(t.size):
            ss[k], vs[k], as_[k] = s, v, a
            err = target - v
            # acceleration that would still stop at the target under the jerk limit
            a_des = math.copysign(math.sqrt(2.0 * jmax * abs(err)), err)
            a_des = min(max(a_des, cfg.a_min), cfg.a_max)
            a_new = a + min(max(a_des - a, -jmax * dt), jmax * dt)
            v_new = v + 0.5 * (a + a_new) * dt
            if v_new < 0.0:
                v_new, a_new = 0.0, 0.0
            s += 0.5 * (v + v_new) * dt
            v, a = v_new, a_new
        jerk = np.gradient(as_, dt)
        viol = max(float(np.max(vs - v_limit)), float(np.max(as_ - cfg.a_max)), float(np.max(cfg.a_min - as_)), 0.0)
        return SpeedProfile(t.copy(), ss, vs, as_, jerk, T, t_goal, status, True, None, 0, viol, "fallback")
