"""Tests of the exact MountainCar references in exact.py: the vectorised step against
env.step, the grid's breadth-first search against brute force on the grid MDP and
(through a sandwich derived below) against brute force in the true simulator, the exact
controller, the optimal return and the exact pair values fed to the planner."""
import itertools
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import exact
import gcplan
import planner

GAMMA = 0.99
FEW = settings(deadline=None, max_examples=25)


@pytest.fixture(scope="module")
def env():
    return gym.make("MountainCar-v0")


@pytest.fixture(scope="module")
def delta(env):
    return gcplan.goal_scale(env, np.random.default_rng(0), 2000)


@pytest.fixture(scope="module")
def grid(env, delta):
    return exact.Grid(env, delta)


@pytest.fixture(scope="module")
def fine(env, delta):
    """A grid of cells 1/8 of the reach radius for a goal scale 2 delta (any scale will
    do for the sandwich; this one keeps the grid at ~1M cells), and that scale."""
    return exact.Grid(env, 2 * delta, fraction=1 / 8), 2 * delta


def reset_state(env, seed):
    """The float64 state env.reset(seed=seed) starts from."""
    env.reset(seed=seed)
    return np.array(env.unwrapped.state, np.float64)


def error_bounds(grid, steps):
    """E_t, t = 0..steps: a componentwise bound on |s_t - z_t| between a true state s_t and
    the centre z_t of the grid path under the same actions, from z_0 = the centre of
    cell(s_0), away from the wall rule (x = min_position, v < 0 -> v = 0: discontinuous)
    and the flag.  With Delta = s - z:
      v' = clip(v + (a-1) F - G cos 3x):  |Dv'| <= |Dv| + 3G |Dx|   (|d cos 3x / dx| <= 3,
                                                                      clip 1-Lipschitz)
      x' = clip(x + v'):                  |Dx'| <= |Dx| + |Dv'| <= (1 + 3G) |Dx| + |Dv|
    so |f(s) - f(z)| <= L |s - z| with L = [[1 + 3G, 1], [3G, 1]] on (x, v), and snapping
    f(z) to its cell's centre adds at most H = h / 2: E_0 = H, E_{t+1} = L E_t + H."""
    G = grid.env.gravity
    L = np.array([[1 + 3 * G, 1.0], [3 * G, 1.0]])
    E = [grid.h / 2]
    for _ in range(steps):
        E.append(L @ E[-1] + grid.h / 2)
    return E


def first_reach(s, g, delta, h, radius, env):
    """min{t in 1..h: some action sequence brings s into the ball ||(s_t - g)/delta|| <=
    radius}, by exhaustive search over all 3^h sequences in the true simulator; h + 1 if
    none does (float64 throughout, as the grid's ball test)."""
    seqs = np.array(list(itertools.product(range(3), repeat=h)))
    x = np.repeat(np.asarray(s, np.float64)[None], len(seqs), 0)
    for t in range(h):
        x = exact.mountaincar_step(x, seqs[:, t], env)[0]
        if np.any(np.sqrt(np.sum(np.square((x - g) / delta), 1)) <= radius):
            return t + 1
    return h + 1


# ---- the step ---------------------------------------------------------------------

@FEW
@given(x=st.floats(-1.2, 0.6), v=st.floats(-0.07, 0.07), a=st.integers(0, 2),
       wall=st.booleans())
def test_step_is_env_step_bit_for_bit(env, x, v, a, wall):
    if wall:  # the wall rule: x clipped to min_position with v < 0
        x, v = -1.2 + abs(v) / 3, -abs(v)
    env.reset(seed=0)
    env.unwrapped.state = np.array([x, v])
    obs, reward, terminated, _, _ = env.step(a)
    s2, term = exact.mountaincar_step(np.array([[x, v]]), np.array([a]), env)
    assert np.array_equal(s2[0].astype(np.float32), obs)
    assert np.array_equal(s2[0], np.array(env.unwrapped.state, np.float64))
    assert bool(term[0]) == terminated and reward == -1.0


def test_step_follows_whole_episodes(env):
    """Trajectories under random actions from resets, the vectorised step run on all at
    once: the same float32 observations and terminations as env.step at every step."""
    rng, n, T = np.random.default_rng(1), 8, 200
    actions = rng.integers(0, 3, (n, T))
    actions[:4] = np.where(np.arange(T) // 30 % 2, 2, 0)  # swings that reach the wall and flag
    s = np.array([reset_state(env, k) for k in range(n)])
    for k in range(n):
        env.reset(seed=k)
        for t in range(T):
            obs, _, terminated, truncated, _ = env.step(int(actions[k, t]))
            s_k, term = exact.mountaincar_step(s[k:k + 1], actions[k, t:t + 1], env)
            s[k] = s_k[0]
            assert np.array_equal(s_k[0].astype(np.float32), obs) and term[0] == terminated
            if terminated or truncated:
                break


# ---- the grid's search ------------------------------------------------------------

def test_grid_cells_and_terminal_set(grid, delta, env):
    assert np.all(grid.h <= np.float64(delta) / 3 * (1 + 1e-12))
    rng = np.random.default_rng(2)
    s = np.stack([rng.uniform(-1.2, 0.6, 5000), rng.uniform(-0.07, 0.07, 5000)], 1)
    s[:100, 0], s[100:200, 1] = 0.5, 0.0  # on the flag's edges
    c = grid.cell(s)
    assert np.all(np.abs(s - grid.centres[c]) <= grid.h / 2 + 1e-12)
    assert np.array_equal(grid.terminal[c], exact.is_terminal(s, env))
    t = np.flatnonzero(grid.terminal)
    assert np.array_equal(grid.next[t], np.repeat(t[:, None], 3, 1))  # absorbing


@FEW
@given(x=st.floats(-1.25, 0.65), v=st.floats(-0.075, 0.075), flag=st.booleans())
def test_ball_cells_are_the_centres_that_pass_the_reach_test(grid, delta, env, x, v, flag):
    """Against every cell: the centres within g's ball; for a goal on the flag (here
    near its corner, whose ball holds non-terminal centres too) only the terminal ones."""
    corner = np.array([0.5, 0.0]) + 0.7 * np.array([(x + 1.25) / 1.9, abs(v) / 0.075]) * delta
    g = corner if flag else np.array([x, v])
    want = gcplan.reached(grid.centres, g, np.float64(delta))
    if flag:
        assert want[~grid.terminal].any() and exact.is_terminal(g, env)
    if exact.is_terminal(g, env):
        want &= grid.terminal
    assert np.array_equal(exact.ball_cells(grid, g, delta), np.flatnonzero(want))


def bellman_holds(grid, D, targets, horizon):
    """D is the capped shortest-path distance into `targets` iff D = 0 exactly there and,
    elsewhere, D = 1 + min_a D(next) for non-terminal cells within the horizon, and
    unreachable ones are terminal or have min_a D(next) >= horizon (the unique solution)."""
    inside = np.zeros(grid.n_cells, bool)
    inside[targets] = True
    nxt = D[grid.next].min(1).astype(int)
    finite = (D <= horizon) & ~inside
    far = (D == exact.UNREACHABLE) & ~inside
    return (np.array_equal(inside, D == 0) and not np.any(grid.terminal & finite)
            and np.array_equal(D[finite], 1 + nxt[finite])
            and np.all(grid.terminal[far] | (nxt[far] >= horizon)))


def test_bfs_solves_the_bellman_equation_on_every_cell(grid, delta):
    rng = np.random.default_rng(3)
    goals = grid.centres[rng.integers(grid.n_cells, size=3)]
    goals = np.vstack([goals, exact.flag_states(grid, 1, rng)])  # and a flag waypoint
    for horizon in (200, 30):
        for g, D in zip(goals, exact.distances(grid, goals, delta, horizon)):
            assert bellman_holds(grid, D, exact.ball_cells(grid, g, delta), horizon)
    assert bellman_holds(grid, grid.flag, np.flatnonzero(grid.terminal), exact.UNREACHABLE - 1)
    assert grid.flag.max() < exact.UNREACHABLE  # every cell reaches the flag


@FEW
@given(cell=st.integers(0, 10**9), h=st.integers(1, 6), path=st.integers(0, 3**6 - 1),
       noise=st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
def test_bfs_equals_brute_force_on_the_grid_mdp(grid, delta, cell, h, path, noise):
    """D by breadth-first search against all 3^h paths on the cell graph: exactly equal
    within the horizon h (goals near the end of a random path, so both cases occur)."""
    c0 = cell % grid.n_cells
    c = c0
    for a in np.base_repr(path, 3).zfill(6)[:h]:
        c = grid.next[c, int(a)]
    g = grid.centres[c] + 1.5 * np.array(noise) * delta
    target = np.zeros(grid.n_cells, bool)
    target[exact.ball_cells(grid, g, delta)] = True
    cells, brute = np.array([c0]), h + 1
    for t in range(h + 1):
        if target[cells].any():
            brute = t
            break
        cells = grid.next[cells].ravel()
    D = int(exact.distances(grid, g, delta, horizon=h)[0, c0])
    assert min(D, h + 1) == brute


@settings(deadline=None, max_examples=40)
@given(x=st.floats(0, 1), v=st.floats(-0.07, 0.07), h=st.integers(1, 6),
       seq=st.lists(st.integers(0, 2), min_size=6, max_size=6), k=st.integers(1, 6),
       noise=st.tuples(st.floats(-1, 1), st.floats(-1, 1)), scale=st.floats(0, 1.5))
def test_grid_distance_sandwiched_by_brute_force(env, fine, x, v, h, seq, k, noise, scale):
    """The grid d*(s, g) = 1 + min_a D_g(cell(f(s, a))) (first step exact) against the true
    first-reach step of balls of radius 1 -+ rho by exhaustive search (`first_reach`).
    With rho = ||E_{h-1} / delta|| (`error_bounds`; the first step is exact, so after
    t >= 1 steps |s_t - z_t| <= E_{t-1} <= E_{h-1}), the triangle inequality gives:
      a grid path into g's ball (centre within 1) in d* <= h steps is a true path into the
        ball of radius 1 + rho: T_{1+rho}(s) <= d*;
      a true path into the ball of radius 1 - rho at T <= h is a grid path into g's ball
        (centre within 1 - rho + rho): d* <= T_{1-rho}(s).
    The start keeps 0.07 (h + 1) from the wall and the flag (|dx| <= 0.07 per step), where
    the bound holds; 1e-9 of slack covers floating-point rounding in the norms."""
    grid, delta = fine
    lo, hi = -1.2 + 0.07 * (h + 1), 0.5 - 0.07 * (h + 1)
    s = np.array([lo + x * (hi - lo), v])
    k = min(k, h)
    end = s[None]
    for a in seq[:k]:
        end = exact.mountaincar_step(end, [a], env)[0]
    g = end[0] + scale * np.array(noise) * delta  # near a state k steps away, or farther
    rho = float(np.linalg.norm(error_bounds(grid, h - 1)[-1] / delta)) + 1e-9
    assert rho < 1
    d = int(exact.exact_action(grid, exact.distances(grid, g, delta, horizon=h)[0], s)[1][0])
    if d <= h:
        assert first_reach(s, g, delta, h, 1 + rho, env) <= d
    shrunk = first_reach(s, g, delta, h, 1 - rho, env)
    if shrunk <= h:
        assert d <= shrunk
    if scale * np.hypot(*noise) <= 1 - rho:  # g within 1 - rho of a k-step state
        assert d <= k


def test_first_step_is_exact(env, grid, delta):
    """d*(s, g) = 1 exactly when the grid says one step (first step exact, then the cell
    centre within the ball), sandwiched by the true one-step distance r(s, g) =
    min_a ||(f(s, a) - g) / delta|| with rho_0 = ||h / 2 / delta|| (E_0 of `error_bounds`):
    r <= 1 - rho_0 implies d* = 1, and d* = 1 implies r <= 1 + rho_0. Goals sit around
    that margin, where a first step taken from the cell centre instead would fail."""
    rng = np.random.default_rng(7)
    rho = float(np.linalg.norm(grid.h / 2 / np.float64(delta))) + 1e-9
    n = 300
    s = np.stack([rng.uniform(-1.0, 0.3, n), rng.uniform(-0.06, 0.06, n)], 1)
    angle, r = rng.uniform(0, 2 * np.pi, n), rng.uniform(1 - 2 * rho, 1 + 2 * rho, n)
    g = (exact.mountaincar_step(s, rng.integers(0, 3, n), env)[0]
         + r[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1) * np.float64(delta))
    true = np.min([np.linalg.norm((exact.mountaincar_step(s, np.full(n, a), env)[0] - g)
                                  / np.float64(delta), axis=1) for a in range(3)], axis=0)
    one = np.array([exact.exact_action(grid, exact.distances(grid, g[i], delta, 0)[0], s[i])[1][0]
                    for i in range(n)]) == 1
    assert np.all(one[true <= 1 - rho]) and np.all(true[one] <= 1 + rho)
    assert 0.1 < one.mean() < 0.9  # both sides occur


# ---- the controller and the optimum -----------------------------------------------

def test_controller_reaches_the_goal_in_exactly_d_steps_on_the_grid(grid, delta):
    rng = np.random.default_rng(4)
    goals = np.vstack([grid.centres[rng.integers(grid.n_cells, size=2)],
                       exact.flag_states(grid, 1, rng)])
    tables = list(exact.distances(grid, goals, delta)) + [grid.flag]
    for D in tables:
        start = rng.choice(np.flatnonzero((D > 0) & (D < exact.UNREACHABLE)), 500)
        c, left = start.copy(), D[start].astype(int)
        a, d = exact.exact_action(grid, D, grid.centres[c])
        assert np.array_equal(d, left)  # d* of a centre outside the ball is its D
        for _ in range(left.max()):
            moving = left > 0
            a = exact.exact_action(grid, D, grid.centres[c[moving]])[0]
            c[moving] = grid.next[c[moving], a]
            left[moving] -= 1
            assert np.array_equal(D[c].astype(int), left)  # one step closer, every step
        assert np.all(D[c] == 0)


def test_optimal_return_and_the_controller_in_the_simulator(env, grid):
    """On the grid every start of the reset sweep reaches the flag within the time limit;
    the controller's realised return (a true trajectory, so a lower bound on the true
    optimum) is the one env.step gives when the controller drives the environment, and
    from 100 reset seeds it too beats the time limit: the true optimum is above -200."""
    ret, disc, d = exact.optimal_return(grid, exact.reset_states(), GAMMA)
    assert np.all(ret > -200) and np.allclose(disc, -(1 - GAMMA ** d) / (1 - GAMMA))
    starts = np.array([reset_state(env, k) for k in range(100)])
    out = exact.flag_error(grid, starts, GAMMA)
    assert np.all(out["realised"] > -200)
    assert out["realised_mean"] == pytest.approx(np.mean(out["realised"]))
    for k in (0, 1):  # the same controller through the environment itself
        env.reset(seed=k)
        total, done = 0.0, False
        while not done:
            a = exact.exact_action(grid, grid.flag, np.array(env.unwrapped.state)[None])[0][0]
            _, r, terminated, truncated, _ = env.step(int(a))
            total, done = total + r, terminated or truncated
        assert total == out["realised"][k]


# ---- the exact pair values --------------------------------------------------------

@pytest.fixture(scope="module")
def waypoints(env, grid):
    """Buffer-like non-terminal states (energy-pumping episodes with random actions), one
    step further from each of a few of them, and flag waypoints."""
    rng, states = np.random.default_rng(5), []
    for k in range(3):
        s, _ = env.reset(seed=k)
        for _ in range(200):
            a = int(rng.integers(3)) if rng.random() < 0.3 else (2 if s[1] >= 0 else 0)
            s, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                break
            states.append(s)
    S = np.array(states, np.float32)[rng.choice(len(states), 20, replace=False)]
    one = exact.mountaincar_step(S[:10], rng.integers(0, 3, 10), env)[0].astype(np.float32)
    return np.vstack([S, one, exact.flag_states(grid, 4, rng)])


def test_exact_pair_values(grid, delta, waypoints, env):
    W = waypoints
    pv = exact.exact_pair_values(grid, W, W, delta, GAMMA, chunk=16)
    V, R = pv["V"], pv["R"]
    assert V.dtype == R.dtype == np.float32 and V.shape == R.shape == pv["a"].shape == (len(W),) * 2
    assert np.all((V >= 0) & (V <= np.float32(GAMMA)))
    end = exact.is_terminal(W, env)
    assert end.sum() >= 4 and np.all(V[end] == 0) and np.all(R[end] == 0)
    lower, upper = planner.reward_bounds(V[~end], -1.0, -1.0, GAMMA)
    assert np.all(R[~end] >= lower - 1e-4) and np.all(R[~end] <= upper + 1e-4)
    assert np.all(R[~end][V[~end] == 0] == np.float32(-1 / (1 - GAMMA)))
    finite = (V > 0) & ~end[:, None]
    assert np.allclose(V[finite], GAMMA ** pv["d"][finite], rtol=1e-6)
    # a goal one step away: V = gamma, R = -1, and the action taken gets there on the grid
    rows, cols = np.arange(10), 20 + np.arange(10)
    assert np.all(V[rows, cols] == np.float32(GAMMA)) and np.all(R[rows, cols] == -1)
    D = exact.distances(grid, W[cols], delta)
    a = pv["a"][rows, cols]
    nxt = exact.mountaincar_step(W[rows], a, env)[0]
    assert np.all(D[np.arange(10), grid.cell(nxt)] == 0)
    # the chunking over goals changes nothing; d* agrees with the controller's
    again = exact.exact_pair_values(grid, W[:12], W[:20], delta, GAMMA, chunk=64)
    assert all(np.array_equal(again[k], pv[k][:12, :20]) for k in pv)
    d = exact.exact_action(grid, D, W[rows], rows=np.arange(10))[1]
    assert np.array_equal(d, pv["d"][rows, cols])
    # a shorter horizon cuts exactly the pairs beyond it
    short = exact.exact_pair_values(grid, W[:12], W[:20], delta, GAMMA, horizon=5)
    cut = pv["d"][:12, :20] > 5
    assert np.array_equal(short["V"], np.where(cut, 0, pv["V"][:12, :20]))
    assert np.all(short["R"][cut & ~end[:12, None]] == np.float32(-1 / (1 - GAMMA)))
    # into a flag waypoint: never sooner than into the whole flag
    flag_d = exact.exact_action(grid, grid.flag, W[~end])[1]
    assert np.all(pv["d"][~end][:, end] >= flag_d[:, None])


def test_dp_with_flag_waypoints_gives_the_optimal_return(env, grid, delta):
    """W = a start state, the flag waypoint where its shortest grid path enters the flag,
    and a few other flag waypoints: the waypoint DP (planner.solve, Eq. 3 and Eq. 7, and
    planner.Planner given them as `preplanned`) values the start exactly at the optimal
    discounted return (the distance into a flag waypoint is never below the distance to
    the flag, and equals it for the one entered), each flag waypoint at 0."""
    s0 = reset_state(env, 3).astype(np.float32)
    a = exact.exact_action(grid, grid.flag, s0)[0]
    c = grid.cell(exact.mountaincar_step(s0[None], a, env)[0])[0]
    while not grid.terminal[c]:
        c = grid.next[c, np.argmin(grid.flag[grid.next[c]])]
    rng = np.random.default_rng(6)
    W = np.vstack([s0, grid.centres[c].astype(np.float32), exact.flag_states(grid, 5, rng)])
    pv = exact.exact_pair_values(grid, W, W, delta, GAMMA)
    best = exact.optimal_return(grid, W[:1], GAMMA)[1][0]
    assert pv["R"][0, 1] == pytest.approx(best, abs=1e-4)
    for targets in ((), (pv["R_target"], pv["V_target"])):
        v = planner.solve(pv["R"], pv["V"], *targets, tol=1e-9)
        assert v[0] == pytest.approx(best, abs=1e-3) and np.all(v[1:] == 0)
    agent = gcplan.Agent(2, 3, gcplan.AgentConfig(hidden=(8,)), np.random.default_rng(0))
    plan = planner.Planner(agent, W, plan=planner.PlanConfig(solver="policy"), preplanned=pv)
    assert plan.v[0] == pytest.approx(best, abs=1e-3)


DEFAULT_PLAN = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True)


def small_agent(seed=0):
    return gcplan.Agent(2, 3, gcplan.AgentConfig(hidden=(16, 16)), np.random.default_rng(seed))


def test_the_decomposition_with_both_parts_learned_is_the_planner(env, grid, delta, waypoints):
    """DiagnosticPlanner with learned values and actions (variant "a") pre-plans the same v
    and, on every state of an episode, takes the same action as planner.Planner."""
    agent = small_agent()
    W = waypoints[:24]
    plain = planner.Planner(agent, W, (-1.0, -1.0), DEFAULT_PLAN)
    diag = exact.DiagnosticPlanner(agent, W, (-1.0, -1.0), DEFAULT_PLAN, None, grid,
                                   exact.distances(grid, W, delta), delta)
    np.testing.assert_array_equal(diag.v, plain.v)
    s, done, steps = env.reset(seed=1)[0], False, 0
    diag.start_episode()
    while not done and steps < 60:
        a = plain.act(s)
        assert diag.act(s) == a
        s, _, terminated, truncated, _ = env.step(a)
        done, steps = terminated or truncated, steps + 1
    assert diag.segments == diag.switches + 1 >= 1


def test_learned_values_with_the_flag_in_w_value_it_at_zero(env, grid, delta, waypoints):
    """Variants "a_flag", "c_flag": with learned values a flag waypoint's row is absorbing,
    V = R = 0 for the networks and their targets (Lemma 1: nothing after termination), so
    the DP values it at exactly 0; a non-terminal state's pairs are the planner's own."""
    agent = small_agent()
    end = exact.is_terminal(waypoints, env)
    assert end.sum() >= 4
    diag = exact.DiagnosticPlanner(agent, waypoints, (-1.0, -1.0), DEFAULT_PLAN, None, grid,
                                   exact.distances(grid, waypoints, delta), delta)
    plain = planner.Planner(agent, waypoints, (-1.0, -1.0), DEFAULT_PLAN)
    assert np.all(diag.v[end] == 0) and not np.all(plain.v[end] == 0)
    np.testing.assert_array_equal(diag.terminal, end)
    s = np.asarray(env.reset(seed=1)[0], np.float32)[None]
    got, want = diag.pairs(s, True), plain.pairs(s, True)
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])


def test_reward_from_values_is_the_return_of_a_segment_that_does_not_terminate(env, grid, delta,
                                                                               waypoints):
    """PlanConfig.reward_from_values (variant "a_flag_rv"): R = r (1 - V) / (1 - gamma) (and
    R' from V') in place of the R-network, with V the networks' own; on exact values that
    R is R* wherever the segment does not end the episode; a reward range with more than
    one reward is refused."""
    agent, tables = small_agent(), exact.distances(grid, waypoints, delta)
    diag = planner.Planner(agent, waypoints, (-1.0, -1.0),
                           replace(DEFAULT_PLAN, reward_from_values=True))
    plain = planner.Planner(agent, waypoints, (-1.0, -1.0), DEFAULT_PLAN)
    s = np.asarray(env.reset(seed=1)[0], np.float32)[None]
    got, want = diag.pairs(s, True), plain.pairs(s, True)
    for k in ("a", "V", "V_target"):
        np.testing.assert_array_equal(got[k], want[k])
    np.testing.assert_allclose(got["R"], -(1 - want["V"]) / (1 - GAMMA), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(got["R_target"], -(1 - want["V_target"]) / (1 - GAMMA), rtol=1e-5,
                               atol=1e-4)
    star = exact.table_pair_values(grid, tables, s, GAMMA)
    np.testing.assert_allclose(star["R"], -(1 - star["V"]) / (1 - GAMMA), rtol=1e-5, atol=1e-4)
    for reward_range in ((-1.0, 0.0), None):
        with pytest.raises(ValueError, match="one reward per step"):
            planner.Planner(agent, waypoints, reward_range,
                            replace(DEFAULT_PLAN, bounds=False, reward_from_values=True))


def test_the_decomposition_measures_every_variant_and_its_a_is_the_planner(env, delta, waypoints):
    """`decomposition` reports every variant of VARIANTS; its (a) is the run's planner on
    the same W and start states (run.plan_evaluate's return and V(s0)); and a W without
    the flag holds no plan that ends the episode, so the exact value of (a)'s and of
    (d_noflag)'s plan is -1 / (1 - gamma) exactly."""
    import run
    agent, W = small_agent(), waypoints[~exact.is_terminal(waypoints, env)]
    pre = planner.pair_values(agent, W, W, targets=True, cutoff=GAMMA ** 20)
    seeds, reward_range = [1, 2], (-1.0, -1.0)
    out = exact.decomposition(agent, DEFAULT_PLAN, W, reward_range, pre, env, seeds, delta,
                              np.random.default_rng(0), flags=3)
    for name in exact.VARIANTS:
        assert {f"dec_{name}_{m}" for m in ("return", "value_true", "value_est", "plan_exact",
                                            "switches", "segments_reached")} <= out.keys()
    ref = run.plan_evaluate(agent, DEFAULT_PLAN, W, reward_range, pre, env, seeds, delta)
    assert out["dec_a_return"] == ref["external_return"]
    # R from V for a_flag_rv alone; the exact variants read R* even when the run's plan
    # takes R from V (then (a) and a_flag are that plan too)
    plans = {}
    real = exact.DiagnosticPlanner.__init__
    def recorded(self, agent, W, rr, plan, pre, grid, tables, delta, exact_values=False,
                 exact_actions=False, commit=False):
        plans.setdefault(len(plans), (plan.reward_from_values, exact_values, commit))
        real(self, agent, W, rr, plan, pre, grid, tables, delta, exact_values, exact_actions,
             commit)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(exact.DiagnosticPlanner, "__init__", recorded)
        for run_rv in (False, True):
            plans.clear()
            exact.decomposition(agent, replace(DEFAULT_PLAN, reward_from_values=run_rv), W,
                                reward_range, pre, env, [1], delta, np.random.default_rng(0), flags=3)
            for (rv, exact_values, commit), (name, spec) in zip(plans.values(),
                                                                 exact.VARIANTS.items()):
                assert exact_values == spec.exact_values and commit == spec.commit
                assert rv == (not exact_values and (spec.reward_from_values or run_rv)), name
    assert out["dec_a_value_est"] == pytest.approx(ref["ext_value_est"], rel=1e-6)
    for name in ("a", "d_noflag"):
        assert out[f"dec_{name}_plan_exact"] == pytest.approx(-1 / (1 - GAMMA), abs=1e-3)


def test_the_exact_planners_estimate_is_the_exact_value_of_its_plan(env, grid, delta, waypoints):
    """With exact values (variants "b", "d"), V(s0) is a backup of the exact DP, so it is
    the exact value of the plan chosen at s0 (`plan_value`, Lemma 1 by a linear solve),
    within the DP's tolerance; and the exact controller following a plan that enters
    the flag reaches it: return > -200 whenever that value is above -100."""
    agent = small_agent()
    s0 = np.asarray(env.reset(seed=3)[0], np.float32)
    W = np.vstack([s0, waypoints])
    tables = exact.distances(grid, W, delta)
    pv = exact.table_pair_values(grid, tables, W, GAMMA)
    plan = planner.PlanConfig(max_segment=200, pessimistic=True)
    diag = exact.DiagnosticPlanner(agent, W, (-1.0, -1.0), plan, pv, grid, tables, delta,
                                   exact_values=True, exact_actions=True)
    value = exact.plan_value(diag, s0, pv, exact.table_pair_values(grid, tables, s0[None], GAMMA))
    assert diag.value(s0) == pytest.approx(value, abs=1e-3)
    ret, _, _ = planner.plan_episode(env, diag, 3)
    assert value > -99 and ret > -200


@pytest.mark.parametrize("exact_actions", [True, False])
def test_a_committed_planner_replans_only_when_its_segment_ends(env, grid, delta, waypoints,
                                                               exact_actions):
    """Variants "b_commit", "d_commit": a waypoint w_j chosen at step t0 from s_t0 is pursued
    (by the exact controller, or by pi_{w_j}) until a state reaches it or the steps since t0
    exceed twice d*(s_t0, w_j), the steps the exact values predict; only then is the next
    waypoint chosen, and every choice opens one segment."""
    agent = small_agent()
    W = waypoints
    tables = exact.distances(grid, W, delta)
    pv = exact.table_pair_values(grid, tables, W, GAMMA)
    diag = exact.DiagnosticPlanner(agent, W, (-1.0, -1.0), replace(DEFAULT_PLAN, bounds=False),
                                   pv, grid, tables, delta, exact_values=True,
                                   exact_actions=exact_actions, commit=True)
    calls, real = [], diag.next_waypoint
    def recorded(s):
        out = real(s)
        calls.append(out[0])
        return out
    diag.next_waypoint = recorded
    for seed in (3, 4):
        s, done, t = env.reset(seed=seed)[0], False, 0
        diag.start_episode()
        choices, ended = [], True  # (step, state, waypoint) at every call of next_waypoint
        while not done:
            n = len(calls)
            a = diag.act(s)
            assert (len(calls) == n + 1) == ended and len(calls) <= n + 1
            if ended:
                choices.append((t, np.asarray(s, np.float32), calls[-1]))
            j = choices[-1][2]
            assert a == (exact.exact_action(grid, tables[j], np.asarray(s)[None])[0][0]
                         if exact_actions else agent.act(s, W[j]))
            s, _, terminated, truncated, _ = env.step(a)
            done, t = terminated or truncated, t + 1
            # the segment chosen last is still pursued unless s reaches it or it is overdue
            t0, s0, j = choices[-1]
            V = float(exact.table_pair_values(grid, tables, s0[None], GAMMA)["V"][0, j])
            d = np.log(V) / np.log(GAMMA) if V > 0 else np.inf
            ended = bool(gcplan.reached(np.asarray(s, np.float32), W[j], delta)) or t > t0 + 2 * d
            if not done:
                diag._follow(s)  # what act does first; idempotent for the open segments
                assert (j in [k for k, _ in diag.open]) == (not ended)
        assert len(choices) < t  # it did commit
        assert diag.segments == len(choices) >= 1
        assert choices[0][0] == 0


@pytest.fixture(scope="module")
def ball_values(grid, delta, waypoints):
    tables = exact.distances(grid, waypoints, delta)
    return tables, exact.ball_pair_values(grid, tables, waypoints, delta, GAMMA, chunk=5)


@FEW
@given(i=st.integers(0, 10**6), j=st.integers(0, 10**6), k=st.integers(0, 10**6))
def test_ball_values_bound_every_arrival_in_the_ball(grid, delta, waypoints, ball_values, i, j, k):
    """Variants "b_ball", "d_ball": from any non-flag cell c of w_i's reach ball, the grid
    controller (argmin_a D_{w_j}(next(c, a))) reaches w_j's ball in at most d(w_i, w_j) of
    `ball_pair_values` steps, and in exactly that many from the ball's worst cell; so a plan
    composed of these segments is worth no more than the grid realises, wherever each
    segment arrives (Lemma 1 as a bound). V, R follow d; flag rows are absorbing."""
    tables, pv = ball_values
    end = exact.is_terminal(waypoints, grid.env)
    i, j = i % len(waypoints), j % len(waypoints)
    if end[i]:
        assert pv["V"][i].max() == 0 and pv["R"][i].max() == 0
        return
    cells = exact.ball_cells(grid, waypoints[i], delta)
    cells = cells[~grid.terminal[cells]]
    D = tables[j].astype(np.int64)
    worst = int(max(1 + D[grid.next[c]].min() for c in cells))
    assert pv["d"][i, j] == worst
    c = int(cells[k % len(cells)])
    steps, start = 0, c
    while True:  # the grid controller from c: one step, then on until D = 0
        c = int(grid.next[c][np.argmin(D[grid.next[c]])])
        steps += 1
        if D[c] == 0 or steps > 200:
            break
    assert steps == 1 + D[grid.next[start]].min() <= pv["d"][i, j] or pv["d"][i, j] > 200
    if pv["d"][i, j] <= 200:
        assert pv["V"][i, j] == pytest.approx(GAMMA ** worst, rel=1e-6)
        assert pv["R"][i, j] == pytest.approx(-(1 - GAMMA ** worst) / (1 - GAMMA), rel=1e-5)
    else:
        assert pv["V"][i, j] == 0


def test_plan_value_follows_the_selection(grid, delta, waypoints):
    """plan_value on a hand-made selection: w0 -> w1 -> w2 -> w2 (a terminal row of value 0)
    is R01 + V01 (R12 + V12 * 0), from s through its chosen w0."""
    class Chosen:
        selection = np.array([1, 2, 2])
        def next_waypoint(self, s):
            return 0, None, None
    R = np.array([[0, -3, 0], [0, 0, -5], [0, 0, 0]], np.float32)
    V = np.array([[0, 0.9, 0], [0, 0, 0.8], [0, 0, 0]], np.float32)
    at_s = {"R": np.array([[-2, 0, 0]], np.float32), "V": np.array([[0.5, 0, 0]], np.float32)}
    want = -2 + 0.5 * (-3 + 0.9 * (-5 + 0.8 * 0))
    assert exact.plan_value(Chosen(), None, {"R": R, "V": V}, at_s) == pytest.approx(want, rel=1e-6)


# ---- CartPole's oracle beside Fig. 1a ---------------------------------------------------

def test_cartpole_step_is_gymnasiums_for_one_action_or_both():
    """The vectorized dynamics equal gymnasium's CartPole-v1 step, for one action and for
    both actions at once (an action array broadcast against the batch)."""
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    states = np.random.default_rng(0).uniform(-0.25, 0.25, (20, 4))
    both, both_ended = exact.cartpole_step(env, states[None], np.array([[0], [1]]))
    for i, state in enumerate(states):
        for a in (0, 1):
            env.unwrapped.state, env.unwrapped.steps_beyond_terminated = state.copy(), None
            _, _, terminated, _, _ = env.step(a)
            mine, ended = exact.cartpole_step(env, state[None], a)
            np.testing.assert_allclose(mine[0], env.unwrapped.state, rtol=1e-12, atol=1e-15)
            np.testing.assert_array_equal(both[a, i], mine[0])
            assert bool(ended[0]) == terminated == bool(both_ended[a, i])


def _first_reach(env, seed, state, actions, g, delta, ends=False):
    """The first step at which the action sequence, played in gymnasium from `state` after
    reset(seed), reaches g (None if it does not before the episode or the sequence ends);
    with `ends`, also the step at which the episode ended (None if it did not)."""
    env.reset(seed=seed)
    env.unwrapped.state = np.array(state)
    for t, a in enumerate(actions, 1):
        obs, _, terminated, truncated, _ = env.step(int(a))
        if gcplan.reached(obs, g, delta):
            return (t, None) if ends else t
        if terminated or truncated:
            return (None, t) if ends else None
    return (None, None) if ends else None


@settings(max_examples=10, deadline=None)
@given(goal_seed=st.integers(0, 2**31 - 1), beam=st.sampled_from([2, 8, 64]))
def test_reach_search_is_exhaustive_up_to_complete_and_its_sequence_reaches_the_goal(goal_seed, beam):
    """reach_search against a brute force over every action sequence played in gymnasium
    (8 steps): with a beam of 2^8 it finds the first step T* at which any sequence reaches
    g, or that none does; with a narrower beam every sequence up to `complete` was checked
    (T = T* if T* <= complete + 1) and T >= T*. Either way its action sequence, replayed in
    gymnasium, first reaches g exactly at its T: gamma^T is a return some policy achieves."""
    env, horizon = gym.make("CartPole-v1"), 8
    delta = np.array([0.01, 0.1, 0.01, 0.15], np.float32)
    rng = np.random.default_rng(goal_seed)
    seed = int(rng.integers(2**31))
    s0, _ = env.reset(seed=seed)
    g = gcplan.sample_goal(np.asarray(s0, np.float32), delta, rng, (0.5, 3.0))
    start = env.unwrapped.state.copy()
    firsts, ends = zip(*[_first_reach(env, seed, start, actions, g, delta, ends=True)
                         for actions in itertools.product((0, 1), repeat=horizon)])
    best = min((t for t in firsts if t is not None), default=None)  # T* within the horizon
    # every sequence is kept while at most `beam` prefixes of a length are alive
    alive = [sum(e is None or e > t for e in ends) // 2 ** (horizon - t) for t in range(horizon + 1)]
    for width in (2**horizon, beam):
        T, actions, complete = exact.reach_search(env, start, g, delta, width, max_steps=horizon)
        if T is not None:
            assert len(actions) == T and _first_reach(env, seed, start, actions, g, delta) == T
        dropped = min((t for t in range(horizon + 1) if alive[t] > width), default=horizon)
        if width == 2**horizon:
            assert T == best and complete == (horizon if T is None else T - 1)
        else:
            assert complete == min(dropped, horizon if T is None else T - 1)
            assert T is None or (best is not None and T >= best)
            if best is not None and best <= complete + 1:
                assert T == best


def test_best_gc_return_sums_the_searches_and_a_wider_beam_tightens_it():
    """best_gc_return's bounds are the mean over the paper's goals of reach_search's
    gamma^T (below) and of gamma^T where no shorter sequence went unchecked, else
    gamma^(complete + 1), or 0 where every sequence ended (above); a wider beam keeps
    more sequences, here raising the lower bound and lowering the upper one."""
    env = gym.make("CartPole-v1")
    delta = np.array([0.01, 0.1, 0.01, 0.15], np.float32)
    gamma, d_range = 0.99, (0.5, 3.0)
    bounds = {beam: exact.best_gc_return(env, delta, np.random.default_rng(3), goals=6, beam=beam,
                                         gamma=gamma, d_range=d_range) for beam in (16, 256)}
    rng, lows, ups = np.random.default_rng(3), [], []
    for _ in range(6):  # the same goals, one search at a time
        s0, _ = env.reset(seed=int(rng.integers(2**31)))
        g = gcplan.sample_goal(np.asarray(s0, np.float32), delta, rng, d_range)
        T, _, complete = exact.reach_search(env, env.unwrapped.state, g, delta, 16, 500)
        lows.append(0.0 if T is None else gamma**T)
        exact_T = T is not None and T <= complete + 1
        ups.append(0.0 if complete == 500 else gamma ** (T if exact_T else complete + 1))
    assert bounds[16] == pytest.approx((np.mean(lows), np.mean(ups)), rel=1e-12)
    assert 0 < bounds[16][0] <= bounds[16][1] and 0 < bounds[256][0] <= bounds[256][1] <= 1
    assert bounds[256][0] >= bounds[16][0] and bounds[256][1] <= bounds[16][1]


# ---- CartPole: the planner's segments against pi_g on the exact dynamics ----------------

class BangBang:
    """A goal-conditioned policy without matrix products (so that no BLAS kernel or batch
    shape can change an action): push towards the side the pole falls to, biased towards
    the goal's cart position; pi_g_segments reads only `inputs`, `policy_values` and cfg."""
    cfg = gcplan.AgentConfig(hidden=(1,))

    def inputs(self, s, g):
        return np.concatenate([s, g], axis=-1)

    def policy_values(self, x):
        s, g = x[:, :4], x[:, 4:]
        push = s[:, 2] + 0.5 * s[:, 3] + 0.05 * s[:, 1] - 0.02 * (g[:, 0] - s[:, 0])
        return (push > 0).astype(np.int64), np.zeros(len(x), np.float32)

    def q_values(self, s, g):  # Q(s, ., g) whose argmax is policy_values' action
        a = self.policy_values(self.inputs(np.atleast_2d(s), np.atleast_2d(g)))[0]
        return np.eye(2)[a]


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), max_steps=st.integers(1, 60))
def test_pi_g_segments_are_gymnasium_episodes_of_pi_g(seed, max_steps):
    """pi_g_segments against pi_g played in gymnasium one state at a time: T is the first
    step whose observation reaches g (inf if the pole falls first or max_steps pass), R the
    discounted sum of gymnasium's rewards up to that step, the fall or max_steps."""
    env, agent = gym.make("CartPole-v1"), BangBang()
    delta = np.array([0.3, 0.6, 0.08, 0.6], np.float32)
    rng = np.random.default_rng(seed)
    S = rng.uniform([-2, -1, -0.2, -2], [2, 1, 0.2, 2], (12, 4))
    G = (S + rng.normal(0, 1, S.shape) * [0.3, 0.5, 0.03, 0.5]).astype(np.float32)
    T, R = exact.pi_g_segments(env, agent, S, G, delta, max_steps)
    assert_gymnasium_episodes(env, agent, S, G, delta, max_steps, T, R)


def test_pi_g_segments_reach_some_goals_and_miss_others():
    """The premise of the test above: its draws hold both kinds of segment, and falls (seed 1)."""
    rng = np.random.default_rng(1)
    S = rng.uniform([-2, -1, -0.2, -2], [2, 1, 0.2, 2], (12, 4))
    G = (S + rng.normal(0, 1, S.shape) * [0.3, 0.5, 0.03, 0.5]).astype(np.float32)
    T, R = exact.pi_g_segments(gym.make("CartPole-v1"), BangBang(), S, G,
                               np.array([0.3, 0.6, 0.08, 0.6], np.float32), 60)
    assert np.sum(np.isfinite(T) & (T > 1)) >= 2 and np.isinf(T).any()
    assert np.any(np.isinf(T) & (R < (1 - GAMMA**60) / (1 - GAMMA) - 1e-9))  # a pole fell


def assert_gymnasium_episodes(env, agent, S, G, delta, max_steps, T, R):
    for s, g, t_mine, r_mine in zip(S, G, T, R):
        env.reset(seed=0)
        env.unwrapped.state = s.copy()
        obs, t_gym, ret = np.asarray(s, np.float32), np.inf, 0.0
        for t in range(1, max_steps + 1):
            a = agent.policy_values(agent.inputs(obs[None], g[None]))[0][0]
            obs, r, terminated, _, _ = env.step(int(a))
            ret += GAMMA ** (t - 1) * r
            if gcplan.reached(obs, g, delta):
                t_gym = t
                break
            if terminated:
                break
        assert t_mine == t_gym
        assert r_mine == pytest.approx(ret, rel=1e-12)


def test_the_plan_check_values_the_chosen_plan_by_its_segments_run_by_pi_g():
    """cartpole_plan_check: the segments w -> w_j* of the planner's selection run by
    pi_g_segments; its plan value is Lemma 1 on their true values, here iterated along
    the selection instead of solved, from s0's choice; its ratios the medians of the
    planner's evaluated segment values over the reached segments' true ones."""
    env = gym.make("CartPole-v1")
    agent = gcplan.Agent(4, 2, gcplan.AgentConfig(hidden=(16,)), np.random.default_rng(1))
    rng = np.random.default_rng(2)
    W = rng.uniform([-0.5, -0.5, -0.1, -0.5], [0.5, 0.5, 0.1, 0.5], (40, 4)).astype(np.float32)
    delta = np.array([0.3, 0.6, 0.08, 0.6], np.float32)
    plan, reward_range, seeds = planner.PlanConfig(bounds=True, max_segment=20, pessimistic=True), (1.0, 1.0), [5, 6]
    pre = planner.pair_values(agent, W, W, cutoff=plan.cutoff(GAMMA))
    out = exact.cartpole_plan_check(agent, plan, W, reward_range, pre, env, seeds, delta)
    p = planner.Planner(agent, W, reward_range, plan, preplanned=pre)
    T, R = exact.pi_g_segments(env, agent, W, W[p.selection], delta)
    V = np.where(np.isfinite(T), GAMMA ** np.minimum(T, 1e9), 0.0)
    ok = np.isfinite(T)
    assert 0 < ok.sum() < len(W)  # some chosen segments reached, not all
    assert out["exact_seg_reached"] == ok.mean()
    assert out["exact_seg_V_ratio"] == pytest.approx(np.median(p.selected[1][ok] / V[ok]), rel=1e-12)
    assert out["exact_seg_R_ratio"] == pytest.approx(np.median(p.selected[0][ok] / R[ok]), rel=1e-12)
    u = np.zeros(len(W))
    for _ in range(5000):  # u = R + V u[j*], V <= gamma
        u = R + V * u[p.selection]
    values = []
    for seed in seeds:
        s = env.reset(seed=seed)[0]
        j0 = p.next_waypoint(s)[0]
        T0, R0 = exact.pi_g_segments(env, agent, np.array(env.unwrapped.state)[None], W[[j0]], delta)
        values.append(R0[0] + (GAMMA ** T0[0] if np.isfinite(T0[0]) else 0.0) * u[j0])
    assert out["exact_plan_value"] == pytest.approx(np.mean(values), rel=1e-9)


# ---- CartPole: pi_g's choices against the exact steps to g -----------------------------

def choices_case(goal_seed, horizon=6, max_steps=8):
    """A paper goal near a reset state (delta and d as in the reach_search test), and
    pi_g_choices of BangBang on it with a beam that keeps every sequence of `horizon`."""
    env, delta = gym.make("CartPole-v1"), np.array([0.01, 0.1, 0.01, 0.15], np.float32)
    rng = np.random.default_rng(goal_seed)
    seed = int(rng.integers(2**31))
    s0, _ = env.reset(seed=seed)
    g = gcplan.sample_goal(np.asarray(s0, np.float32), delta, rng, (0.5, 3.0))
    start = env.unwrapped.state.copy()
    result = exact.pi_g_choices(env, BangBang(), start, g, delta, max_steps, 2**horizon, horizon)
    return env, delta, seed, start, g, result


@settings(max_examples=10, deadline=None)
@given(goal_seed=st.integers(0, 2**31 - 1))
def test_pi_g_choices_are_pi_gs_run_and_each_actions_exact_steps_to_g(goal_seed):
    """pi_g_choices against gymnasium: its actions are greedy pi_g's, played until g is
    reached, the pole falls or max_steps pass; at every state on the way T*_a is the first
    step at which an action sequence starting with a reaches g (a brute force over a and
    all 2^6 sequences after it), inf if none does: 1 if a itself reaches g, inf if a ends
    the episode first, else 1 + the first step after a."""
    horizon, max_steps = 6, 8
    env, delta, seed, start, g, (T_star, actions, Q) = choices_case(goal_seed, horizon, max_steps)
    agent, state = BangBang(), start.copy()
    for t, (T, a) in enumerate(zip(T_star, actions)):
        q = agent.q_values(state.astype(np.float32), g)[0]
        assert a == np.argmax(q) and np.array_equal(Q[t], q)
        for b in (0, 1):
            firsts = [_first_reach(env, seed, state, (b, *after), g, delta)
                      for after in itertools.product((0, 1), repeat=horizon)]
            assert T[b] == min((f for f in firsts if f is not None), default=np.inf)
        env.reset(seed=seed)
        env.unwrapped.state = state.copy()
        obs, _, terminated, _, _ = env.step(int(a))
        state = env.unwrapped.state.copy()
        ends = bool(gcplan.reached(obs, g, delta)) or terminated
        if t < len(actions) - 1:
            assert not ends  # the run goes on past no reached goal and no fall
        else:
            assert ends or len(actions) == max_steps


def test_pi_g_choices_meet_decisive_and_tied_choices():
    """The premise of the test above: over its first draws, some choices are decisive
    (T*_0 != T*_1), right and wrong, some tied, and some goals are reached."""
    cases = [choices_case(k)[-1] for k in range(12)]
    T = np.concatenate([c[0] for c in cases])
    a = np.concatenate([c[1] for c in cases])
    decisive = T[:, 0] != T[:, 1]
    right = T[np.arange(len(a)), a] == T.min(axis=1)
    assert np.any(decisive & right) and np.any(decisive & ~right) and np.any(~decisive)
    assert any(c[0][-1, c[1][-1]] == 1 for c in cases)
