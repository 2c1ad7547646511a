"""The planner: QP optimum against an independent solution, bounds, fallbacks, path geometry, planning on a map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from moddec.common.planning import LaneLine, Planner, PlannerConfig, SpeedQP, SpeedQPConfig, bezier_path
from moddec.common.planning.path import frenet_bezier_path
from moddec.common.road.geometry import wrap_angle
from moddec.common.road.maps import build_map
from moddec.common.road.route import Route


# ---- an independent formulation of the same QP ------------------------------------------------
# physical coefficients p_i = (a, b, c, d, e), s_i(t) = a + b t + ... + e t^4 on t in [0, D]; the
# cost integrals by Gauss-Legendre quadrature (exact for these degrees), the bounds on the Bernstein
# coefficients of s' and s'' derived from the monomial coefficients by the textbook formula.

def _basis(t: float, order: int) -> np.ndarray:
    """Row r with r @ p = d^order s / dt^order at local time t."""
    return np.array([math.perm(k, order) * t ** (k - order) if k >= order else 0.0 for k in range(5)])


def _bernstein_rows(D: float, order: int) -> np.ndarray:
    """Rows mapping p to the Bernstein coefficients (on [0, D]) of the order-th derivative."""
    deg = 4 - order
    # monomial coefficients in normalised time tau = t/D: m_j = perm(j+order, order) p_{j+order} D^(j+order) / D^order
    mono = np.zeros((deg + 1, 5))
    for j in range(deg + 1):
        k = j + order
        mono[j, k] = math.perm(k, order) * D ** k / D ** order
    rows = np.zeros((deg + 1, 5))
    for i in range(deg + 1):
        for j in range(i + 1):
            rows[i] += math.comb(i, j) / math.comb(deg, j) * mono[j]
    return rows


def reference_timing(cfg: SpeedQPConfig, v0, vg, length):
    """The documented rule: goal time 2 l / (v0 + vg); the horizon that time, stretched to
    |dv| / (accel_usage * limit) when the speed change needs longer, clipped to [t_min, t_max] after
    rounding up to a multiple of t_quantum."""
    t_goal = math.inf if v0 + vg == 0 else 2 * length / (v0 + vg)
    limit = cfg.a_max if vg > v0 else -cfg.a_min
    T = max(t_goal, abs(vg - v0) / (cfg.accel_usage * limit), cfg.t_min)
    if cfg.t_quantum and T < cfg.t_max:
        T = cfg.t_quantum * math.ceil(round(T / cfg.t_quantum, 9))
    return t_goal, float(min(T, cfg.t_max))


def reference_problem(cfg: SpeedQPConfig, v0, a0, vg, vlim, s_ref):
    """s_ref: path arc lengths at Bezier parameters k/n."""
    n = cfg.n_segments
    t_goal, T = reference_timing(cfg, v0, vg, s_ref[-1])
    D = T / n
    targets = []
    acc, brake = cfg.accel_usage * cfg.a_max, -cfg.accel_usage * cfg.a_min
    for k in range(1, n + 1):
        t = k * D
        u = t / t_goal
        target = np.interp(u, np.linspace(0, 1, len(s_ref)), s_ref) if u <= 1 else s_ref[-1] + vg * (t - t_goal)
        # the reachable band: full-throttle (at accel_usage) up to max(vlim, v0), full braking to a stop
        t_up = min(t, (max(vlim, v0) - v0) / acc)
        hi = v0 * t_up + acc * t_up ** 2 / 2 + max(vlim, v0) * (t - t_up)
        t_dn = min(t, v0 / brake)
        lo = v0 * t_dn - brake * t_dn ** 2 / 2
        targets.append(min(max(target, lo), hi))
    N = 5 * n
    xg, wg = np.polynomial.legendre.leggauss(4)
    tq, wq = 0.5 * D * (xg + 1.0), 0.5 * D * wg
    H = np.zeros((5, 5))
    for t, w in zip(tq, wq):
        g2, g3 = _basis(t, 2), _basis(t, 3)
        H += w * (cfg.w_acc * np.outer(g2, g2) + cfg.w_jerk * np.outer(g3, g3))
    Q = np.kron(np.eye(n), H)
    F = np.zeros((n, N))
    for k in range(1, n + 1):   # s(kD) = end of segment k-1
        F[k - 1, 5 * (k - 1):5 * k] = _basis(D, 0)
    Q = Q + cfg.w_fit * F.T @ F
    c = -2.0 * cfg.w_fit * F.T @ np.array(targets)
    E, e = [], []

    def eq(row, rhs):
        E.append(row), e.append(rhs)

    for order, val in ((0, 0.0), (1, v0), (2, a0)):
        r = np.zeros(N); r[:5] = _basis(0.0, order); eq(r, val)
    for i in range(n - 1):
        for order in range(3):
            r = np.zeros(N)
            r[5 * i:5 * i + 5] = _basis(D, order)
            r[5 * i + 5:5 * i + 10] = -_basis(0.0, order)
            eq(r, 0.0)
    r = np.zeros(N); r[-5:] = _basis(D, 1); eq(r, vg)
    if cfg.terminal_accel_zero:
        r = np.zeros(N); r[-5:] = _basis(D, 2); eq(r, 0.0)
    G, lo, hi = [], [], []
    for order, (bl, bu) in ((1, (0.0, vlim)), (2, (cfg.a_min, cfg.a_max))):
        rows = _bernstein_rows(D, order)
        for i in range(n):
            for row in rows:
                g = np.zeros(N); g[5 * i:5 * i + 5] = row
                G.append(g), lo.append(bl), hi.append(bu)
    return dict(Q=2.0 * Q, c=c, E=np.array(E), e=np.array(e), G=np.array(G), lo=np.array(lo),
                hi=np.array(hi), D=D, T=T)


def solve_equality_kkt(prob) -> np.ndarray:
    """min 1/2 x'Qx + c'x s.t. Ex = e, by one dense KKT solve."""
    Q, E = prob["Q"], prob["E"]
    K = np.block([[Q, E.T], [E, np.zeros((len(E), len(E)))]])
    rhs = np.concatenate([-prob["c"], prob["e"]])
    return np.linalg.solve(K, rhs)[:Q.shape[0]]


def solve_reference(prob) -> tuple[np.ndarray, bool]:
    """The hard-constrained QP: SLSQP (in variables scaled to metres for conditioning), then made
    exact on SLSQP's active set by one KKT solve with the active bounds as equalities. Returns the
    solution and whether it is certified optimal (feasible, multipliers of the right sign)."""
    x0 = solve_equality_kkt(prob)
    S = np.tile(prob["D"] ** -np.arange(5.0), len(x0) // 5)
    Q = prob["Q"] * np.outer(S, S)
    c, E, G = prob["c"] * S, prob["E"] * S, prob["G"] * S
    f = 1.0 / np.abs(Q).max()
    cons = [dict(type="eq", fun=lambda y: E @ y - prob["e"], jac=lambda y: E),
            dict(type="ineq", fun=lambda y: G @ y - prob["lo"], jac=lambda y: G),
            dict(type="ineq", fun=lambda y: prob["hi"] - G @ y, jac=lambda y: -G)]
    res = minimize(lambda y: f * (0.5 * y @ Q @ y + c @ y), x0 / S, jac=lambda y: f * (Q @ y + c),
                   constraints=cons, method="SLSQP", options=dict(ftol=1e-12, maxiter=1000))
    y = res.x
    g = G @ y
    lo_act, hi_act = g - prob["lo"] < 1e-6, prob["hi"] - g < 1e-6
    Ea = np.vstack([E, G[lo_act], G[hi_act]])
    ea = np.concatenate([prob["e"], prob["lo"][lo_act], prob["hi"][hi_act]])
    K = np.block([[Q, Ea.T], [Ea, np.zeros((len(Ea), len(Ea)))]])
    sol = np.linalg.lstsq(K, np.concatenate([-c, ea]), rcond=None)[0]
    y_kkt, lam = sol[:len(y)], sol[len(y):]
    g = G @ y_kkt
    feasible = (np.all(g >= prob["lo"] - 1e-9) and np.all(g <= prob["hi"] + 1e-9)
                and np.allclose(E @ y_kkt, prob["e"], atol=1e-9))
    # K's sign convention: Q y + Ea' lam = -c, so a binding lower bound has lam <= 0, an upper one lam >= 0
    n_eq, n_lo = len(E), int(lo_act.sum())
    signs_ok = np.all(lam[n_eq:n_eq + n_lo] <= 1e-7) and np.all(lam[n_eq + n_lo:] >= -1e-7)
    if feasible and signs_ok:
        return y_kkt * S, True
    assert res.success, res.message
    return y * S, False


def hard_violation(prob, x: np.ndarray) -> float:
    g = prob["G"] @ x
    return float(max((prob["lo"] - g).max(), (g - prob["hi"]).max(), np.abs(prob["E"] @ x - prob["e"]).max()))


def objective(prob, x: np.ndarray) -> float:
    return float(0.5 * x @ prob["Q"] @ x + prob["c"] @ x)


def profile_from(coefs: np.ndarray, D: float, t: np.ndarray, order: int) -> np.ndarray:
    i = np.minimum((t / D).astype(int), len(coefs) - 1)
    tl = t - i * D
    return np.array([_basis(tt, order) @ coefs[ii] for tt, ii in zip(tl, i)])


def _random_sref(rng, length, n):
    inc = rng.uniform(0.5, 1.5, n)
    return np.concatenate([[0.0], np.cumsum(inc) / inc.sum() * length])


# ---- the QP -------------------------------------------------------------------------------------
@pytest.mark.parametrize("quantum", [0.1, 0.0])  # the default rounded horizon, and the exact one
def test_qp_matches_dense_kkt_when_bounds_are_inactive(quantum):
    rng = np.random.default_rng(0)
    cfg = SpeedQPConfig(a_min=-50.0, a_max=50.0, t_quantum=quantum)
    qp = SpeedQP(cfg)
    for _ in range(6):
        v0, vg = rng.uniform(3.0, 15.0, 2)
        a0 = rng.uniform(-1.0, 1.0)
        s_ref = _random_sref(rng, rng.uniform(20.0, 60.0), cfg.n_segments)
        prof = qp.solve(v0, a0, vg, 100.0, s_ref)
        prob = reference_problem(cfg, v0, a0, vg, 100.0, s_ref)
        x = solve_equality_kkt(prob).reshape(-1, 5)
        assert np.all(prob["G"] @ x.ravel() > prob["lo"] + 1e-3), "instance meant to have inactive bounds"
        assert prof.status == "solved" and not prof.used_fallback
        assert prof.T == pytest.approx(prob["T"])
        if quantum:
            assert prof.T == pytest.approx(quantum * round(prof.T / quantum))
        to_m = prob["D"] ** np.arange(5)   # coefficients in normalised time: all in metres
        np.testing.assert_allclose(prof.coefficients * to_m, x * to_m, atol=1e-4)
        t = prof.t[prof.t < prof.T]
        np.testing.assert_allclose(prof.s[:len(t)], profile_from(x, prob["D"], t, 0), atol=1e-4)
        np.testing.assert_allclose(prof.v[:len(t)], profile_from(x, prob["D"], t, 1), atol=1e-4)


def test_qp_matches_the_hard_optimum_with_active_bounds():
    """Feasible instances where speed or acceleration bounds bind (a fit that rushes the middle,
    short goals with large speed changes): the soft QP (exact penalty) must reproduce the optimum of
    the hard-constrained problem, certified by its KKT conditions."""
    rng = np.random.default_rng(1)
    cfg = SpeedQPConfig()
    qp = SpeedQP(cfg)
    active = certified = exact_answers = 0
    for k in range(12):
        if k % 2:
            v0 = rng.uniform(4.0, 10.0)
            vlim = v0 + rng.uniform(1.0, 3.0)
            vg = rng.uniform(v0, vlim)
            s_ref = _random_sref(rng, rng.uniform(0.5, 0.9) * (v0 + vg) * cfg.t_max, cfg.n_segments)
            s_ref[1:] *= 1.0 + 0.4 * np.sin(np.linspace(0.0, np.pi, cfg.n_segments))  # rush the middle
            s_ref[1:] = np.maximum.accumulate(s_ref[1:])
        else:
            vlim = rng.uniform(10.0, 20.0)
            v0, vg = rng.uniform(0.0, vlim, 2)
            s_ref = np.linspace(0.0, rng.uniform(8.0, 25.0), cfg.n_segments + 1)
        prob = reference_problem(cfg, v0, 0.0, vg, vlim, s_ref)
        x, ok = solve_reference(prob)
        g = prob["G"] @ x
        active += bool(np.any(np.minimum(g - prob["lo"], prob["hi"] - g) < 1e-6))
        prof = qp.solve(v0, 0.0, vg, vlim, s_ref)
        assert prof.status == "solved"
        y = prof.coefficients.ravel()
        assert hard_violation(prob, y) < 1e-4
        assert objective(prob, y) <= objective(prob, x) + 1e-8 * abs(objective(prob, x))
        if ok:
            certified += 1
            to_m = np.tile(prob["D"] ** np.arange(5), cfg.n_segments)
            # the active-set solve is the KKT system on the optimum's active rows: exact, not OSQP's 1e-4
            np.testing.assert_allclose(y * to_m, x * to_m, atol=1e-7 if prof.solver == "active-set" else 1e-4)
            exact_answers += prof.solver in ("kkt", "active-set")
            t = prof.t[prof.t < prof.T]
            for order, got in ((0, prof.s), (1, prof.v), (2, prof.a)):
                np.testing.assert_allclose(got[:len(t)], profile_from(x.reshape(-1, 5), prob["D"], t, order),
                                           atol=1e-4)
    assert active >= 6, "the instances should exercise active bounds"
    assert certified >= 8, "the reference should be certified on most instances"
    assert exact_answers == certified, "every certified instance answered without OSQP"


def test_the_exact_path_answers_where_no_bound_is_active_and_agrees_with_osqp():
    """Plans with every bound inactive come from the equality-constrained KKT system, those with an
    active bound from the active-set solve of the soft QP (with its slacks where the hard problem
    has no solution: a start above the limit); solving them together (``solve_many``) or one by
    one, with or without the exact path (OSQP for every plan), gives the same profiles within
    OSQP's tolerance, and the same bound violations."""
    rng = np.random.default_rng(7)
    requests, v_now, a_now = [], 8.0, 0.3
    for k in range(40):
        if k % 10 == 9:      # the limit below the speed now: the hard problem is infeasible
            vlim = v_now - rng.uniform(1.0, 2.0)
            requests.append((vlim, vlim, _random_sref(rng, rng.uniform(20.0, 40.0), 10), None))
        elif k % 4 == 3:     # a fit that rushes ahead of a limit just above the speed now: bounds bind
            vlim = v_now + rng.uniform(0.5, 2.0)
            s_ref = _random_sref(rng, rng.uniform(0.6, 0.9) * 2.0 * vlim * 8.0, 10)
            s_ref[1:] = np.maximum.accumulate(s_ref[1:] * (1.0 + 0.4 * np.sin(np.linspace(0.0, np.pi, 10))))
            requests.append((vlim, vlim, s_ref, None))
        else:
            vlim = rng.uniform(9.0, 20.0)
            requests.append((rng.uniform(0.0, vlim), vlim, _random_sref(rng, rng.uniform(8.0, 60.0), 10), None))
    together = SpeedQP().solve_many(v_now, a_now, requests)
    alone = [SpeedQP().solve(v_now, a_now, *r) for r in requests]
    reference = [SpeedQP(SpeedQPConfig(exact_path=False)).solve(v_now, a_now, *r) for r in requests]
    solvers = [p.solver for p in together]
    assert solvers.count("kkt") >= 10 and solvers.count("active-set") >= 10, solvers
    assert sum(p.bound_violation > 0.1 for p in together) == 4     # the four starts above the limit
    assert {p.solver for p in reference} == {"osqp"}
    for t, a, r in zip(together, alone, reference):
        assert t.solver == a.solver and t.status == r.status == "solved"
        exact = t.solver in ("kkt", "active-set")
        np.testing.assert_allclose(t.s, a.s, rtol=0.0, atol=1e-9 if exact else 1e-6)  # OSQP: warm start
        for got, want in ((t.s, r.s), (t.v, r.v), (t.a, r.a)):
            np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-5)
        if t.solver == "kkt":
            assert t.bound_violation == 0.0 and t.iterations == 0
        if t.solver == "active-set":   # the bounds kept, or relaxed by as much as OSQP relaxes them
            assert t.bound_violation == pytest.approx(r.bound_violation, abs=1e-5) and t.v.min() >= -1e-9


def test_bounds_and_initial_conditions_hold():
    cfg = SpeedQPConfig()
    qp = SpeedQP(cfg)
    rng = np.random.default_rng(2)
    n_feasible = 0
    for _ in range(20):
        vlim = rng.uniform(8.0, 20.0)
        v0, vg = rng.uniform(0.0, vlim, 2)
        a0 = rng.uniform(-1.0, 1.0) if v0 > 3.0 else rng.uniform(0.0, 1.0)
        s_ref = _random_sref(rng, rng.uniform(10.0, 80.0), cfg.n_segments)
        p = qp.solve(v0, a0, vg, vlim, s_ref)
        assert not p.used_fallback
        assert p.s[0] == pytest.approx(0.0, abs=1e-6)
        assert p.v[0] == pytest.approx(v0, abs=1e-5)
        assert p.a[0] == pytest.approx(a0, abs=1e-4)
        assert p.v[-1] == pytest.approx(vg, abs=1e-5)
        hard = reference_problem(cfg, v0, a0, vg, vlim, s_ref)
        try:
            x, _ = solve_reference(hard)
            feasible = hard_violation(hard, x) < 1e-9
        except AssertionError:
            feasible = False
        n_feasible += feasible
        if feasible:
            assert p.v.min() >= -1e-3 and p.v.max() <= vlim + 1e-3
            assert p.a.min() >= cfg.a_min - 1e-3 and p.a.max() <= cfg.a_max + 1e-3
        assert np.all(np.diff(p.t) > 0) and np.all(np.isfinite(p.jerk))
    assert n_feasible >= 15


def test_start_above_the_limit_still_gives_a_sane_profile():
    cfg = SpeedQPConfig()
    qp = SpeedQP(cfg)
    s_ref = np.linspace(0.0, 50.0, 11)
    p = qp.solve(25.0, 0.0, 12.0, 15.0, s_ref)   # already 10 m/s too fast: the hard problem is infeasible
    assert p.status == "solved" and not p.used_fallback
    assert p.bound_violation == pytest.approx(10.0, abs=1e-3)   # flagged: the speed bound had to give
    for arr in (p.s, p.v, p.a, p.jerk):
        assert np.all(np.isfinite(arr))
    assert np.all(np.diff(p.s) > 0.0)
    assert p.v[0] == pytest.approx(25.0, abs=1e-4) and p.v[-1] == pytest.approx(12.0, abs=1e-4)
    # it brakes at once, at the deceleration limit and no harder, and is under the limit within ~3 s
    assert np.all(np.diff(p.v[p.t < 2.0]) < 0.0)
    assert p.a.min() >= cfg.a_min - 1e-3
    assert p.t[np.argmax(p.v <= 15.0 + 1e-3)] < 3.0
    assert np.all(p.v[p.t >= 3.0] <= 15.0 + 1e-3)


def test_constant_speed_on_an_even_reference_is_exact():
    p = SpeedQP().solve(10.0, 0.0, 10.0, 15.0, np.linspace(0.0, 40.0, 11))
    assert p.T == pytest.approx(4.0) and p.t_goal == pytest.approx(4.0)
    np.testing.assert_allclose(p.v, 10.0, atol=1e-6)
    np.testing.assert_allclose(p.a, 0.0, atol=1e-6)
    np.testing.assert_allclose(p.s, 10.0 * p.t, atol=1e-6)
    assert p.bound_violation < 1e-9


def test_fallback_is_used_and_flagged_when_the_solver_gives_up():
    qp = SpeedQP(SpeedQPConfig(max_iter=1, eps_abs=1e-12, eps_rel=1e-12))
    p = qp.solve(25.0, 0.5, 12.0, 15.0, np.linspace(0.0, 50.0, 11))
    assert p.used_fallback and p.status.startswith("fallback")
    assert p.coefficients is None
    assert np.all(np.isfinite(p.s)) and np.all(np.diff(p.s) >= 0.0)
    assert p.v[0] == pytest.approx(25.0) and p.v[-1] == pytest.approx(12.0, abs=0.05)  # min(v_goal, v_limit)
    cfg = qp.cfg
    assert p.a.min() >= cfg.a_min - 1e-9 and p.a.max() <= cfg.a_max + 0.5 + 1e-9


def test_warm_start_gives_the_cold_answer():
    warm = SpeedQP()
    rng = np.random.default_rng(3)
    calls = [(rng.uniform(2, 14), rng.uniform(-0.5, 0.5), rng.uniform(0, 14), 15.0,
              _random_sref(rng, rng.uniform(15, 70), 10)) for _ in range(8)]
    for args in calls:
        w = warm.solve(*args)
        c = SpeedQP().solve(*args)
        np.testing.assert_allclose(w.s, c.s, atol=1e-5)
        np.testing.assert_allclose(w.v, c.v, atol=1e-5)
        np.testing.assert_allclose(w.a, c.a, atol=1e-4)


def test_qp_rejects_bad_input():
    qp = SpeedQP()
    s_ref = np.linspace(0.0, 30.0, 11)
    with pytest.raises(ValueError, match="v_now"):
        qp.solve(math.nan, 0.0, 10.0, 15.0, s_ref)
    with pytest.raises(ValueError, match="ref_s"):
        qp.solve(10.0, 0.0, 10.0, 15.0, s_ref, np.linspace(0.0, 1.0, 5))
    with pytest.raises(ValueError, match="ref_s"):
        qp.solve(10.0, 0.0, 10.0, 15.0, np.full(11, np.nan))
    with pytest.raises(ValueError, match="v_goal"):
        qp.solve(10.0, 0.0, -1.0, 15.0, s_ref)


# ---- the path -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def three_lane_route():
    net = build_map("three_lane")
    return Route(net, net.shortest_path("road:f1.0", "road:f1.2"))


@pytest.mark.parametrize("s_ego, offset, yaw_err", [(100.0, 3.5, 0.0), (280.0, -3.5, 0.1), (330.0, 3.5, -0.05),
                                                    (390.0, 0.0, 0.2)])
def test_bezier_path_geometry(three_lane_route, s_ego, offset, yaw_err):
    route = three_lane_route
    x0, y0 = route.position(s_ego, 0.4)[0]
    yaw0 = float(route.heading(s_ego)[0]) + yaw_err
    s_goal = s_ego + 35.0
    lane = LaneLine(route, offset)
    path = bezier_path(x0, y0, yaw0, lane, s_goal, 60.0)
    # start: the ego pose
    assert (path.x[0], path.y[0]) == pytest.approx((x0, y0), abs=1e-9)
    assert abs(wrap_angle(path.heading[0] - yaw0)) < 1e-9
    # goal: on the target lane centre with its heading (the exact road, not the sampled grid)
    i = int(np.searchsorted(path.s, path.bezier_length))
    gx, gy = route.position(s_goal, offset)[0]
    assert math.hypot(path.x[i] - gx, path.y[i] - gy) < 0.01
    assert abs(wrap_angle(path.heading[i] - route.heading(s_goal)[0])) < math.radians(0.5)
    # continuation: on the lane centre all the way
    for k in range(i, len(path.s), 7):
        pos = route.locate(path.x[k], path.y[k])
        assert pos.d == pytest.approx(offset, abs=0.01)
    assert np.all(np.diff(path.s) > 0.0)
    assert np.all(np.abs(np.diff(wrap_angle(path.heading))) < 0.05)
    # curvature: finite, no spikes, the only step at the G1 joint
    k = path.curvature
    assert np.all(np.isfinite(k))
    dk = np.abs(np.diff(k))
    dk[i - 1:i + 1] = 0.0
    assert dk.max() < 0.01
    # arc length agrees with the polyline through the samples
    chord = np.hypot(np.diff(path.x), np.diff(path.y))
    np.testing.assert_allclose(np.diff(path.s), chord, rtol=2e-3, atol=1e-4)
    # the Bezier parameter table is monotone and ends at the Bezier's length
    assert np.all(np.diff(path.bezier_s) > 0.0) and path.bezier_s[-1] == pytest.approx(path.bezier_length)


def test_straight_bezier_is_uniform_in_its_parameter(three_lane_route):
    route = three_lane_route
    x0, y0 = route.position(50.0)[0]
    path = bezier_path(x0, y0, 0.0, LaneLine(route, 0.0), 90.0, 10.0)
    np.testing.assert_allclose(path.s_at_u(np.linspace(0, 1, 11)), np.linspace(0, 40.0, 11), atol=1e-9)
    assert np.abs(path.curvature).max() < 1e-12


def test_path_through_a_u_bend_keeps_heading_and_curvature():
    """following_single: 200 m straight, a 180 degree arc, 200 m back; the heading crosses +-pi."""
    net = build_map("following_single")
    route = Route(net, ["road:f0.0", "road:f0.1", "road:f0.2"])
    arc = route.lanes[1].geometry
    x0, y0 = route.position(185.0)[0]
    lane = LaneLine(route, 0.0)
    path = bezier_path(x0, y0, 0.0, lane, 215.0, 150.0)
    i = int(np.searchsorted(path.s, path.bezier_length))
    assert abs(wrap_angle(path.heading[i] - route.heading(215.0)[0])) < math.radians(0.5)
    assert np.all(np.abs(np.diff(path.heading)) < 0.05)            # continuous, also across +-pi
    assert path.heading[-1] - path.heading[0] == pytest.approx(math.pi, abs=0.02)
    on_arc = (path.s > path.bezier_length + 2.0) & (path.s < path.bezier_length + arc.length - 40.0)
    np.testing.assert_allclose(path.curvature[on_arc], 1.0 / arc.radius, rtol=1e-9)
    for k in range(i, len(path.s), 9):
        assert route.locate(path.x[k], path.y[k], hint=1).d == pytest.approx(0.0, abs=0.01)


def test_lane_line_interpolates_the_goal_exactly(three_lane_route):
    route = three_lane_route
    lane = LaneLine(route, 3.5)
    for s in (12.34, 299.7, 300.2, 350.55, 406.0, 406.9):
        x, y, h, _ = lane.point(s)
        ex, ey = route.position(s, 3.5)[0]
        assert math.hypot(x - ex, y - ey) < 1e-3
        assert abs(wrap_angle(h - route.heading(s)[0])) < math.radians(0.5)


# ---- the planner ----------------------------------------------------------------------------------
def test_plan_lane_change_left_on_three_lane(three_lane_route):
    route = three_lane_route
    planner = Planner()
    x0, y0 = route.position(150.0)[0]
    yaw0 = float(route.heading(150.0)[0])
    vlim = route.lanes[0].speed_limit
    traj = planner.plan(x0, y0, yaw0, 12.0, 0.0, route, 150.0, 3.5, 40.0, 14.0, vlim)
    assert not traj.used_fallback
    assert (traj.x[0], traj.y[0]) == pytest.approx((x0, y0), abs=1e-6)
    assert traj.v[0] == pytest.approx(12.0, abs=1e-5) and traj.v[-1] == pytest.approx(14.0, abs=1e-5)
    assert traj.v.max() <= vlim + 1e-3 and traj.a.min() >= planner.cfg.speed.a_min - 1e-3
    end = route.locate(traj.x[-1], traj.y[-1])
    assert end.d == pytest.approx(3.5, abs=0.02)
    left = route.network.left_neighbour(route.lane_ids[0])
    s_left, d_left = route.network.lane(left).geometry.project(traj.x[-1], traj.y[-1])
    assert abs(d_left) < 0.02
    assert np.allclose(np.diff(traj.t), 0.05) and traj.t[-1] == pytest.approx(planner.cfg.speed.horizon_s)
    assert np.all(np.diff(traj.s) >= 0.0)
    # a plan through the curve, replanned from its own state, stays consistent
    for _ in range(5):
        k = 2
        traj = planner.plan(traj.x[k], traj.y[k], traj.heading[k], traj.v[k], traj.a[k], route,
                            route.locate(traj.x[k], traj.y[k]).s, 3.5, 40.0, 14.0, vlim)
        assert not traj.used_fallback


def test_plan_from_a_stop_and_to_a_stop(three_lane_route):
    route = three_lane_route
    planner = Planner()
    x0, y0 = route.position(20.0)[0]
    traj = planner.plan(x0, y0, 0.0, 0.0, 0.0, route, 20.0, 0.0, 30.0, 10.0, 16.0)
    assert traj.v.min() >= -1e-3 and traj.v[-1] == pytest.approx(10.0, abs=1e-5)
    traj = planner.plan(x0, y0, 0.0, 8.0, 0.0, route, 20.0, 0.0, 30.0, 0.0, 16.0)
    assert traj.v.min() >= -1e-3 and traj.v[-1] == pytest.approx(0.0, abs=1e-5)
    assert np.all(np.diff(traj.s) >= -1e-6)


def test_plan_from_above_the_limit_is_flagged_not_refused(three_lane_route):
    route = three_lane_route
    x0, y0 = route.position(60.0)[0]
    traj = Planner().plan(x0, y0, 0.0, 22.0, 0.0, route, 60.0, 0.0, 40.0, 16.0, 15.0)
    assert traj.speed.bound_violation > 1.0 and not traj.used_fallback
    assert np.all(np.isfinite(traj.x)) and np.all(np.diff(traj.s) > 0.0)
    assert traj.v[-1] == pytest.approx(15.0, abs=1e-4)   # target speed capped at the limit


def test_plan_at_standstill_with_the_brakes_on(three_lane_route):
    route = three_lane_route
    x0, y0 = route.position(60.0)[0]
    traj = Planner().plan(x0, y0, 0.0, 0.0, -2.0, route, 60.0, 0.0, 25.0, 8.0, 15.0)
    assert traj.a[0] == pytest.approx(0.0, abs=1e-6)
    assert traj.v.min() >= -1e-3 and traj.speed.bound_violation < 1e-6


@pytest.mark.parametrize("kwargs, match", [
    (dict(ego_x=math.nan), "ego_x"),
    (dict(v_now=math.inf), "v_now"),
    (dict(v_now=-1.0), "v_now"),
    (dict(target_speed=-1.0), "target_speed"),
    (dict(goal_distance=0.0), "goal_distance"),
    (dict(goal_distance=-5.0), "goal_distance"),
    (dict(v_limit=0.0), "v_limit"),
])
def test_plan_rejects_bad_input(three_lane_route, kwargs, match):
    args = dict(ego_x=0.0, ego_y=-5.25, ego_yaw=0.0, v_now=10.0, a_now=0.0, route=three_lane_route, s_ego=0.0,
                target_offset=0.0, goal_distance=30.0, target_speed=10.0, v_limit=15.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Planner().plan(**args)


def test_planner_config_is_frozen():
    cfg = PlannerConfig()
    with pytest.raises(Exception):
        cfg.lane_step = 2.0  # type: ignore[misc]


def test_planner_config_refuses_an_unknown_frame():
    with pytest.raises(ValueError, match="frame"):
        PlannerConfig(frame="polar")


@pytest.mark.parametrize("d_ego, heading_rel, target, q1_d", [
    (0.64, math.radians(-8.0), 0.0, 0.64 + 20.0 / 3.0 * math.sin(math.radians(-8.0))),  # would pass the lane centre
    (0.0, math.radians(-8.0), 0.0, 20.0 / 3.0 * math.sin(math.radians(-8.0))),           # points away from it
    (0.0, math.radians(20.0), 3.5, 3.5),                                               # a lane change that would pass the target
    (0.0, math.radians(5.0), 3.5, 40.0 / 3.0 * math.sin(math.radians(5.0))),           # one that points at it: untouched
])
def test_a_long_goal_swings_no_further_than_a_20_m_goal(three_lane_route, d_ego, heading_rel, target, q1_d):
    """Q1 of a 40 m goal: a third of the goal along the route; across it, the ego's heading, except
    the part that would pass the target lane's centre or point away from it (MAX_FRENET_START_SWING)."""
    path = frenet_bezier_path(three_lane_route, 100.0, d_ego, heading_rel, LaneLine(three_lane_route, target), 40.0, 20.0)
    q1 = path.control_points[1]
    assert q1[0] == pytest.approx(40.0 / 3.0 * math.cos(heading_rel))
    assert q1[1] == pytest.approx(q1_d)
    d = [three_lane_route.locate(x, y).d for x, y in zip(path.x[:33], path.y[:33])]
    lo, hi = min(d_ego, target, q1_d), max(d_ego, target, q1_d)
    assert lo - 1e-6 <= min(d) and max(d) <= hi + 1e-6       # the Bezier stays within its control points' offsets
    # up to a 20 m goal the start follows the heading, as it always did
    short = frenet_bezier_path(three_lane_route, 100.0, d_ego, heading_rel, LaneLine(three_lane_route, target), 20.0, 20.0)
    assert short.control_points[1][1] == pytest.approx(d_ego + 20.0 / 3.0 * math.sin(heading_rel))
