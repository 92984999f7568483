"""The goal-conditioned learner against exact optima (Sec. 3.2, Algorithm 1).

The same `gcplan.Agent` and `Agent.update`, trained with the paper's HER (K window,
real goal kept with probability 1/2: `replay.store_episode`) through
`gcplan.goal_episode`, on small deterministic goal-reaching tasks whose optimum is known
exactly. Notation of Sec. 3.2: M_g ends when the reach test `gcplan.reached(s, g, delta)`
passes; T >= 1 is the first step at which it does; pi_g(s) = argmax_a Q(s, a, g) and
V_g(s) = Q(s, pi_g(s), g) estimate E[gamma^T]. On a deterministic task

    V*_g(s) = gamma^{d*(s, g)}    (0 if g cannot be reached),

d*(s, g) the least number of steps T >= 1 after which the state reaches g, and the
optimal goal-conditioned return on pairs (s_0, g) is the mean of V*_g(s_0) (each task's
time limit exceeds every d*, so the limit costs the optimum nothing).

Tasks: a 7 x 7 grid world observed as its (x, y) position in floats, goals the paper's
local goals put on the grid's cells, d* by breadth-first search (checked against exact
value iteration); a 2-D point mass s' = clip(s + u h), the paper's local goals unchanged,
d* in closed form (checked against a search through the dynamics). Each learner test
asserts two bounds on goals drawn as in training:

* V_g is within one step of distance on average, mean |V_g(s) - V*_g(s)| <= 1 - gamma:
  gamma^d - gamma^(d+1) = gamma^d (1 - gamma) <= 1 - gamma is what one step changes V*;
* greedy pi_g collects >= 90% of the optimal goal-conditioned return E[gamma^T].

The 7 x 7 grid meets both, and on an 11 x 11 grid V_g stays in its range. On the point
mass neither bound holds after 20k steps, a strict expected failure, a weakness of the
learner that the task exposes (its reason gives the measured numbers); should the learner
be fixed, it passes and, being strict, fails until the mark is removed. Until the goal
reward counted gamma r_g (`Agent.update`: Q learned E[gamma^(T-1)], above V_g's range),
Q also diverged on the 11 x 11 grid (mean V_g(s_0) 1.12 at 10k steps, seed 0).
Two options beyond the paper, off by default (`AgentConfig.clip_target`, y_Q clipped to
[0, gamma] as HER clips its targets; `act_on_target`, pi_g and V_g read from the targets
Q'), together meet both bounds on the 11 x 11 grid (the last test). SoRB's distributional
critic (`AgentConfig.distance_bins`) meets the return bound on the point mass, not the V
bound (a strict expected failure). The policy head (`AgentConfig.policy_head`, pi_g a classifier
imitating the stored actions that reached g within 3 steps) meets both bounds on the 7 x 7
grid and neither on the point mass (a strict expected failure).

The learner tests are marked `learner` and left out of the suite (`pytest -m learner`
runs them, about 30 s of CPU): training goes another way on another BLAS kernel, and
the grid test's bound sat at the learner's noise floor before the gamma r_g fix (seeds
0, 1, 2 and 5 of 0-5 met both bounds on this machine's kernel; after it, V error 0.0034 /
0.0053 / 0.0044 on seeds 0-2, share 1.00 / 0.94 / 1.00), so its outcome is not the same on
every kernel. The tests of the exact references run in the suite.
"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import tabular as T  # noqa: E402

import gcplan  # noqa: E402
from gcplan import Agent, AgentConfig, gc_evaluate, goal_episode, reached  # noqa: E402
from replay import ReplayBuffer  # noqa: E402

GAMMA = AgentConfig().gamma  # the paper's 0.99
RETURN_SHARE = 0.9           # of the optimal goal-conditioned return
V_ERROR = 1.0 - GAMMA        # one step of distance in V* = gamma^{d*} (module docstring)
HIDDEN = (64, 64)            # small networks; everything else is the paper's AgentConfig

# up (+y), down (-y), left (-x), right (+x), stay
MOVES = np.array([[0, 1], [0, -1], [-1, 0], [1, 0], [0, 0]], np.float32)


# ---- task 1: a grid world observed through continuous inputs ----------------------------

class GridWorld:
    """An n x n grid. The observation is the cell's position (x, y) in float32, centred,
    x, y in {-(n-1)/2, ..., (n-1)/2}; actions MOVES (up, down, left, right, stay); a move
    into a wall leaves the position unchanged. External reward -1 per step; it never
    terminates and is truncated after `time_limit` steps. reset(seed=...) draws a
    uniform cell from np.random.default_rng(seed)."""
    n_actions, state_dim = len(MOVES), 2

    def __init__(self, n=7, time_limit=20):
        self.n, self.time_limit, self.half = n, time_limit, (n - 1) / 2

    def transition(self, s, a):
        """s' = clip(s + MOVES[a], -half, half), for one state or a batch."""
        return np.clip(s + MOVES[a], -self.half, self.half).astype(np.float32)

    def reset(self, seed=None):
        """s_0: a uniform cell drawn from np.random.default_rng(seed); returns (s_0, {})."""
        cell = np.random.default_rng(seed).integers(self.n, size=2)
        self.s, self.t = (cell - self.half).astype(np.float32), 0
        return self.s.copy(), {}

    def step(self, a):
        """s_{t+1} = transition(s_t, a); returns (s_{t+1}, r = -1, terminated = False,
        truncated = t + 1 >= time_limit, {})."""
        self.s, self.t = self.transition(self.s, int(a)), self.t + 1
        return self.s.copy(), -1.0, False, self.t >= self.time_limit, {}

    def cells(self):
        """The positions of all n^2 cells, cell index i = n * (x + half) + (y + half)."""
        r = np.arange(self.n, dtype=np.float32) - self.half
        return np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2)

    def index(self, s):
        """The cell index of positions s (rows)."""
        c = np.rint(np.asarray(s, np.float64) + self.half).astype(int)
        return c[..., 0] * self.n + c[..., 1]

    def mdp(self):
        """The grid as a finite MDP (tests/tabular.py): P[s, a, s'] = 1 for s' =
        transition(s, a), r = -1, no terminal state."""
        cells, S = self.cells(), self.n ** 2
        P = np.zeros((S, self.n_actions, S))
        for a in range(self.n_actions):
            P[np.arange(S), a, self.index(self.transition(cells, a))] = 1.0
        return T.MDP(P, -np.ones((S, self.n_actions)), np.zeros(S, bool))


GRID_DELTA = np.full(2, 0.5, np.float32)  # reach test: ((s - g) / 0.5)^2 summed <= 1


def grid_values(grid, s, g, gamma=GAMMA):
    """V*_g(s) = gamma^{d*(s, g)} for rows s, g of cell positions, d* by breadth-first
    search on the grid's MDP (tabular.shortest_steps). With delta = 0.5 a cell is reached
    only by itself (a neighbour is 2 deltas away), so the goal's cell is the goal."""
    D = T.shortest_steps(grid.mdp())
    return gamma ** D[grid.index(s), grid.index(g)]


def cell_goal(half, paper_goal=gcplan.sample_goal):
    """The paper's local goal on the grid: g = s + d delta z (`gcplan.sample_goal`, d ~
    Unif[goal_d], z ~ N(0, I)) rounded to the nearest cell, drawn again until that cell
    lies on the grid. Same signature as `gcplan.sample_goal`."""
    def sample(s, delta, rng, d_range=(1.0, 10.0)):
        while True:
            g = np.rint(paper_goal(s, delta, rng, d_range)).astype(np.float32)
            if np.all(np.abs(g) <= half):
                return g
    return sample


# ---- task 2: a continuous point mass ----------------------------------------------------

class PointMass:
    """A point in the box [-1, 1]^2 (float32); action a moves it by h MOVES[a] (up,
    down, left, right, stay) and clamps it to the box. External reward -1 per step; it
    never terminates and is truncated after `time_limit` steps. reset(seed=...) draws a
    uniform state from np.random.default_rng(seed)."""
    n_actions, state_dim = len(MOVES), 2

    def __init__(self, h=0.1, time_limit=50):
        self.h, self.time_limit = np.float32(h), time_limit

    def transition(self, s, a):
        """s' = clip(s + h MOVES[a], -1, 1), for one state or a batch."""
        return np.clip(s + MOVES[a] * self.h, -1.0, 1.0).astype(np.float32)

    def reset(self, seed=None):
        """s_0 ~ Unif([-1, 1]^2) from np.random.default_rng(seed); returns (s_0, {})."""
        self.s = np.random.default_rng(seed).uniform(-1, 1, 2).astype(np.float32)
        self.t = 0
        return self.s.copy(), {}

    def step(self, a):
        """s_{t+1} = transition(s_t, a); returns (s_{t+1}, r = -1, terminated = False,
        truncated = t + 1 >= time_limit, {})."""
        self.s, self.t = self.transition(self.s, int(a)), self.t + 1
        return self.s.copy(), -1.0, False, self.t >= self.time_limit, {}


POINT_DELTA = np.full(2, 0.075, np.float32)  # > h / sqrt(2): every goal in the box is reachable


def axis_positions(x, h):
    """The positions one coordinate x of the point mass can take, each with the fewest
    moves along that axis that reach it: x + k h for integer k, cost |k|, while inside
    [-1, 1]; and, after clamping at a wall, 1 - j h at cost ceil((1 - x) / h) + j and
    -1 + j h at cost ceil((x + 1) / h) + j (j >= 0). Moves along one axis never change the
    other coordinate, so these are all the positions and their exact costs."""
    k = np.arange(-int(np.ceil(2 / h)) - 1, int(np.ceil(2 / h)) + 2)
    free = x + k * h
    inside = np.abs(free) <= 1.0
    j = np.arange(int(np.ceil(2 / h)) + 1)
    to_right, to_left = np.ceil((1.0 - x) / h - 1e-9), np.ceil((x + 1.0) / h - 1e-9)
    pos = np.concatenate([free[inside], 1.0 - j * h, -1.0 + j * h])
    cost = np.concatenate([np.abs(k[inside]), to_right + j, to_left + j])
    keep = np.abs(pos) <= 1.0 + 1e-9
    return pos[keep], cost[keep]


def point_distance(s, g, h, delta):
    """d*(s, g) of the point mass in closed form: with moves along one axis at a time
    (and `stay`),

        d*(s, g) = max(1, min { c_x + c_y : (p_x, c_x) in A(s_x), (p_y, c_y) in A(s_y),
                                            sum_i ((p_i - g_i) / delta_i)^2 <= 1 }),

    A = `axis_positions`; np.inf if no position reaches g. The max(1, .) is T >= 1:
    starting inside g's ball, `stay` reaches it in one step."""
    px, cx = axis_positions(float(s[0]), float(h))
    py, cy = axis_positions(float(s[1]), float(h))
    inside = ((px[:, None] - g[0]) / delta[0]) ** 2 + ((py[None, :] - g[1]) / delta[1]) ** 2 <= 1.0
    if not inside.any():
        return np.inf
    return max(1.0, float(np.min((cx[:, None] + cy[None, :])[inside])))


def point_values(env, s, g, gamma=GAMMA):
    """V*_g(s) = gamma^{d*(s, g)} (`point_distance`, reach scale POINT_DELTA) for rows s, g."""
    return np.array([gamma ** point_distance(a, b, env.h, POINT_DELTA) for a, b in zip(s, g)])


def searched_distance(env, s, g, delta, horizon):
    """d*(s, g) by breadth-first search through `env.transition` itself (float32, as
    env.step): the first level T >= 1 at which a state reached by some T actions passes
    gcplan.reached(., g, delta); np.inf if none does within `horizon` levels."""
    level = np.asarray(s, np.float32)[None]
    seen = set()
    for depth in range(1, horizon + 1):
        nxt = np.unique(np.concatenate([env.transition(level, a) for a in range(env.n_actions)]), axis=0)
        if reached(nxt, g, delta).any():
            return float(depth)
        new = [row for row in map(tuple, nxt) if row not in seen]
        seen.update(new)
        if not new:
            return np.inf
        level = np.array(new, np.float32)
    return np.inf


# ---- training and evaluation ------------------------------------------------------------

def train(env, delta, steps, seed, cfg=None):
    """Algorithm 1 as `gcplan.goal_episode` runs it: goal episodes (reset, local goal,
    epsilon-greedy pi_g until reached or truncated, one `Agent.update` per step, then HER
    relabeling by `replay.store_episode` with cfg.her_window and cfg.her_p_keep) until `steps`
    environment steps; every random draw from np.random.default_rng(seed)."""
    cfg = cfg or AgentConfig(hidden=HIDDEN)
    rng = np.random.default_rng(seed)
    agent = Agent(env.state_dim, env.n_actions, cfg, rng)
    buffer = ReplayBuffer(steps + env.time_limit, env.state_dim)
    done = 0
    while done < steps:
        done += goal_episode(env, agent, buffer, delta, rng)[0]
    return agent


def evaluation_pairs(env, delta, seed, episodes, d_range):
    """The pairs (s_0, g) that `gcplan.gc_evaluate` draws from np.random.default_rng(seed):
    s_0 = env.reset(seed=...), g = gcplan.sample_goal(s_0, delta, rng, d_range) (whatever
    gcplan.sample_goal is at the time), as in training."""
    rng = np.random.default_rng(seed)
    S, G = [], []
    for _ in range(episodes):
        s, _ = env.reset(seed=int(rng.integers(2**31)))
        S.append(s)
        G.append(gcplan.sample_goal(np.asarray(s, np.float32), delta, rng, d_range))
    return np.array(S), np.array(G)


def learner_against_optimum(env, agent, delta, exact_values, seed, episodes=300):
    """On the (s_0, g) pairs of `evaluation_pairs`:
      share    E[gamma^T] of greedy pi_g (`gcplan.gc_evaluate`) over E[V*_g(s_0)],
      v_error  mean |V_g(s_0) - V*_g(s_0)| over the pairs with V*_g(s_0) > 0,
      over     mean V_g(s_0) over the pairs with V*_g(s_0) = 0 (g unreachable), or nan,
      reachable  the share of pairs with V*_g(s_0) > 0,
      optimum  E[V*_g(s_0)], the optimal goal-conditioned return on the pairs.
    Also checks that gc_evaluate's estimate is the mean V_g(s_0) on these same pairs."""
    S, G = evaluation_pairs(env, delta, seed, episodes, agent.cfg.goal_d)
    true, estimate = gc_evaluate(env, agent, delta, np.random.default_rng(seed), episodes)
    V = agent.policy_values(agent.inputs(S, G))[1].astype(np.float64)
    assert estimate == pytest.approx(V.mean(), rel=1e-5)  # the same pairs as gc_evaluate's
    V_star = exact_values(env, S, G)
    ok = V_star > 0
    return {"share": true / V_star.mean(), "v_error": float(np.abs(V - V_star)[ok].mean()),
            "over": float(V[~ok].mean()) if (~ok).any() else np.nan, "reachable": float(ok.mean()),
            "optimum": float(V_star.mean())}


# ---- the exact references ----------------------------------------------------------------

def test_grid_distances_are_the_exact_goal_values():
    """gamma^{d*(s, g)} from breadth-first search (tabular.shortest_steps) is V*_g(s) of
    exact value iteration (tabular.optimal_goal_policy, tabular.goal_values) for every
    pair of cells, and d*(s, g) = max(1, |s - g|_1) (Manhattan distance; `stay` re-enters
    g in one step); the reach test with delta = 0.5 passes on a cell's own goal only."""
    grid = GridWorld()
    mdp, cells = grid.mdp(), grid.cells()
    D = T.shortest_steps(mdp)
    manhattan = np.abs(cells[:, None, :] - cells[None, :, :]).sum(-1)
    np.testing.assert_array_equal(D, np.maximum(1, manhattan))
    assert D.max() < grid.time_limit  # the time limit costs the optimum nothing
    for g in range(mdp.S):
        _, V = T.goal_values(mdp, T.optimal_goal_policy(mdp, g, GAMMA), g, GAMMA)
        np.testing.assert_allclose(V, GAMMA ** D[:, g], rtol=0, atol=1e-12)
    hits = reached(cells[:, None, :], cells[None, :, :], GRID_DELTA)
    np.testing.assert_array_equal(hits, np.eye(mdp.S, dtype=bool))
    # and the environment object moves as its MDP says
    rng = np.random.default_rng(0)
    s, _ = grid.reset(seed=1)
    nxt = T.successor_table(mdp)
    for _ in range(200):
        a = int(rng.integers(grid.n_actions))
        s2 = grid.step(a)[0]
        assert grid.index(s2) == nxt[grid.index(s), a]
        s = s2


def test_shortest_steps_respects_terminal_states():
    """A terminal state ends the episode: goals behind it are unreachable through it,
    the terminal state itself is a reachable goal, and from it nothing is (V = 0). Checked
    against exact value iteration on random deterministic MDPs with terminal states."""
    for seed in range(20):
        mdp = T.random_deterministic_mdp(seed, S=8, A=2, n_terminal=2)
        D = T.shortest_steps(mdp)
        assert np.all(np.isinf(D[mdp.terminal]))
        for g in range(mdp.S):
            _, V = T.goal_values(mdp, T.optimal_goal_policy(mdp, g, GAMMA), g, GAMMA)
            np.testing.assert_allclose(V, GAMMA ** D[:, g], rtol=0, atol=1e-12)


def test_cell_goals_are_cells_of_the_grid_and_local():
    """The grid's goals lie on its cells, every cell is one, and they are local: from the
    centre their mean |g_i - s_i| is below the paper's E|d z_i| delta = E[d] sqrt(2 / pi)
    delta (redrawing drops the far ones, rounding moves a goal by at most 1/2)."""
    grid, rng = GridWorld(), np.random.default_rng(0)
    sample = cell_goal(grid.half)
    s = np.zeros(2, np.float32)
    goals = np.array([sample(s, GRID_DELTA, rng) for _ in range(2000)])
    assert np.all(np.abs(goals) <= grid.half) and np.all(goals == np.rint(goals))
    assert len(np.unique(goals, axis=0)) == grid.n ** 2  # every cell is some goal
    assert np.abs(goals).mean() < 5.5 * np.sqrt(2 / np.pi) * GRID_DELTA[0] + 0.5


def test_point_mass_closed_form_distance_is_the_searched_one():
    """`point_distance` (closed form) equals a breadth-first search through the point
    mass's own float32 dynamics, on pairs drawn like the training pairs (the paper's local
    goals, some of them outside the box and unreachable)."""
    env, rng = PointMass(), np.random.default_rng(3)
    found = []
    for _ in range(60):
        s, _ = env.reset(seed=int(rng.integers(2**31)))
        g = gcplan.sample_goal(s, POINT_DELTA, rng)
        d = point_distance(s, g, env.h, POINT_DELTA)
        assert d == searched_distance(env, s, g, POINT_DELTA, horizon=45)
        found.append(d)
    found = np.array(found)
    assert np.isinf(found).any() and (found[np.isfinite(found)] > 5).any()
    assert found[np.isfinite(found)].max() < env.time_limit
    # the corners are 40 steps apart: every finite d* is within the time limit
    assert point_distance(np.array([-1, -1]), np.array([1, 1]), env.h, POINT_DELTA) == 40


# ---- the learner ---------------------------------------------------------------------------

GRID_STEPS = 20_000


@pytest.mark.learner
@pytest.mark.parametrize("seed", [0])
def test_learner_reaches_grid_goals_optimally(seed, monkeypatch):
    """On the 7 x 7 grid, after GRID_STEPS steps of Algorithm 1: mean |V_g - V*_g| <= 1 -
    gamma and greedy pi_g collects >= 90% of E[gamma^{d*}] on 300 goals drawn as in
    training (the paper's local goals on cells: `cell_goal` stands in for
    gcplan.sample_goal in both goal_episode and gc_evaluate)."""
    grid = GridWorld()
    monkeypatch.setattr(gcplan, "sample_goal", cell_goal(grid.half))
    agent = train(grid, GRID_DELTA, GRID_STEPS, seed)
    got = learner_against_optimum(grid, agent, GRID_DELTA, grid_values, 1000 + seed)
    assert got["reachable"] == 1.0
    assert got["v_error"] <= V_ERROR, got
    assert got["share"] >= RETURN_SHARE, got


POINT_STEPS = 20_000


@pytest.mark.learner
@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "a weakness of the learner, not of the test: after 20k steps (seed 0) greedy pi_g collects "
    "0.81 of the optimum, mean |V_g - V*_g| = 0.020 on reachable goals (seeds 1, 2: 0.70, 0.87). "
    "Before the goal reward counted gamma r_g: 0.11, greedy pi_g trapped by `stay`, whose margin "
    "gamma^d (1 - gamma) = 0.0096 below the best action is of the size of Q's jitter between "
    "updates (0.006)"))
@pytest.mark.parametrize("seed", [0])
def test_learner_reaches_point_mass_goals_optimally(seed):
    """On the point mass, after POINT_STEPS steps of Algorithm 1 with the paper's local
    goals unchanged (a quarter of them unreachable, V* = 0): mean |V_g - V*_g| <= 1 -
    gamma over the reachable ones and greedy pi_g collects >= 90% of E[gamma^{d*}]."""
    env = PointMass()
    agent = train(env, POINT_DELTA, POINT_STEPS, seed)
    got = learner_against_optimum(env, agent, POINT_DELTA, point_values, 1000 + seed)
    assert 0.5 < got["reachable"] < 1.0
    assert got["v_error"] <= V_ERROR, got
    assert got["share"] >= RETURN_SHARE, got


@pytest.mark.learner
@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "half met: after 20k steps (seed 0) greedy pi_g collects 0.98 of the optimum (the scalar "
    "Q: 0.81), but mean |V_g - V*_g| = 0.015 on reachable goals, above one step of distance"))
def test_distributional_learner_reaches_point_mass_goals_optimally():
    """The distributional critic beyond the paper (AgentConfig.distance_bins = 50, above the
    point mass's largest d* of 40) on the point mass: the bounds of the scalar test."""
    env = PointMass()
    cfg = AgentConfig(hidden=HIDDEN, distance_bins=50)
    agent = train(env, POINT_DELTA, POINT_STEPS, 0, cfg=cfg)
    got = learner_against_optimum(env, agent, POINT_DELTA, point_values, 1000)
    assert got["share"] >= RETURN_SHARE, got
    assert got["v_error"] <= V_ERROR, got


@pytest.mark.learner
def test_learner_values_stay_in_their_range_on_a_larger_grid(monkeypatch):
    """V_g(s) = E[gamma^T] <= gamma for every s and g (T >= 1), so the mean of the learned
    V_g(s_0) over any pairs cannot exceed gamma: checked on the 11 x 11 grid (time limit 30,
    above its largest d* of 20) after 10k steps of Algorithm 1, goals as in the 7 x 7 test."""
    grid = GridWorld(n=11, time_limit=30)
    monkeypatch.setattr(gcplan, "sample_goal", cell_goal(grid.half))
    agent = train(grid, GRID_DELTA, 10_000, seed=0)
    S, G = evaluation_pairs(grid, GRID_DELTA, 1000, 300, agent.cfg.goal_d)
    V = agent.policy_values(agent.inputs(S, G))[1]
    assert grid_values(grid, S, G).max() <= GAMMA  # V* itself: gamma^{d*} with d* >= 1
    assert V.mean() <= GAMMA, (V.mean(), V.max())


@pytest.mark.learner
def test_learner_with_both_options_reaches_larger_grid_goals_optimally(monkeypatch):
    """The learner's two options beyond the paper (AgentConfig.clip_target: y_Q clipped to
    [0, gamma]; act_on_target: pi_g and V_g read from Q') on the 11 x 11 grid, after 20k
    steps: both of the bounds of the 7 x 7 test. (Seeds 0-3 chose the options, when the
    default diverged there; measured before the gamma r_g fix: V error 0.0074, share 1.00.)"""
    grid = GridWorld(n=11, time_limit=30)
    monkeypatch.setattr(gcplan, "sample_goal", cell_goal(grid.half))
    cfg = AgentConfig(hidden=HIDDEN, clip_target=True, act_on_target=True)
    agent = train(grid, GRID_DELTA, 20_000, seed=0, cfg=cfg)
    got = learner_against_optimum(grid, agent, GRID_DELTA, grid_values, 1000)
    assert got["v_error"] <= V_ERROR, got
    assert got["share"] >= RETURN_SHARE, got


@pytest.mark.learner
def test_learner_with_a_policy_head_reaches_grid_goals_optimally(monkeypatch):
    """The policy head beyond the paper (AgentConfig.policy_head = 3: pi_g a classifier
    imitating the stored actions that reached g within 3 steps, Q and R evaluating it) on
    the 7 x 7 grid after GRID_STEPS steps: both bounds of the scalar test (measured on
    seed 0: share 1.00, V error 0.0034)."""
    grid = GridWorld()
    monkeypatch.setattr(gcplan, "sample_goal", cell_goal(grid.half))
    agent = train(grid, GRID_DELTA, GRID_STEPS, 0, cfg=AgentConfig(hidden=HIDDEN, policy_head=3))
    got = learner_against_optimum(grid, agent, GRID_DELTA, grid_values, 1000)
    assert got["v_error"] <= V_ERROR, got
    assert got["share"] >= RETURN_SHARE, got


@pytest.mark.learner
@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "a weakness of the head's labels: after 20k steps (seed 0) its pi_g collects 0.896 of the "
    "optimum (greedy on Q: 0.81), mean |V_g - V*_g| = 0.023 on reachable goals (seeds 1, 2: "
    "0.77, 0.94 and 0.022, 0.019); a hindsight action reaches g, not always by the fewest steps"))
def test_learner_with_a_policy_head_reaches_point_mass_goals_optimally():
    """The policy head (AgentConfig.policy_head = 3) on the point mass: the bounds of the
    scalar test."""
    env = PointMass()
    agent = train(env, POINT_DELTA, POINT_STEPS, 0, cfg=AgentConfig(hidden=HIDDEN, policy_head=3))
    got = learner_against_optimum(env, agent, POINT_DELTA, point_values, 1000)
    assert got["share"] >= RETURN_SHARE, got
    assert got["v_error"] <= V_ERROR, got
