"""Tests of the waypoint planner `planner.solve` (Sec. 3.3 Eq. 1-3, Sec. 3.4 Eq. 7,
Appendix B) against the exact tabular toolkit in tests/tabular.py.

R[i, j] = R_{w_j}(w_i), V[i, j] = V_{w_j}(w_i) = E[gamma^T]. Without targets solve returns
the fixed point of v[i] = max_j R[i, j] + V[i, j] v[j] (Eq. 3); with targets Eq. 7.

All calls pass `tol` / `max_iters` by keyword. The tests whose claims do not depend on
the iteration scheme run for both solvers ("iterate", the paper's; "policy").
"""
import contextlib
import itertools
import os
import sys
import warnings

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import tabular as T  # noqa: E402

import planner  # noqa: E402
from rounding import forward_error_bound, same_shape_forward_rows  # noqa: E402

TOL = 1e-10  # tight tolerance for comparisons with exact tabular values

SOLVERS = ["iterate", "policy"]


def solve(R, V, R_target=None, V_target=None, solver="iterate", **kw):
    return planner.solve(R, V, R_target, V_target, solver=solver, **kw)


@contextlib.contextmanager
def strict():
    """A context in which a non-convergence RuntimeWarning is an error: Eq. 3 is a
    max(V)-contraction, so the paper's iteration must converge, and so must exact policy
    iteration (solver="policy"), ties included."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        yield


def solve_quiet(*args, **kw):
    """solve with its non-convergence RuntimeWarning silenced (Eq. 7 need not converge)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return solve(*args, **kw)


def bellman(R, V, v):
    """(T v)[i] = max_j R[i, j] + V[i, j] v[j] (Eq. 3)."""
    return np.max(R + V * v[None, :], axis=1)


def sub_waypoints(rng, S):
    """A random non-empty sorted subset of the states."""
    k = int(rng.integers(1, S + 1))
    return np.sort(rng.choice(S, size=k, replace=False))


seeds = st.integers(0, 2**32 - 1)
n_states = st.integers(2, 7)
n_actions = st.integers(2, 3)
gammas = st.floats(0.5, 0.95)
n_terminals = st.integers(0, 2)
solvers = pytest.mark.parametrize("solver", SOLVERS)
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---- 0. the toolkit itself -------------------------------------------------------------

@settings(max_examples=40, **SETTINGS)
@given(seed=seeds, S=st.integers(2, 4), A=st.integers(2, 3), gamma=gammas,
       n_terminal=st.integers(0, 1), deterministic=st.booleans())
def test_toolkit_optimal_policies_beat_every_deterministic_policy(
        seed, S, A, gamma, n_terminal, deterministic):
    """Brute force over all A^S deterministic policies: optimal_goal_policy attains
    max_pi V_g^pi(s) for every s (it is optimal in M_g), optimal_value attains
    max_pi V^pi(s), and 0 <= V_g <= gamma."""
    A = min(A, S)
    mdp = (T.random_deterministic_mdp(seed, S, A, n_terminal) if deterministic
           else T.random_stochastic_mdp(seed, S, A, n_terminal))
    all_pis = [np.array(p) for p in itertools.product(range(A), repeat=S)]
    v_star = T.optimal_value(mdp, gamma)
    best_ext = np.max([T.policy_value(mdp, p, gamma) for p in all_pis], axis=0)
    np.testing.assert_allclose(v_star, best_ext, rtol=1e-9, atol=1e-12)
    assert np.all(v_star[mdp.terminal] == 0)
    for g in range(S):
        _, Vg = T.goal_values(mdp, T.optimal_goal_policy(mdp, g, gamma), g, gamma)
        best = np.max([T.goal_values(mdp, p, g, gamma)[1] for p in all_pis], axis=0)
        np.testing.assert_allclose(Vg, best, rtol=1e-9, atol=1e-12)
        assert np.all(Vg >= 0) and np.all(Vg <= gamma + 1e-12)
        assert np.all(Vg[mdp.terminal] == 0)


def test_toolkit_goal_values_by_hand():
    """Two states, 0 -> 1 -> 0 deterministically (one action), r = (1, 2), gamma = 0.5.
    Goal 1 from 0: one step, V = 0.5, R = 1. Goal 0 from 0 (re-entry): two steps,
    V = 0.25, R = 1 + 0.5 * 2 = 2."""
    P = np.zeros((2, 1, 2))
    P[0, 0, 1] = P[1, 0, 0] = 1.0
    mdp = T.MDP(P, np.array([[1.0], [2.0]]), np.array([False, False]))
    wp = T.waypoint_matrices(mdp, 0.5)
    np.testing.assert_array_equal(wp.V, [[0.25, 0.5], [0.5, 0.25]])
    np.testing.assert_array_equal(wp.R, [[2.0, 1.0], [2.0, 2.5]])


# ---- 1. deterministic MDPs: the planner is optimal (Sec. 3.3) --------------------------

@solvers
@settings(max_examples=100, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals)
def test_deterministic_all_waypoints_gives_optimal_value(solver, seed, S, A, gamma, n_terminal):
    """Deterministic, distinct next states per action, optimal goal policies, W = S:
    solve(R, V) = V* (every optimal trajectory is a plan of one-step segments, and no plan
    can beat V*)."""
    mdp = T.random_deterministic_mdp(seed, S, min(A, S), n_terminal)
    v_star = T.optimal_value(mdp, gamma)
    wp = T.waypoint_matrices(mdp, gamma)
    with strict():  # Eq. 3 must converge
        v = solve(wp.R, wp.V, solver=solver, tol=TOL)
        v_default = solve(wp.R, wp.V, solver=solver)  # default tol = 1e-6
    np.testing.assert_allclose(v, v_star, rtol=1e-6, atol=1e-8)
    # at the default tolerance: |v - v*| <= gamma / (1 - gamma) * tol
    assert np.max(np.abs(v_default - v_star)) <= gamma / (1 - gamma) * 1e-6 + 1e-9


@solvers
@settings(max_examples=60, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals,
       start=st.integers(0, 6))
def test_deterministic_optimal_trajectory_waypoints_suffice(
        solver, seed, S, A, gamma, n_terminal, start):
    """"With appropriate waypoint sets W": W = the states of the optimal trajectory from
    s_0 (closed under the optimal successor) already gives v = V* on W."""
    mdp = T.random_deterministic_mdp(seed, S, min(A, S), n_terminal)
    pi = T.optimal_policy(mdp, gamma)
    nxt = np.argmax(mdp.P[np.arange(S), pi], axis=1)
    orbit, s = [], start % S
    while s not in orbit:
        orbit.append(s)
        s = int(nxt[s])
    W = np.array(sorted(orbit))
    wp = T.waypoint_matrices(mdp, gamma, W)
    with strict():
        v = solve(wp.R, wp.V, solver=solver, tol=TOL)
    np.testing.assert_allclose(v, T.optimal_value(mdp, gamma)[W], rtol=1e-6, atol=1e-8)


# ---- 2. Lemma 1 (Appendix B) -------------------------------------------------------------

@settings(max_examples=60, **SETTINGS)
@given(seed=seeds, mc_seed=seeds, S=n_states, A=n_actions, gamma=gammas,
       n_terminal=n_terminals, L=st.integers(1, 4), random_policies=st.booleans())
def test_lemma1_finite_plans(seed, mc_seed, S, A, gamma, n_terminal, L, random_policies):
    """For a finite plan (s_0, ..., s_L) executed with goal policies in a stochastic MDP
    with terminal states: the exact return of the execution (augmented chain over
    (state, stage)) equals the Eq. 1 recursion R(p) = R_{s_1}(s_0) + V_{s_1}(s_0) R(p')
    on the tabular R_g, V_g, and a Monte-Carlo estimate agrees within a confidence bound.
    Lemma 1 holds for any goal policies, so random ones are used half of the time."""
    rng = np.random.default_rng(seed)
    mdp = T.random_stochastic_mdp(rng, S, A, n_terminal)
    pols = rng.integers(0, A, size=(S, S)) if random_policies else None
    wp = T.waypoint_matrices(mdp, gamma, policies=pols)
    live = np.flatnonzero(~mdp.terminal)
    plan = [int(rng.choice(live))] + [int(x) for x in rng.integers(0, S, size=L)]
    exact = T.finite_plan_return(mdp, wp.policies, plan, gamma)
    lemma = T.finite_plan_return_lemma1(wp.R, wp.V, plan)
    assert exact == pytest.approx(lemma, rel=1e-9, abs=1e-12)
    G = T.simulate_plan(mdp, wp.policies, plan, gamma, 2000, mc_seed)
    # The empirical Bernstein bound (Maurer & Pontil 2009), failing with probability <=
    # 1e-6: a sample's standard error alone is 0 when a rare transition never occurs.
    span, log_term, n = 2 * np.abs(mdp.r).max() / (1 - gamma), np.log(3 / 1e-6), len(G)
    bound = np.sqrt(2 * G.var(ddof=1) * log_term / n) + 3 * span * log_term / n
    assert abs(G.mean() - exact) <= bound + 1e-9


@settings(max_examples=60, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals)
def test_lemma1_stationary_infinite_plans(seed, S, A, gamma, n_terminal):
    """Eq. 1 for infinite stationary plans (after w_k go to w_{choice[k]}): the primitive
    augmented chain gives the solution x of x[i] = R[i, c_i] + V[i, c_i] x[c_i]."""
    rng = np.random.default_rng(seed)
    mdp = T.random_stochastic_mdp(rng, S, A, n_terminal)
    W = sub_waypoints(rng, S)
    wp = T.waypoint_matrices(mdp, gamma, W)
    choice = rng.integers(0, len(W), size=len(W))
    x = T.plan_execution_value(mdp, wp.policies, choice, gamma, W)
    rows = np.arange(len(W))
    M = np.eye(len(W))
    M[rows, choice] -= wp.V[rows, choice]
    np.testing.assert_allclose(x, np.linalg.solve(M, wp.R[rows, choice]), rtol=1e-9, atol=1e-12)


# ---- 3. stochastic MDPs: the value is achieved by executing the plan, and <= V* ---------

@solvers
@settings(max_examples=100, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals,
       all_waypoints=st.booleans())
def test_stochastic_value_is_achieved_by_own_plan(solver, seed, S, A, gamma, n_terminal,
                                                  all_waypoints):
    """In a stochastic MDP, solve's v equals the exact primitive-level value of executing
    its own greedy plan (choice = argmax_j R + V v), equals the best value over all
    stationary plans (brute force when |W| <= 4), and never exceeds V*."""
    rng = np.random.default_rng(seed)
    mdp = T.random_stochastic_mdp(rng, S, A, n_terminal)
    W = np.arange(S) if all_waypoints else sub_waypoints(rng, S)
    wp = T.waypoint_matrices(mdp, gamma, W)
    with strict():
        v = solve(wp.R, wp.V, solver=solver, tol=TOL)
    atol = 1e-7 * (1 + np.max(np.abs(v)))
    choice = np.argmax(wp.R + wp.V * v[None, :], axis=1)
    x = T.plan_execution_value(mdp, wp.policies, choice, gamma, W)
    np.testing.assert_allclose(v, x, rtol=0, atol=atol)
    assert np.all(v <= T.optimal_value(mdp, gamma)[W] + atol)
    if len(W) <= 4:
        best = np.max([T.plan_execution_value(mdp, wp.policies, np.array(c), gamma, W)
                       for c in itertools.product(range(len(W)), repeat=len(W))], axis=0)
        np.testing.assert_allclose(v, best, rtol=0, atol=atol)


# ---- 4. Eq. 7 (Sec. 3.4) ------------------------------------------------------------------

def _check_eq7_against_eq3(solver, R, V, u_R, u_V, rho, up_R, up_V, tol=TOL):
    """Shared assertions for non-negative R (Eq. 7 vs Eq. 3, see the callers)."""
    with strict():
        v3 = solve(R, V, solver=solver, tol=tol)
    gmax = float(np.max(V))
    slack = gmax / (1 - gmax) * tol + 1e-9 * (1 + np.max(np.abs(v3)))
    with strict():
        # targets equal to the online values: Eq. 7 is Eq. 3
        v_eq = solve(R, V, R, V, solver=solver, tol=tol)
        # targets above the online values: the min picks the online ones, Eq. 7 is Eq. 3
        v_up = solve(R, V, R + up_R, V + (0.999 - V) * up_V, solver=solver, tol=tol)
    np.testing.assert_allclose(v_eq, v3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v_up, v3, rtol=0, atol=1e-12)
    # targets below: R' = R * u_R, V' = V * u_V  ->  v7 <= v3, never larger
    v7 = solve_quiet(R, V, R * u_R, V * u_V, solver=solver, tol=tol, max_iters=2000)
    assert np.all(v7 >= -1e-12)
    assert np.all(v7 <= v3 + slack), (v7, v3)
    # R' <= rho R, V' <= V: v7 <= rho * v3 (Eq. 7 with shrunk rewards is at most the
    # Eq. 3 value of the problem (rho R, V), which is rho v3)
    v7 = solve_quiet(R, V, rho * u_R * R, V * u_V, solver=solver, tol=tol, max_iters=2000)
    assert np.all(v7 <= rho * (v3 + slack) + 1e-12), (v7, rho * v3)


@solvers
@settings(max_examples=60, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals,
       rho=st.floats(0.0, 0.9))
def test_eq7_tabular(solver, seed, S, A, gamma, n_terminal, rho):
    """Eq. 7 on tabular R, V with non-negative rewards: equal targets give Eq. 3, larger
    targets give Eq. 3, elementwise smaller targets never give a larger value, and
    targets R' <= rho R give at most rho times the Eq. 3 value."""
    rng = np.random.default_rng(seed)
    mdp = T.random_stochastic_mdp(rng, S, A, n_terminal, reward_range=(0.0, 1.0))
    wp = T.waypoint_matrices(mdp, gamma)
    shape = wp.R.shape
    u_R = np.where(rng.random(shape) < 0.3, 1.0, rng.random(shape))
    u_V = np.where(rng.random(shape) < 0.3, 1.0, rng.random(shape))
    _check_eq7_against_eq3(solver, wp.R, wp.V, u_R, u_V, rho,
                           rng.random(shape), rng.random(shape))


@st.composite
def square_matrices(draw, r_lo=-10.0, r_hi=10.0, v_hi=0.95, n_max=7):
    n = draw(st.integers(1, n_max))
    R = draw(hnp.arrays(np.float64, (n, n), elements=st.floats(r_lo, r_hi)))
    V = draw(hnp.arrays(np.float64, (n, n), elements=st.floats(0.0, v_hi)))
    return R, V


unit = st.floats(0.0, 1.0)


@solvers
@settings(max_examples=100, **SETTINGS)
@given(RV=square_matrices(r_lo=0.0), data=st.data(), rho=st.floats(0.0, 0.9))
def test_eq7_random_matrices(solver, RV, data, rho):
    """The Eq. 7 properties of test_eq7_tabular on arbitrary R >= 0, V in [0, 0.95]."""
    R, V = RV
    draw = lambda: data.draw(hnp.arrays(np.float64, R.shape, elements=unit))  # noqa: E731
    _check_eq7_against_eq3(solver, R, V, draw(), draw(), rho, draw(), draw())


def eq7_reference(R, V, Rt, Vt, n_iters):
    """Algorithm 2's pre-plan, written out: v = 0; n_iters times, for each i,
    j* = argmax_j R[i, j] + V[i, j] v[j] (first maximum),
    v_new[i] = min(R, Rt)[i, j*] + min(V, Vt)[i, j*] v[j*]; then v = v_new."""
    n = len(R)
    v = [0.0] * n
    for _ in range(n_iters):
        new = []
        for i in range(n):
            scores = [R[i, j] + V[i, j] * v[j] for j in range(n)]
            j = scores.index(max(scores))
            new.append(min(R[i, j], Rt[i, j]) + min(V[i, j], Vt[i, j]) * v[j])
        v = new
    return np.array(v)


@settings(max_examples=100, **SETTINGS)
@given(RV=square_matrices(), data=st.data(), n_iters=st.sampled_from([1, 2, 3, 7, 40]))
def test_eq7_iterates_follow_algorithm2(RV, data, n_iters):
    """The paper's iteration (solver="iterate" where there is a choice), started from
    v = 0 and run for exactly n_iters sweeps (tol = 0), is Algorithm 2's Eq. 7 update,
    with arbitrary targets: selection with the online R, V, evaluation with the min."""
    R, V = RV
    Rt = data.draw(hnp.arrays(np.float64, R.shape, elements=st.floats(-10.0, 10.0)))
    Vt = data.draw(hnp.arrays(np.float64, R.shape, elements=st.floats(0.0, 0.95)))
    v = solve_quiet(R, V, Rt, Vt, solver="iterate", tol=0.0, max_iters=n_iters)
    # tol = 0 may stop early only at an exact fixed point, where further sweeps change nothing
    np.testing.assert_allclose(v, eq7_reference(R, V, Rt, Vt, n_iters), rtol=1e-12, atol=1e-12)


# ---- 5. input validation and the fixed point ---------------------------------------------

_R = np.array([[0.0, 1.0], [2.0, -1.0]])
_V = np.array([[0.5, 0.2], [0.1, 0.9]])
_bad = {
    "R 1-D": lambda: solve(np.zeros(2), _V),
    "R non-square": lambda: solve(np.zeros((2, 3)), np.zeros((2, 3))),
    "R 3-D": lambda: solve(np.zeros((2, 2, 2)), _V),
    "V shape != R shape": lambda: solve(_R, np.zeros((3, 3))),
    "V non-square": lambda: solve(_R, np.zeros((2, 3))),
    "V (1, 1) broadcastable": lambda: solve(_R, np.full((1, 1), 0.5)),
    "V (2,) broadcastable": lambda: solve(_R, np.full(2, 0.5)),
    "R_target (1, 1) broadcastable": lambda: solve(_R, _V, np.zeros((1, 1)), _V),
    "V_target (1, 1) broadcastable": lambda: solve(_R, _V, _R, np.full((1, 1), 0.5)),
    "R NaN": lambda: solve(np.where(np.eye(2) > 0, np.nan, _R), _V),
    "R inf": lambda: solve(np.where(np.eye(2) > 0, np.inf, _R), _V),
    "R -inf": lambda: solve(np.where(np.eye(2) > 0, -np.inf, _R), _V),
    "V NaN": lambda: solve(_R, np.where(np.eye(2) > 0, np.nan, _V)),
    "V inf": lambda: solve(_R, np.where(np.eye(2) > 0, np.inf, _V)),
    "V = 1": lambda: solve(_R, np.where(np.eye(2) > 0, 1.0, _V)),
    "V > 1": lambda: solve(_R, _V + 1.0),
    "V negative": lambda: solve(_R, np.where(np.eye(2) > 0, -1e-9, _V)),
    "only R_target": lambda: solve(_R, _V, R_target=_R),
    "only V_target": lambda: solve(_R, _V, V_target=_V),
    "R_target wrong shape": lambda: solve(_R, _V, np.zeros((3, 3)), np.zeros((3, 3))),
    "V_target wrong shape": lambda: solve(_R, _V, _R, np.zeros((2, 3))),
    "R_target NaN": lambda: solve(_R, _V, np.full((2, 2), np.nan), _V),
    "V_target NaN": lambda: solve(_R, _V, _R, np.full((2, 2), np.nan)),
    "V_target inf": lambda: solve(_R, _V, _R, np.full((2, 2), np.inf)),
    "V_target = 1": lambda: solve(_R, _V, _R, np.where(np.eye(2) > 0, 1.0, _V)),
    "V_target negative": lambda: solve(_R, _V, _R, _V - 0.6),
}


@pytest.mark.parametrize("case", sorted(_bad))
def test_invalid_input_raises(case):
    with pytest.raises(ValueError):
        _bad[case]()


@pytest.mark.parametrize("V", [np.zeros((2, 2)), np.full((2, 2), 0.999), _V])
def test_valid_edge_inputs_accepted(V):
    """V = 0 and V just below 1 are valid, negative R is valid; nested lists work."""
    for solver in SOLVERS:
        v = solve(_R.tolist(), V.tolist(), solver=solver, tol=1e-9, max_iters=100_000)
        assert v.shape == (2,) and np.all(np.isfinite(v))
        assert np.max(np.abs(v - bellman(_R, V, v))) <= 1e-8


def test_non_convergence_warns():
    """One sweep cannot converge here (v_1 = max_j R = (1, 2), v_2 != v_1): warn, unless
    told not to."""
    with pytest.warns(RuntimeWarning):
        v = solve(_R, _V, tol=1e-12, max_iters=1)
    np.testing.assert_allclose(v, [1.0, 2.0])  # exactly one sweep from v = 0
    with warnings.catch_warnings():  # warn=False: only info["converged"] says it
        warnings.simplefilter("error", RuntimeWarning)
        quiet, info = solve(_R, _V, tol=1e-12, max_iters=1, return_info=True, warn=False)
    np.testing.assert_array_equal(quiet, v)
    assert not info["converged"] and info["iterations"] == 1


@solvers
@settings(max_examples=150, **SETTINGS)
@given(RV=square_matrices(), tol=st.sampled_from([1e-6, 1e-9]))
def test_random_matrix_fixed_point(solver, RV, tol):
    """On arbitrary R, V in [0, 0.95]: Eq. 3 converges (no warning), the result is a fixed
    point up to the stopping rule, |v - T v| <= max(V) tol (T is a max(V)-contraction and
    the last sweep changed nothing by more than tol), and it is within
    max(V) / (1 - max(V)) tol of the exact solution of Eq. 2 (policy iteration)."""
    R, V = RV
    with strict():
        v = solve(R, V, solver=solver, tol=tol)
    g = float(np.max(V))
    eps = 1e-12 * (1 + np.max(np.abs(R)) / (1 - g))
    assert v.shape == (len(R),)
    assert np.max(np.abs(v - bellman(R, V, v))) <= g * tol + eps
    v_exact, _ = T.exact_waypoint_value(R, V)
    assert np.max(np.abs(v - v_exact)) <= g / (1 - g) * tol + eps


@solvers
@settings(max_examples=50, **SETTINGS)
@given(RV=square_matrices())
def test_default_tolerance_fixed_point(solver, RV):
    """The default tol = 1e-6 is honoured: |v - T v| <= 1e-6."""
    R, V = RV
    with strict():
        v = solve(R, V, solver=solver)
    assert np.max(np.abs(v - bellman(R, V, v))) <= 1e-6 + 1e-10


@solvers
@pytest.mark.parametrize("n", [63, 64, 65, 129, 200])
def test_large_matrices(solver, n):
    """Larger N (implementations may process rows in blocks): Eq. 3 agrees with the exact
    solution of Eq. 2, and the paper's Eq. 7 iteration with a dense reference sweep."""
    rng = np.random.default_rng(n)
    R = rng.normal(size=(n, n))
    V = rng.uniform(0.0, 0.9, size=(n, n)) * (rng.random((n, n)) < 0.3)
    with strict():
        v = solve(R, V, solver=solver, tol=1e-10)
    v_exact, _ = T.exact_waypoint_value(R, V)
    np.testing.assert_allclose(v, v_exact, rtol=0, atol=1e-8)
    assert np.max(np.abs(v - bellman(R, V, v))) <= 1e-9
    if solver == "iterate":
        Rt, Vt = R - rng.uniform(0, 0.5, (n, n)), V * rng.uniform(0.5, 1.0, (n, n))
        rows, u = np.arange(n), np.zeros(n)
        for _ in range(25):
            best = np.argmax(R + V * u[None, :], axis=1)
            u = np.minimum(R, Rt)[rows, best] + np.minimum(V, Vt)[rows, best] * u[best]
        v7 = solve_quiet(R, V, Rt, Vt, solver=solver, tol=0.0, max_iters=25)
        np.testing.assert_array_equal(v7, u)  # a block of rows at a time: the same bits
        v7_32 = solve_quiet(*(M.astype(np.float32) for M in (R, V, Rt, Vt)), solver=solver,
                            tol=0.0, max_iters=25)  # float32 matrices, as pair_values gives
        rows, u = np.arange(n), np.zeros(n)
        R, V, Rt, Vt = (M.astype(np.float32) for M in (R, V, Rt, Vt))
        for _ in range(25):
            best = np.argmax(R + V * u[None, :], axis=1)
            u = np.minimum(R, Rt)[rows, best] + np.minimum(V, Vt)[rows, best] * u[best]
        np.testing.assert_array_equal(v7_32, u)


def test_policy_solver_exact_tie_is_not_reported_as_nonconvergence():
    """Row 0 has two plans worth exactly 1: go to w_1 (R = 1, V = 0) or loop on w_0
    (R = 0.3, V = 0.7: 0.3 / (1 - 0.7) = 1). Policy iteration has converged as soon as the
    values are exact; a tie must not be reported as a cycle. (Regression: an earlier
    planner.py re-selected with a bare argmax, round-off split the tie into a 2-cycle of
    selections and it warned "did not converge".)"""
    R = np.array([[0.3, 1.0], [0.0, 0.0]])
    V = np.array([[0.7, 0.0], [0.0, 0.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        v, info = solve(R, V, solver="policy", return_info=True)
    np.testing.assert_allclose(v, [1.0, 0.0], rtol=0, atol=1e-12)
    assert info["converged"]


def test_solve_does_not_modify_inputs():
    """solve must not write into R, V, R_target, V_target (the planner reuses them)."""
    R, V, Rt, Vt = _R.copy(), _V.copy(), _R - 1, _V * 0.5
    for solver in SOLVERS:
        solve_quiet(R, V, Rt, Vt, solver=solver)
        solve(R, V, solver=solver)
    for a, b in ((R, _R), (V, _V), (Rt, _R - 1), (Vt, _V * 0.5)):
        np.testing.assert_array_equal(a, b)


# ---- 6. a hand-built example ----------------------------------------------------------

# Three states A = 0, B = 1, C = 2 (terminal), gamma = 1/2, deterministic:
#   A --a0, r=1--> C      A --a1, r=0--> B
#   B --b0, r=4--> C      B --b1, r=0--> A
# (from each live state the two actions lead to distinct states).
# Optimal goal policies and their (R, V), row = start, column = goal:
#   A->A: A->B->A, two steps: V = 1/4, R = 0;   A->B: V = 1/2, R = 0;   A->C: V = 1/2, R = 1
#   B->A: V = 1/2, R = 0;   B->B: B->A->B: V = 1/4, R = 0;             B->C: V = 1/2, R = 4
#   C is terminal: its row is 0.
# Eq. 2: v(C) = 0; v(B) = max(0 + v(A)/2, v(B)/4, 4 + 0) = 4 (as long as v(A) <= 8);
#        v(A) = max(0 + v(A)/4, 0 + v(B)/2, 1 + 0) = max(., 2, 1) = 2.
# So v = (2, 4, 0): the best plan from A detours through the rewarding waypoint B (worth
# 0 + 1/2 * 4 = 2) instead of taking the direct reward 1 to C. This equals V* = (2, 4, 0).
# A solve that forgets V gives max_j R = (1, 4, 0) (as does stopping after one sweep);
# one that takes min instead of max gives (0, 0, 0).
HAND_R = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 4.0], [0.0, 0.0, 0.0]])
HAND_V = np.array([[0.25, 0.5, 0.5], [0.5, 0.25, 0.5], [0.0, 0.0, 0.0]])


def hand_mdp():
    P = np.zeros((3, 2, 3))
    P[0, 0, 2] = P[0, 1, 1] = P[1, 0, 2] = P[1, 1, 0] = 1.0
    P[2, :, 2] = 1.0
    r = np.array([[1.0, 0.0], [4.0, 0.0], [0.0, 0.0]])
    return T.MDP(P, r, np.array([False, False, True]))


def test_hand_example_toolkit_matches_hand_computation():
    mdp = hand_mdp()
    wp = T.waypoint_matrices(mdp, 0.5)
    np.testing.assert_array_equal(wp.R, HAND_R)
    np.testing.assert_array_equal(wp.V, HAND_V)
    np.testing.assert_allclose(T.optimal_value(mdp, 0.5), [2.0, 4.0, 0.0], rtol=0, atol=1e-12)


@solvers
def test_hand_example_eq3(solver):
    v = solve(HAND_R, HAND_V, solver=solver, tol=1e-12)
    np.testing.assert_allclose(v, [2.0, 4.0, 0.0], rtol=0, atol=1e-12)
    # the plan A -> B -> C executed in the MDP is worth exactly 2 as well
    choice = np.argmax(HAND_R + HAND_V * v, axis=1)
    assert list(choice[:2]) == [1, 2]
    x = T.plan_execution_value(hand_mdp(), T.waypoint_matrices(hand_mdp(), 0.5).policies,
                               choice, 0.5)
    np.testing.assert_allclose(x, [2.0, 4.0, 0.0], rtol=0, atol=1e-12)


# Eq. 7 on the same example with the target R'[B, C] = 1/4 (all other targets = online):
# from B the online scores are (v(A)/2, v(B)/4, 4): C is selected, and evaluated with the
# min: v(B) = min(4, 1/4) + 1/2 * 0 = 1/4. From A the online scores are
# (v(A)/4, 0 + v(B)/2 = 1/8, 1): C is selected, v(A) = 1. Fixed point v = (1, 1/4, 0):
# from v = 0, sweep 1 gives (1, 1/4, 0), sweep 2 the same.
# A (wrong) "max over the min-ed values" would give v(B) = max(1/4, v(A)/2) = 1/2, and
# ignoring the targets gives Eq. 3's (2, 4, 0).
#
# solver="policy" documents a different rule: solve Eq. 3 on the online (R, V) (selection
# A -> B, B -> C, see above), then evaluate that selection once with the min:
# v(B) = 1/4 + 1/2 * 0 = 1/4, v(A) = 0 + 1/2 * 1/4 = 1/8. So v = (1/8, 1/4, 0): not the
# fixed point of Eq. 7.
HAND_EQ7 = {"iterate": [1.0, 0.25, 0.0], "policy": [0.125, 0.25, 0.0]}


@solvers
def test_hand_example_eq7(solver):
    Rt = HAND_R.copy()
    Rt[1, 2] = 0.25
    v = solve(HAND_R, HAND_V, Rt, HAND_V, solver=solver, tol=1e-12)
    np.testing.assert_allclose(v, HAND_EQ7[solver], rtol=0, atol=1e-12)
    # and with V'[A, B] = 0 the Eq. 7 fixed point does not change (B is never selected from
    # A there), while the policy rule's A -> B segment is now worth 0
    Vt = HAND_V.copy()
    Vt[0, 1] = 0.0
    expected = [0.0, 0.25, 0.0] if solver == "policy" else [1.0, 0.25, 0.0]
    np.testing.assert_allclose(solve(HAND_R, HAND_V, Rt, Vt, solver=solver, tol=1e-12),
                               expected, rtol=0, atol=1e-12)


@settings(max_examples=100, **SETTINGS)
@given(seed=seeds, n=st.integers(1, 7))
def test_policy_solver_targets_evaluate_the_eq3_selection(seed, n):
    """solver="policy" with targets (its docstring): the selection c that solves Eq. 3 on
    the online (R, V), evaluated exactly with min(R, R'), min(V, V'):
    v = R~[i, c_i] + V~[i, c_i] v[c_i]. Continuous random matrices (no ties)."""
    rng = np.random.default_rng(seed)
    R, V = rng.normal(size=(n, n)), rng.uniform(0, 0.95, (n, n))
    Rt, Vt = R + rng.normal(0, 0.5, (n, n)), np.clip(V + rng.normal(0, 0.1, (n, n)), 0, 0.95)
    with strict():
        v = solve(R, V, Rt, Vt, solver="policy")
    _, c = T.exact_waypoint_value(R, V)
    rows = np.arange(n)
    M = np.eye(n)
    M[rows, c] -= np.minimum(V, Vt)[rows, c]
    np.testing.assert_allclose(v, np.linalg.solve(M, np.minimum(R, Rt)[rows, c]),
                               rtol=1e-9, atol=1e-12)


# ---- beyond the paper: R_g bounds from the reward range, usable pairs ------------------

@settings(max_examples=40, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals,
       lo=st.floats(-2.0, 1.0), width=st.floats(0.0, 3.0), random_policies=st.booleans())
def test_reward_bounds_hold_for_tabular_goal_values(seed, S, A, gamma, n_terminal, lo, width,
                                                    random_policies):
    """planner.reward_bounds(V, r_lo, r_hi, gamma) brackets the exact R_g(s) of every
    (s, g) with s non-terminal (its derivation assumes the segment lasts >= 1 step),
    for rewards in [r_lo, r_hi] and any goal policies."""
    rng = np.random.default_rng(seed)
    hi = lo + width
    mdp = T.random_stochastic_mdp(rng, S, A, n_terminal, reward_range=(lo, hi))
    pols = rng.integers(0, A, size=(S, S)) if random_policies else None
    wp = T.waypoint_matrices(mdp, gamma, policies=pols)
    live = ~mdp.terminal
    lower, upper = planner.reward_bounds(wp.V[live], lo, hi, gamma)
    scale = 1e-9 * (1 + max(abs(lo), abs(hi)) / (1 - gamma))
    assert np.all(wp.R[live] <= upper + scale)
    assert np.all(wp.R[live] >= lower - scale)


@settings(max_examples=40, **SETTINGS)
@given(RV=square_matrices(), data=st.data())
def test_usable_pairs_restrict_the_max(RV, data):
    """usable restricts the max: all pairs usable changes nothing; the value equals Eq. 3
    on the usable pairs alone (the others given R = -big, V = 0, which never win while a
    row has a usable pair); a row with no usable pair keeps all of its pairs."""
    R, V = RV
    n = len(R)
    usable = np.array(data.draw(hnp.arrays(bool, (n, n))))
    usable[0] = False  # row 0 has no usable pair: it keeps all of them
    base = solve(R, V, tol=1e-12, max_iters=100_000)
    np.testing.assert_allclose(solve(R, V, usable=np.ones((n, n), bool), tol=1e-12,
                                     max_iters=100_000), base, rtol=0, atol=1e-12)
    kept = usable | ~usable.any(axis=1, keepdims=True)
    v = solve(R, V, usable=usable, tol=1e-12, max_iters=100_000)
    big = 1e6 * (1 + np.abs(R).max())
    expected = solve(np.where(kept, R, -big), np.where(kept, V, 0.0), tol=1e-12,
                     max_iters=100_000)
    np.testing.assert_allclose(v, expected, rtol=1e-9, atol=1e-9)
    assert np.all(v <= base + 1e-9)


@pytest.mark.parametrize("clipped, plan", [
    (True, {}), (True, dict(bounds=True)), (True, dict(bounds=True, max_segment=3)),
    (True, dict(bounds=True, max_segment=3, solver="policy")), (False, {}),
    (True, dict(pessimistic=True)), (True, dict(pessimistic=True, bounds=True, max_segment=3))])
def test_planner_shares_one_preplan_between_variants(clipped, plan):
    """Planner(plan=variant, preplanned=pair_values(W, W)) plans exactly as the variant
    computing its own pair values, and leaves the shared pre-plan unchanged; with the
    bounds no planned value exceeds r_hi / (1 - gamma)."""
    from gcplan import Agent, AgentConfig

    rng = np.random.default_rng(0)
    agent = Agent(3, 2, AgentConfig(hidden=(16, 16), clipped=clipped), rng)
    W = rng.standard_normal((30, 3)).astype(np.float32)
    plan = planner.PlanConfig(**plan)
    shared = planner.pair_values(agent, W, W, targets=clipped)
    before = {k: x.copy() for k, x in shared.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        own = planner.Planner(agent, W, (0.0, 1.0), plan)
        reused = planner.Planner(agent, W, (0.0, 1.0), plan, preplanned=shared)
    np.testing.assert_array_equal(reused.v, own.v)
    for k in shared:
        np.testing.assert_array_equal(shared[k], before[k])
    s = rng.standard_normal(3).astype(np.float32)
    assert reused.act(s) == own.act(s) and reused.value(s) == own.value(s)
    if plan.bounds:
        assert np.all(own.v <= 1.0 / (1.0 - agent.cfg.gamma) + 1e-6)


@settings(max_examples=20, **SETTINGS)
@given(seed=seeds, plan=st.sampled_from([{}, dict(bounds=True, max_segment=3, pessimistic=True),
                                         dict(bounds=True, max_segment=3, solver="policy")]),
       n_terminal=st.integers(1, 5))
def test_terminal_waypoints_are_absorbing_and_worth_zero(seed, plan, n_terminal):
    """Planner(terminal=mask): the marked waypoints' rows of the pre-plan are V = R = 0
    (and V', R'), so the DP values them at exactly 0 and plans as on a pre-plan zeroed by
    hand; from a state, a segment into a terminal waypoint is worth its R_w(s) alone.
    A mask of the wrong length is refused."""
    from gcplan import Agent, AgentConfig

    rng = np.random.default_rng(seed)
    agent = Agent(3, 2, AgentConfig(hidden=(16, 16)), rng)
    W = rng.standard_normal((12, 3)).astype(np.float32)
    terminal = np.zeros(len(W), bool)
    terminal[rng.choice(len(W), n_terminal, replace=False)] = True
    plan = planner.PlanConfig(**plan)
    shared = planner.pair_values(agent, W, W, targets=True)
    zeroed = {k: x.copy() for k, x in shared.items()}
    for k in ("V", "R", "V_target", "R_target"):
        zeroed[k][terminal] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        marked = planner.Planner(agent, W, (-1.0, 1.0), plan, preplanned=shared, terminal=terminal)
        by_hand = planner.Planner(agent, W, (-1.0, 1.0), plan, preplanned=zeroed)
        unmarked = planner.Planner(agent, W, (-1.0, 1.0), plan, preplanned=shared)
    assert np.all(marked.v[terminal] == 0.0)
    np.testing.assert_array_equal(marked.v, by_hand.v)
    assert np.all(unmarked.v[terminal] != 0.0)  # the networks alone do not know they end
    s = rng.standard_normal(3).astype(np.float32)
    j, value, pv = marked.next_waypoint(s, evaluate=True)
    assert marked.act(s) == by_hand.act(s) and value == by_hand.value(s)
    if terminal[j] and not plan.pessimistic:
        assert value == pytest.approx(float(pv["R"][0, j]), abs=1e-6)
    with pytest.raises(ValueError, match="terminal must mark each of the 12 waypoints"):
        planner.Planner(agent, W, (-1.0, 1.0), plan, preplanned=shared, terminal=terminal[:-1])


@settings(max_examples=100, **SETTINGS)
@given(RV=square_matrices(), data=st.data(), restrict=st.booleans())
def test_pessimistic_ensemble_of_two(RV, data, restrict):
    """pessimistic: the fixed point of v[i] = max_j min(R, R') + min(V v, V' v)[i, j]
    (checked by its residual); it converges, it is at most Eq. 3 on the online values
    alone (each backup is at most the online one), with usable pairs too, and for
    rewards >= 0 at least the Eq. 7 value of the plan the online values select
    (solver="policy": that plan evaluated with min(R, R') + min(V, V') v, which is the
    pessimistic backup when v >= 0, so the max over all plans is at least as high)."""
    R, V = RV
    Rt = R - data.draw(hnp.arrays(np.float64, R.shape, elements=st.floats(-1.0, 3.0)))
    Vt = np.clip(V - data.draw(hnp.arrays(np.float64, R.shape, elements=st.floats(-0.2, 0.5))),
                 0.0, 0.95)
    E = np.array(data.draw(hnp.arrays(bool, R.shape))) if restrict else None
    kw = dict(usable=E, tol=1e-12, max_iters=100_000)
    with strict():
        v = solve(R, V, Rt, Vt, pessimistic=True, **kw)
        online = solve(R, V, **kw)
    keep = np.ones(R.shape, bool) if E is None else planner.usable_pairs(E)
    backup = np.where(keep, np.minimum(R, Rt) + np.minimum(V * v, Vt * v), -np.inf).max(axis=1)
    np.testing.assert_allclose(v, backup, rtol=0, atol=1e-9)
    assert np.all(v <= online + 1e-8)
    if R.min() >= 0 and Rt.min() >= 0:
        with strict():
            online_plan = solve(R, V, Rt, Vt, solver="policy", **kw)
        assert np.all(v >= online_plan - 1e-8)


@settings(max_examples=100, **SETTINGS)
@given(data=st.data(), n=st.integers(1, 70), m=st.integers(1, 6), restrict=st.booleans())
def test_pessimistic_backup_is_the_lowest_member_bit_for_bit(data, n, m, restrict):
    """The pessimistic backup as one backup, R_low + V_b v with V_b = min(V, V') where
    v[j] >= 0 and max(V, V') where v[j] < 0, selects and evaluates exactly (bit for bit)
    as the ensemble min(R_low + V v, R_low + V' v) written out, for float32 pair values
    and float64 values of either sign (n > 64 rows crosses a row block of the selection)."""
    rewards = st.floats(-50.0, 50.0, width=32)
    discounts = st.floats(0.0, float(np.float32(0.99)), width=32)
    R, Rt = (data.draw(hnp.arrays(np.float32, (n, m), elements=rewards)) for _ in range(2))
    V, Vt = (data.draw(hnp.arrays(np.float32, (n, m), elements=discounts)) for _ in range(2))
    v = data.draw(hnp.arrays(np.float64, m, elements=st.floats(-100.0, 100.0)))
    E = np.array(data.draw(hnp.arrays(bool, (n, m)))) if restrict else None
    select, evaluate = planner.backups(R, V, Rt, Vt, pessimistic=True, usable=E)
    best, value = planner.plan_step(select, evaluate, v)
    R_low = np.minimum(R, Rt)
    ensemble = np.minimum(V * v + R_low, Vt * v + R_low)
    usable = np.ones((n, m), bool) if E is None else planner.usable_pairs(E)
    np.testing.assert_array_equal(best, np.argmax(np.where(usable, ensemble, -np.inf), axis=1))
    np.testing.assert_array_equal(value, ensemble[np.arange(n), best])


def test_pessimistic_needs_targets():
    R, V = np.ones((2, 2)), np.full((2, 2), 0.5)
    for solver in SOLVERS:
        with pytest.raises(ValueError, match="pessimistic"):
            planner.solve(R, V, pessimistic=True, solver=solver)


# ---- the networks run only where the result can depend on them --------------------------

def spread_agent(seed=0, critics=1):
    """A small agent, built deterministically, whose V = max_a Q spreads across the cut-off
    gamma^20 (rows with no usable pair, rows with exactly one) and whose target networks
    differ from the online ones (an ensemble's members differ by their initialisation).
    Layers 64 wide: BLAS rounds one row (gemv) otherwise."""
    from gcplan import Agent, AgentConfig

    rng = np.random.default_rng(seed)
    agent = Agent(4, 2, AgentConfig(hidden=(64, 64), critics=critics), rng)
    for td in agent.Qs + agent.Rs:
        td.target.flat += rng.normal(0, 0.05, td.target.flat.shape).astype(np.float32)
    for td in agent.Qs:  # the lowest of three members lies lower: a larger shift spreads it
        for net in (td.online, td.target):
            net.params[-1][...] += 0.65 if critics == 1 else 0.8
    W = (rng.standard_normal((50, 4)) * [1, 1, 0.2, 1]).astype(np.float32)
    return agent, W


def test_pair_values_of_an_ensemble_are_its_members_lowest():
    """With critics: a = pi_g, greedy on the members' mean Q; each of V, R, V', R' the
    members' lowest value at a (V and V' then clipped to [0, gamma])."""
    agent, W = spread_agent(critics=3)
    pv = planner.pair_values(agent, W, W)
    x = np.concatenate([np.repeat(W, len(W), axis=0), np.tile(W, (len(W), 1))], axis=1)
    outs = {name: np.array([net(x) for net in nets]) for name, nets in (
        ("V", [m.online for m in agent.Qs]), ("V_target", [m.target for m in agent.Qs]),
        ("R", [m.online for m in agent.Rs]), ("R_target", [m.target for m in agent.Rs]))}
    a = np.argmax(outs["V"].mean(axis=0), axis=1)
    np.testing.assert_array_equal(pv["a"].ravel(), a)
    assert np.any(a != np.argmax(outs["V"][0], axis=1))
    rows = np.arange(len(a))
    for name, out in outs.items():
        want = out[:, rows, a].min(axis=0)
        want = np.clip(want, 0, agent.cfg.gamma) if name.startswith("V") else want
        np.testing.assert_allclose(pv[name].ravel(), want, rtol=1e-6, atol=1e-7, err_msg=name)
        assert np.any(out[0, rows, a] > want + 1e-3)  # the min is not member 0's


def pair_inputs(S, G):
    """The rows concat(s_i, g_j) of pair_values, pair (i, j) at row i len(G) + j."""
    return np.concatenate([np.repeat(S, len(G), axis=0), np.tile(G, (len(S), 1))], axis=1)


@settings(max_examples=30, **SETTINGS)
@given(data=st.data(), critics=st.sampled_from([1, 3]), n=st.integers(1, 300))
def test_forward_rows_is_the_network_within_float32_rounding(data, critics, n):
    """_forward_rows(nets, x, rows) is net(x) on the rows, within twice the bound of
    float32 rounding in any summation order (tests/rounding.py: the gathered rows go
    through BLAS in another shape, which some kernels round differently), and NaN
    elsewhere; any rows, none and a single one included."""
    agent, W = spread_agent(critics=critics)
    x = pair_inputs(W[:n // 50 + 1], W)[:n]
    rows = np.array(data.draw(hnp.arrays(bool, len(x))))
    nets = [m.online for m in agent.Rs] + [m.target for m in agent.Qs]
    for net, got in zip(nets, planner._forward_rows(nets, x, rows)):
        want, bound = net(x), 2 * forward_error_bound(net, x)
        assert np.all(np.isnan(got[~rows]))
        assert np.all(np.abs(got[rows] - want[rows]) <= bound[rows])


@pytest.mark.parametrize("critics", [1, 3])
@pytest.mark.parametrize("chunk_pairs", [4096, 128, 7])
def test_pair_values_with_trust_are_the_all_pairs_values_where_usable(chunk_pairs, critics):
    """pair_values(cutoff=t) marks usable = usable_pairs(V >= t); there a, V (from Q, run on
    every pair in both: the same arrays) are bit for bit those of all pairs, and R, V', R'
    (run on the usable rows alone) agree within float32 rounding: the members' largest
    bound of tests/rounding.py at the pair's action (the min over members, the clip and
    the bounds' projection are 1-Lipschitz). Elsewhere R, V', R' are NaN. Chunks of any
    size, one usable pair in a chunk included."""
    agent, W = spread_agent(critics=critics)
    full = planner.pair_values(agent, W, W, chunk_pairs=chunk_pairs)
    t = agent.cfg.gamma ** 20
    part = planner.pair_values(agent, W, W, chunk_pairs=chunk_pairs, cutoff=t)
    usable = planner.usable_pairs(full["V"] >= t)
    np.testing.assert_array_equal(part["usable"], usable)
    above = (full["V"] >= t).sum(axis=1)
    assert usable.mean() < 0.7 and np.any(above == 0) and np.any(above == 1)
    for k in ("a", "V"):
        np.testing.assert_array_equal(part[k], full[k])
    x, a = pair_inputs(W, W), full["a"].ravel()
    for k, nets in (("R", [m.online for m in agent.Rs]), ("V_target", [m.target for m in agent.Qs]),
                    ("R_target", [m.target for m in agent.Rs])):
        bound = np.max([2 * forward_error_bound(net, x)[np.arange(len(a)), a] for net in nets], axis=0)
        err = np.abs(part[k] - full[k])[usable]
        assert np.all(err <= bound.reshape(usable.shape)[usable]), k
        assert np.all(np.isnan(part[k][~usable]))


@pytest.mark.parametrize("critics", [1, 3])
def test_planner_on_usable_pairs_acts_bit_for_bit_as_on_all_pairs(critics, monkeypatch):
    """Every planner variant of run.PLANNERS, with R, Q', R' run on the usable pairs only,
    pre-plans the same v and, on every state of an episode, picks the same action and
    estimates the same value, bit for bit, as with every network on every pair (one
    agent, and an ensemble of three). The arithmetic is the all-pairs one in both
    (`same_shape_forward_rows`), so this checks the logic: which pairs are computed,
    usable and read; the rounding of the gathered rows is the test above's."""
    import gymnasium as gym
    from run import PLANNERS

    monkeypatch.setattr(planner, "_forward_rows", same_shape_forward_rows)
    agent, W = spread_agent(critics=critics)
    env = gym.make("CartPole-v1")
    delta = np.array([0.01, 0.1, 0.01, 0.15], np.float32)  # CartPole's scale, about
    for name in PLANNERS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            fast = planner.make_planner(agent, W, (1.0, 1.0), PLANNERS[name], delta=delta)
            ref = planner.make_planner(agent, W, (1.0, 1.0), PLANNERS[name], all_pairs=True,
                                       delta=delta)
        np.testing.assert_array_equal(fast.v, ref.v)
        assert fast.info == ref.info
        s, done, steps = env.reset(seed=3)[0], False, 0
        while not done:
            a = ref.act(s)
            assert fast.act(s) == a and fast.value(s) == ref.value(s), (name, steps)
            s, _, terminated, truncated, _ = env.step(a)
            done, steps = terminated or truncated, steps + 1
        assert steps >= 8


def plain_value_iteration(select, evaluate, tol, max_iters):
    """The iteration of `solve` written out, every pair swept: v = 0; v <- plan_step's
    backup until no entry changes by more than tol."""
    v, change = np.zeros(len(select[0])), np.inf
    for it in range(1, max_iters + 1):
        v_new = planner.plan_step(select, evaluate, v)[1]
        change, v = float(np.max(np.abs(v_new - v))), v_new
        if change <= tol:
            return v, {"iterations": it, "converged": True, "change": change}
    return v, {"iterations": max_iters, "converged": False, "change": change}


@settings(max_examples=150, **SETTINGS)
@given(data=st.data(), n=st.integers(1, 80), targets=st.booleans(), restrict=st.booleans(),
       r_lo=st.sampled_from([-50.0, 0.0]), v_hi=st.sampled_from([0.5, 0.9, 0.99]),
       dtype=st.sampled_from([np.float32, np.float64]))
def test_value_iteration_on_candidate_pairs_is_the_plain_iteration(
        data, n, targets, restrict, r_lo, v_hi, dtype):
    """The iteration of Eq. 3 and of the pessimistic backup sweeps only the pairs that can
    still be selected (action elimination); its iterates, iteration count and last
    change are exactly (==) those of the iteration over every pair, with rewards of
    either sign (iterates that rise, fall, or both), usable pairs, discounts up to 0.99
    and float32 or float64 pair values (n > 64 crosses a row block)."""
    rewards = st.floats(r_lo, 50.0, width=32)
    discounts = st.floats(0.0, float(np.float32(v_hi)), width=32)
    R, Rt = (data.draw(hnp.arrays(dtype, (n, n), elements=rewards)) for _ in range(2))
    V, Vt = (data.draw(hnp.arrays(dtype, (n, n), elements=discounts)) for _ in range(2))
    E = np.array(data.draw(hnp.arrays(bool, (n, n)))) if restrict else None
    select, evaluate = planner.backups(R, V, *((Rt, Vt) if targets else (None, None)),
                                       pessimistic=targets, usable=E)
    assert evaluate is select  # the contractions, which the elimination needs
    v, info = planner._value_iteration(select, evaluate, 1e-6, 5000)
    v_ref, info_ref = plain_value_iteration(select, evaluate, 1e-6, 5000)
    np.testing.assert_array_equal(v, v_ref)
    assert info == info_ref


def test_action_elimination_keeps_few_pairs_near_the_fixed_point():
    """Near the fixed point the candidate pairs are few (here below 2% of 300^2), and
    they hold every row's best pair there."""
    rng = np.random.default_rng(3)
    n = 300
    R, V = rng.uniform(0.0, 1.0, (n, n)), rng.uniform(0.0, 0.99, (n, n))
    select, evaluate = planner.backups(R, V)
    v, _ = planner._value_iteration(select, evaluate, 1e-9, 10_000)
    change = float(np.max(np.abs(planner.plan_step(select, evaluate, v)[1] - v)))
    rows, cols, starts, _ = planner._candidates(select, None, v, 0.99 / 0.01 * change, 1)
    assert len(cols) < 0.02 * n * n and np.array_equal(starts, np.searchsorted(rows, np.arange(n)))
    best = planner.plan_step(select, evaluate, v)[0]
    assert set(zip(range(n), best)) <= set(zip(rows, cols))


# ---- policy iteration of the pessimistic backup ------------------------------------------

@settings(max_examples=100, **SETTINGS)
@given(RV=square_matrices(), data=st.data(), restrict=st.booleans())
def test_pessimistic_policy_iteration_reaches_the_iterations_fixed_point(RV, data, restrict):
    """solver="policy" with `pessimistic` (rewards of both signs, so v of both signs, and
    usable pairs): the fixed point the iteration converges to, within the tolerance, with
    converged (no warning). How few rounds it needs is
    `test_pessimistic_policy_iteration_needs_few_backups`: where the iteration stops after a
    sweep or two (values below tol), a sign change of v can cost policy iteration a round more."""
    R, V = RV
    Rt = R - data.draw(hnp.arrays(np.float64, R.shape, elements=st.floats(-1.0, 3.0)))
    Vt = np.clip(V - data.draw(hnp.arrays(np.float64, R.shape, elements=st.floats(-0.2, 0.5))),
                 0.0, 0.95)
    E = np.array(data.draw(hnp.arrays(bool, R.shape))) if restrict else None
    kw = dict(usable=E, pessimistic=True, tol=1e-12, max_iters=100_000, return_info=True)
    with strict():
        v_it, it = solve(R, V, Rt, Vt, solver="iterate", **kw)
        v_pi, pi = solve(R, V, Rt, Vt, solver="policy", **kw)
    gmax = max(float(np.max(V)), float(np.max(Vt)))
    np.testing.assert_allclose(v_pi, v_it, rtol=0, atol=2 * gmax / (1 - gmax) * 1e-12 + 1e-9)
    assert pi["converged"]


@settings(max_examples=60, **SETTINGS)
@given(seed=seeds, S=n_states, A=n_actions, gamma=gammas, n_terminal=n_terminals)
def test_pessimistic_policy_iteration_is_exact_on_tabular_values(seed, S, A, gamma, n_terminal):
    """With targets equal to the online values the pessimistic backup is Eq. 3, and policy
    iteration gives V* on a deterministic MDP with W = S (see test 1)."""
    mdp = T.random_deterministic_mdp(seed, S, min(A, S), n_terminal)
    wp = T.waypoint_matrices(mdp, gamma)
    with strict():
        v = solve(wp.R, wp.V, wp.R, wp.V, solver="policy", pessimistic=True)
    np.testing.assert_allclose(v, T.optimal_value(mdp, gamma), rtol=1e-9, atol=1e-9)


def test_pessimistic_policy_iteration_needs_few_backups():
    """N = 300 random pairs with a discount near 1: policy iteration takes a few dozen
    solves where the iteration takes hundreds of sweeps, to the same values."""
    rng = np.random.default_rng(1)
    n = 300
    R = rng.uniform(0.0, 1.0, (n, n))
    V = rng.uniform(0.9, 0.99, (n, n))
    Rt, Vt = R - rng.uniform(0, 0.5, (n, n)), np.clip(V - rng.uniform(0, 0.05, (n, n)), 0, 0.99)
    kw = dict(pessimistic=True, tol=1e-9, return_info=True, max_iters=10_000)
    with strict():
        v_it, it = solve(R, V, Rt, Vt, **kw)
        v_pi, pi = solve(R, V, Rt, Vt, solver="policy", **kw)
    np.testing.assert_allclose(v_pi, v_it, rtol=0, atol=1e-6)
    assert pi["iterations"] <= 30 < 300 <= it["iterations"]


def assert_preplan_solved_on_its_usable_pairs(p, W):
    """The pre-plan of the pessimistic planner p is the DP solved on its own usable pairs
    of W x W, R projected onto its bounds."""
    projected = p.pairs(W, True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        v = planner.solve(projected["R"], projected["V"], projected["R_target"],
                          projected["V_target"], usable=p.usable(projected), pessimistic=True)
    np.testing.assert_array_equal(p.v, v)


@settings(max_examples=40, **SETTINGS)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 60))
def test_k_nearest_keeps_the_k_closest_usable_pairs_of_each_row(seed, k):
    """k_nearest keeps, of each row's usable pairs (V >= gamma^k_max, or all of a row with
    none), exactly those whose V is at least the row's k-th largest: the k of largest V
    (more only on ties, all where fewer are usable); the pre-plan solves on those edges,
    and k >= N changes nothing."""
    agent, W = spread_agent(seed % 4)
    base = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.Planner(agent, W, (1.0, 1.0), replace(base, k_nearest=k))
        full = planner.Planner(agent, W, (1.0, 1.0), replace(base, k_nearest=len(W)))
        plain = planner.Planner(agent, W, (1.0, 1.0), base)
    pv = planner.pair_values(agent, W, W, cutoff=agent.cfg.gamma ** 20)
    usable, kept = pv["usable"], p.usable(pv)
    assert np.all(kept <= usable)
    for row_usable, row_kept, V in zip(usable, kept, pv["V"]):
        n = min(k, row_usable.sum())
        assert row_kept.sum() >= n
        if row_kept.sum() > 0 and (~row_kept & row_usable).any():
            assert V[row_kept].min() >= V[~row_kept & row_usable].max()  # the nearest kept
        top = np.sort(V[row_usable])[::-1][:n]
        np.testing.assert_array_equal(np.sort(V[row_kept])[::-1][:n], top)
        assert row_kept.sum() == (V[row_usable] >= top[-1]).sum()  # more only on ties
    np.testing.assert_array_equal(full.v, plain.v)
    assert_preplan_solved_on_its_usable_pairs(p, W)



@settings(max_examples=60, **SETTINGS)
@given(seed=st.integers(0, 3), data=st.data())
def test_near_fallback_keeps_a_row_without_usable_pairs_within_k_max_of_its_nearest(seed, data):
    """near_fallback changes only the rows with no pair at V >= gamma^k_max: there it keeps
    exactly the pairs whose predicted steps log_gamma V are at most k_max more than the
    row's nearest (V >= gamma^k_max max_j V), never none, where the default keeps every
    pair; the pre-plan solves on those edges. On random V (steps 1-80, k_max 1-30) and on
    the pair values of a small agent whose rows spread across the cut-off."""
    agent, W = spread_agent(seed)
    k_max = data.draw(st.integers(1, 30), label="k_max")
    base = planner.PlanConfig(bounds=True, max_segment=k_max, pessimistic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        near = planner.Planner(agent, W, (1.0, 1.0), replace(base, near_fallback=True))
    steps = data.draw(hnp.arrays(np.float64, (12, 9), elements=st.floats(1, 80)), label="steps")
    cutoff = agent.cfg.gamma ** k_max
    for V in (agent.cfg.gamma ** steps.astype(np.float32),
              planner.pair_values(agent, W, W)["V"]):
        kept, plain = near.usable({"V": V}), planner.usable_pairs(V >= cutoff)
        has = (V >= cutoff).any(axis=1)
        np.testing.assert_array_equal(kept[has], plain[has])
        assert kept.any(axis=1).all() and np.all(kept <= plain)
        for row, k in zip(V[~has], kept[~has]):
            assert k[np.argmax(row)] and np.array_equal(k, row >= cutoff * row.max())
    assert_preplan_solved_on_its_usable_pairs(near, W)


@settings(max_examples=60, **SETTINGS)
@given(seed=st.integers(0, 3), data=st.data())
def test_min_segment_keeps_the_usable_pairs_at_least_k_min_steps_away(seed, data):
    """min_segment keeps, of each row's usable pairs (V >= gamma^k_max, or all of a row with
    none), exactly those predicted k_min or more steps away, V <= gamma^k_min; a row with
    none of them keeps its usable pairs unchanged. So a waypoint is its own next (V_w(w)
    clipped to gamma, one step) only where nothing else is usable, and the pre-plan solves
    on those edges. On random V (steps 1-80, k_max 2-30, k_min 2-k_max; a diagonal of one
    step) and on the pair values of a small agent whose rows spread across the cut-off."""
    agent, W = spread_agent(seed)
    gamma = agent.cfg.gamma
    k_max = data.draw(st.integers(2, 30), label="k_max")
    k_min = data.draw(st.integers(2, k_max), label="k_min")
    base = planner.PlanConfig(bounds=True, max_segment=k_max, pessimistic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        far = planner.Planner(agent, W, (1.0, 1.0), replace(base, min_segment=k_min))
        plain_planner = planner.Planner(agent, W, (1.0, 1.0), base)
    steps = data.draw(hnp.arrays(np.float64, (12, 12), elements=st.floats(1, 80)), label="steps")
    np.fill_diagonal(steps, 1.0)
    one_step_diagonal = gamma ** steps.astype(np.float32)
    for V in (one_step_diagonal, planner.pair_values(agent, W, W)["V"]):
        kept, plain = far.usable({"V": V}), plain_planner.usable({"V": V})
        far_enough = plain & (V <= far.plan.floor(gamma))
        has = far_enough.any(axis=1)
        np.testing.assert_array_equal(kept[has], far_enough[has])
        np.testing.assert_array_equal(kept[~has], plain[~has])
        assert kept.any(axis=1).all() and np.all(kept <= plain)
        if V is one_step_diagonal:  # no waypoint its own next where another is usable
            assert not np.any(np.diag(kept) & has)
    assert_preplan_solved_on_its_usable_pairs(far, W)


def test_min_segment_values_a_self_loop_by_the_segments_that_leave():
    """The case min_segment is for, by hand: a waypoint predicted to reach itself in one step
    (V = gamma, R = 1, CartPole's reward) is valued 1 / (1 - gamma) by its own pair, the
    most any plan can earn; with min_segment = 2 its value comes from the segments that
    leave it, here one to a waypoint 5 steps away valued at a fall (V = 0 after it)."""
    from gcplan import Agent, AgentConfig

    gamma = 0.99
    V = np.array([[gamma, gamma ** 5], [0.0, 0.0]], np.float32)
    R = np.array([[1.0, (1 - gamma ** 5) / (1 - gamma)], [1.0, 1.0]], np.float32)
    agent = Agent(1, 2, AgentConfig(gamma=gamma, hidden=(8,)), np.random.default_rng(0))
    base = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True)
    values = {}
    for k_min in (None, 2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            p = planner.Planner(agent, np.zeros((2, 1)), (1.0, 1.0), replace(base, min_segment=k_min))
        values[k_min] = planner.solve(R, V, R, V, usable=p.usable({"V": V}), pessimistic=True,
                                      tol=1e-10, max_iters=100_000)
    np.testing.assert_allclose(values[None][0], 1 / (1 - gamma), rtol=1e-6)
    np.testing.assert_allclose(values[2], [(1 - gamma ** 5) / (1 - gamma) + gamma ** 5, 1.0],
                               rtol=1e-6)


@settings(max_examples=30, **SETTINGS)
@given(seed=st.integers(0, 3), k_max=st.integers(5, 40),
       reward_range=st.sampled_from([(1.0, 1.0), (-1.0, -1.0), (-1.0, 2.0)]),
       n_terminal=st.integers(0, 3), rng_seed=st.integers(0, 2**32 - 1))
def test_dead_ends_are_the_waypoints_without_a_usable_pair_valued_at_the_lowest_return(
        seed, k_max, reward_range, n_terminal, rng_seed):
    """dead_ends: exactly the waypoints whose rows have no pair at V >= gamma^k_max (terminal
    waypoints aside, which stay absorbing at 0) are valued at the lowest return the reward
    range allows from a state that is not terminal (r_lo if r_lo > 0, else r_lo / (1 - gamma)),
    and the DP plans as on the pre-plan with their rows set by hand to V = V' = 0 and
    R = R' = that lowest return; no other waypoint's row changes. A waypoint pair with a
    """
    agent, W = spread_agent(seed)
    base = planner.PlanConfig(bounds=True, max_segment=k_max, pessimistic=True)
    terminal = np.zeros(len(W), bool)
    terminal[np.random.default_rng(rng_seed).choice(len(W), n_terminal, replace=False)] = True
    shared = planner.pair_values(agent, W, W, targets=True)
    r_lo = reward_range[0]
    lowest = r_lo if r_lo > 0 else r_lo / (1 - agent.cfg.gamma)
    dead = ~(shared["V"] >= agent.cfg.gamma ** k_max).any(axis=1) & ~terminal
    by_hand = {k: x.copy() for k, x in shared.items()}
    for k, value in (("V", 0.0), ("V_target", 0.0), ("R", lowest), ("R_target", lowest)):
        by_hand[k][dead] = value
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.Planner(agent, W, reward_range, replace(base, dead_ends=True),
                            preplanned=shared, terminal=terminal)
        hand = planner.Planner(agent, W, reward_range, base, preplanned=by_hand, terminal=terminal)
    np.testing.assert_array_equal(p.dead, dead)
    np.testing.assert_allclose(p.v[dead], lowest, rtol=0, atol=1e-9)
    assert np.all(p.v[terminal] == 0.0)
    np.testing.assert_array_equal(p.v, hand.v)
    s = W[0] + np.float32(0.01)
    assert p.act(s) == hand.act(s) and p.value(s) == hand.value(s)


def test_dead_ends_change_the_plan_of_the_spread_agent():
    """On the small agent with rows across the cut-off, some waypoints are dead ends and
    valuing them at the lowest return lowers their values below the default's (a check
    that the test above is not vacuous on its agents)."""
    agent, W = spread_agent(0)
    base = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.Planner(agent, W, (1.0, 1.0), replace(base, dead_ends=True))
        plain = planner.Planner(agent, W, (1.0, 1.0), base)
    assert 0 < p.dead.sum() < len(W)
    assert np.all(p.v[p.dead] == 1.0) and np.all(plain.v[p.dead] > 1.0)


@pytest.mark.parametrize("plan", [
    planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True),
    planner.PlanConfig(bounds=True, max_segment=20),
    planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True, dead_ends=True)])
def test_the_selection_is_the_dp_argmax_and_selected_its_evaluated_segment(plan):
    """Planner.selection is j*(w) = argmax of the selecting backup at V(w') over the usable
    pairs, and Planner.selected that segment's R and V as the evaluating backup reads them
    (V(w) >= 0 here): at the DP's fixed point V(w) = R + V V(w_j*) within its tolerance.
    Pessimistic: min(R, R'), min(V, V') select and evaluate; Eq. 7: R, V select, the mins
    evaluate."""
    agent, W = spread_agent(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.Planner(agent, W, (1.0, 1.0), plan)
    pv = p.pairs(W, True)
    if plan.dead_ends:
        planner.dead_ends(pv, p.cutoff, p.lowest_return())
    usable = p.usable(pv)
    R_lo, V_lo = np.minimum(pv["R"], pv["R_target"]), np.minimum(pv["V"], pv["V_target"])
    R_sel, V_sel = (R_lo, V_lo) if plan.pessimistic else (pv["R"], pv["V"])
    scores = np.where(usable, R_sel + V_sel * p.v, -np.inf)
    rows = np.arange(len(W))
    assert np.all(p.v >= 0)
    np.testing.assert_array_equal(scores[rows, p.selection], scores.max(axis=1))
    np.testing.assert_array_equal(p.selected[0], R_lo[rows, p.selection])
    np.testing.assert_array_equal(p.selected[1], V_lo[rows, p.selection])
    assert p.info["converged"]
    np.testing.assert_allclose(p.selected[0] + p.selected[1] * p.v[p.selection], p.v, atol=1e-5)


# ---- the cleanup of failed edges while acting (SGM) ---------------------------------------

def stuck(p, s, steps):
    """Act `steps` times from s in a world where nothing moves (no waypoint is ever reached
    unless s already is there); returns, per step, the waypoint pursued (after any cleanup)
    and the cleanups done so far."""
    out = []
    for _ in range(steps):
        p.act(s)
        out.append((p.pursuit.waypoint, p.cleanups))
    return out


@settings(max_examples=20, **SETTINGS)
@given(seed=st.integers(0, 3), state=st.integers(0, 2**32 - 1), m=st.sampled_from([0.5, 1.0, 2.0]))
def test_cleanup_removes_a_pursued_edge_at_its_deadline_and_resolves(seed, state, m):
    """In a world where nothing moves, the waypoint pursued from s is dropped after
    ceil(m log_gamma V_{w_j}(s)) steps: then, and not before, the edge (nearest waypoint,
    w_j) is removed, V(w) is the pre-plan's solve without the removed edges, s plans on
    the edges left (its next waypoint is another one, if it has one left) and the
    deadline starts anew; an edge is removed once; until the first removal it acts as the
    planner without cleanup."""
    agent, W = spread_agent(seed)
    base = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True)
    s = np.random.default_rng(state).standard_normal(4).astype(np.float32) * 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.make_planner(agent, W, (1.0, 1.0), replace(base, deadline_factor=m),
                                 delta=np.full(4, 1e-3))
        plain = planner.make_planner(agent, W, (1.0, 1.0), base)
        pv = planner.pair_values(agent, s[None], W)
        nearest = int(np.argmax(pv["V"][0]))
        log = stuck(p, s, 60)
    assert type(p) is planner.CleanupPlanner and type(plain) is planner.Planner
    first = log[0][0]
    deadline = int(np.ceil(m * np.log(pv["V"][0, first]) / np.log(agent.cfg.gamma)))
    assert first == plain.next_waypoint(s)[0]
    if deadline >= 60:
        assert p.cleanups == 0
        return
    assert [c for _, c in log[:deadline]] == [0] * deadline and log[deadline][1] == 1
    assert p.removed[nearest, first] and p.removed.sum() == p.cleanups
    assert np.all(p.removed[np.arange(len(W)) != nearest] == 0)  # only s's nearest loses edges
    s_usable = planner.pair_values(agent, s[None], W, cutoff=agent.cfg.gamma ** 20)["usable"][0]
    if (s_usable & ~p.removed[nearest]).any():  # else s keeps its last edge
        assert log[deadline][0] != first
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        projected = p.pairs(W, True)
        usable = planner.usable_pairs(projected["V"] >= agent.cfg.gamma ** 20)
        kept = usable & ~p.removed
        left = kept | (usable & ~kept.any(axis=1, keepdims=True))
        v = planner.solve(projected["R"], projected["V"], projected["R_target"],
                          projected["V_target"], usable=left, pessimistic=True)
    np.testing.assert_array_equal(p.v, v)


@settings(max_examples=20, **SETTINGS)
@given(seed=st.integers(0, 3), state=st.integers(0, 2**32 - 1))
def test_commit_follows_the_chosen_waypoint_until_its_deadline(seed, state):
    """With `commit` the waypoint w_j chosen at s_0 is followed, whatever the states that
    come (none reaches it), by pi_{w_j}: no re-planning and no cleanup before its
    deadline ceil(m log_gamma V_{w_j}(s_0)); at the deadline its edge from s_0's nearest
    waypoint is removed and the planner chooses again."""
    agent, W = spread_agent(seed)
    rng = np.random.default_rng(state)
    states = (rng.standard_normal((120, 4)) * 3).astype(np.float32)
    plan = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True,
                              deadline_factor=2.0, commit=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.make_planner(agent, W, (1.0, 1.0), plan, delta=np.full(4, 1e-3))
        p.act(states[0])
        j, nearest, deadline = p.pursuit
        V = planner.pair_values(agent, states[:1], W)["V"][0]
        assert nearest == int(np.argmax(V))
        assert deadline == np.ceil(2.0 * np.log(V[j]) / np.log(agent.cfg.gamma))
        for s in states[1:min(int(deadline), len(states))]:
            assert p.act(s) == int(np.argmax(agent.q_values(s, W[j])[0]))
            assert p.pursuit.waypoint == j and p.cleanups == 0
        if deadline < len(states):
            p.act(states[int(deadline)])
            assert p.cleanups == 1 and p.removed[nearest, j] and p.removed.sum() == 1


def test_cleanup_keeps_a_rows_last_edges_whose_values_exist():
    """A waypoint (or a state) whose usable pairs were all removed keeps them: the pairs
    outside were never evaluated (NaN under the cut-off), so the re-solve and the
    acting must not read them. (Regression: such a row once fell back to every pair, and
    the re-solve refused the NaN of R.)"""
    agent, W = spread_agent(2)
    plan = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True, deadline_factor=2.0)
    every, cutoff = np.arange(len(W)), agent.cfg.gamma ** 20
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.make_planner(agent, W, (1.0, 1.0), plan, delta=np.full(4, 1e-3))
        usable = p.usable(p.preplan)
        np.testing.assert_array_equal(usable, planner.usable_pairs(p.preplan["V"] >= cutoff))
        i = int(np.argmin(usable.sum(axis=1)))  # a row with few usable pairs
        assert usable[i].sum() < len(W) and np.isnan(p.preplan["R"][i][~usable[i]]).all()
        assert p.remove(i, every) == len(W) == p.cleanups  # re-solves: refused NaN R before the fix
        assert p.remove(i, every) == 0 and p.cleanups == len(W)  # each edge is removed once
        np.testing.assert_array_equal(p.usable(p.preplan)[i], usable[i])
        assert np.all(np.isfinite(p.v))
        s = W[i] + 0.01
        pv = p.pairs(s[None], True)
        p.remove(int(np.argmax(pv["V"][0])), every)  # every edge of s's nearest waypoint
        np.testing.assert_array_equal(p.usable(pv), planner.usable_pairs(pv["V"] >= cutoff))
        assert np.isfinite(p.value(s)) and 0 <= p.act(s) < 2


def test_cleanup_leaves_reached_waypoints_and_other_planners_alone():
    """Where every waypoint counts as reached (a huge delta) no edge ever fails: the planner
    with cleanup acts and estimates exactly as the one without; a new episode ends the
    pursuit; without delta the cleanup is refused, and so is a cleanup plan by the planner
    of Algorithm 2 alone (make_planner chooses)."""
    agent, W = spread_agent(1)
    base = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True)
    s = np.full(4, 2.0, np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.make_planner(agent, W, (1.0, 1.0), replace(base, deadline_factor=0.5),
                                 delta=np.full(4, 1e9))
        plain = planner.make_planner(agent, W, (1.0, 1.0), base)
    for _ in range(50):
        assert p.act(s) == plain.act(s) and p.value(s) == plain.value(s)
    assert p.cleanups == 0 and p.pursuit is not None and p.steps == 50
    p.start_episode()
    assert p.pursuit is None and p.steps == 0
    with pytest.raises(ValueError, match="delta"):
        planner.make_planner(agent, W, (1.0, 1.0), replace(base, deadline_factor=2.0))
    with pytest.raises(ValueError, match="CleanupPlanner"):
        planner.Planner(agent, W, (1.0, 1.0), replace(base, deadline_factor=2.0))
    for bad in (0, -1.0, float("inf"), "2"):
        with pytest.raises(ValueError, match="deadline_factor"):
            planner.PlanConfig(deadline_factor=bad)
    with pytest.raises(ValueError, match="commit needs deadline_factor"):
        planner.PlanConfig(commit=True)


# ---- bad input: a clear error, not a traceback or a silent wrong answer ------------------

def test_planner_refuses_bad_waypoints_states_and_agents():
    from gcplan import Agent, AgentConfig

    agent, W = spread_agent()
    for bad in (W[:0], W[:, :3], W[0], np.where(np.eye(50, 4) > 0, np.nan, W)):
        with pytest.raises(ValueError, match="waypoints"):
            planner.Planner(agent, bad)
    dqn = Agent(4, 2, AgentConfig(hidden=(8,)), np.random.default_rng(0), goal_conditioned=False)
    with pytest.raises(ValueError, match="goal-conditioned"):
        planner.Planner(dqn, W)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = planner.Planner(agent, W)
    for bad in ([np.nan, 0, 0, 0], [0.0, 0.0, 0.0], np.zeros((2, 4))):
        with pytest.raises(ValueError, match="state"):
            p.act(np.array(bad, np.float32))
    with pytest.raises(ValueError, match="reward range"):
        planner.Planner(agent, W, plan=planner.PlanConfig(bounds=True))
    unclipped = Agent(4, 2, AgentConfig(hidden=(8,), clipped=False), np.random.default_rng(0))
    with pytest.raises(ValueError, match="target networks"):
        planner.Planner(unclipped, W, plan=planner.PlanConfig(pessimistic=True))


@pytest.mark.parametrize("pessimistic", [False, True])
@solvers
def test_overflowing_values_raise(solver, pessimistic):
    """R = 1e308 is finite, but v = R / (1 - V) is not: an error, not silent inf or NaN."""
    R, V = np.full((2, 2), 1e308), np.full((2, 2), 0.5)
    with pytest.raises(ValueError, match="overflow"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        solve(R, V, R, V, solver=solver, pessimistic=pessimistic)


def test_pair_values_refuses_above_the_memory_budget():
    """N = 20000 waypoints would need about 9 GiB of pair values: refused before any work,
    with the estimate in the message; a smaller budget refuses a small N, too."""
    agent, W = spread_agent()
    many = np.zeros((20000, 4), np.float32)
    with pytest.raises(ValueError, match=r"20000 x 20000 pairs need about 8.9 GiB"):
        planner.pair_values(agent, many, many)
    with pytest.raises(ValueError, match="memory budget"):
        planner.pair_values(agent, W, W, memory_budget=50 * 50 * 20)
    assert planner.pair_values(agent, W, W, memory_budget=50 * 50 * 24)["V"].shape == (50, 50)
