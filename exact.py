"""Exact references for MountainCar-v0 and CartPole-v1: diagnostics of Sec. 4's experiments.

MountainCar is deterministic and 2-D with known dynamics, so the quantities the agent
learns can be computed: the step distance d*(s, g) (the fewest steps T >= 1 after which
the reach test of g passes), V*_g(s) = gamma^{d*}, R*_g(s) = -(1 - gamma^{d*}) / (1 - gamma)
(reward -1 per step), the exact goal-reaching controller and the optimal return. They
decompose why waypoint planning fails there (the networks? the waypoints? the DP?);
the agent never uses them.

The dynamics are the environment's own step in float64 (`mountaincar_step`, bit for bit
env.step). Distances are exact on a grid MDP (`Grid`): (x, v) cut into cells of at most
`fraction` (default 1/3) of the reach radius delta_i per component, a cell's successor
under action a the cell of the exact step from its centre; cell edges lie on x = goal_position
and v = goal_velocity, so a cell is terminal (the flag) exactly when its states are.
From a continuous state the first step is exact, d*(s, g) = 1 + min_a D_g(cell(f(s, a))),
D_g the grid's steps-to-go (0 in g's ball) by backward breadth-first search.

Exact on the grid MDP, d* is a discretisation of the true distance: its error against
the simulator (`discretisation_error`, `flag_error`) grows with d*, since the search
picks the paths that gain most from the rounding to cell centres (optimistic on long
pairs). The controller's realised return is a true one: a lower bound on the optimum.

CartPole is deterministic too, with gymnasium's Euler step (`cartpole_step`): the best
possible goal-conditioned return beside Fig. 1a by search (`best_gc_return`), where greedy
pi_g leaves the fastest way to a goal (`pi_g_choices`: each action's exact steps to g at
every state of its run), and the
planner's chosen segments run by pi_g itself (`cartpole_plan_check`), which says whether
Sec. 4.3's planned V(s0) errs in V, in R or in the plan.
"""
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from gcplan import goal_distance, reached, sample_goal
from planner import Planner, absorbing, backups, pair_values, plan_step, plan_episode

UNREACHABLE = 255  # D beyond the horizon (distances are uint8; horizon <= 254)


def mountaincar_step(states, actions, env):
    """The exact step f(s, a) of MountainCarEnv on rows (x, v), in float64, as env.step
    orders its operations; returns (next states (n, 2), terminated (n,))."""
    e, s = getattr(env, "unwrapped", env), np.asarray(states, np.float64)
    x = s[:, 0]
    v = s[:, 1] + ((np.asarray(actions) - 1) * e.force + np.cos(3 * x) * (-e.gravity))
    v = np.clip(v, -e.max_speed, e.max_speed)
    x = np.clip(x + v, e.min_position, e.max_position)
    v = np.where((x == e.min_position) & (v < 0), 0.0, v)
    return np.stack([x, v], 1), (x >= e.goal_position) & (v >= e.goal_velocity)


def is_terminal(states, env):
    """1[x >= goal_position and v >= goal_velocity]: the flag, where the episode ends."""
    e, s = getattr(env, "unwrapped", env), np.asarray(states, np.float64)
    return (s[..., 0] >= e.goal_position) & (s[..., 1] >= e.goal_velocity)


class Grid:
    """The grid MDP: cells (ix, iv) -> ix * nv + iv of widths h <= fraction * delta, their
    centres, the successor table `next` (n_cells, 3) with terminal cells absorbing, its
    reverse as predecessor lists (`pred`, `ptr`), and `flag`, D to the terminal set."""

    def __init__(self, env, delta, fraction=1 / 3):
        e = self.env = getattr(env, "unwrapped", env)
        delta = np.asarray(delta, np.float64)
        spans = np.array([[e.goal_position - e.min_position, e.max_position - e.goal_position],
                          [e.goal_velocity + e.max_speed, e.max_speed - e.goal_velocity]])
        k = np.ceil(spans[:, 1] / (fraction * delta))  # cells on the flag's side of an edge
        self.h = spans[:, 1] / k
        self.origin = np.array([e.goal_position, e.goal_velocity])  # the edge (0.5, 0)
        self.below = np.round(spans[:, 0] / self.h).astype(int)
        self.shape = tuple(int(n) for n in self.below + k.astype(int))
        n = int(np.prod(self.shape))
        ix, iv = np.divmod(np.arange(n), self.shape[1])
        self.centres = self.origin + (np.stack([ix, iv], 1) - self.below + 0.5) * self.h
        self.terminal = (ix >= self.below[0]) & (iv >= self.below[1])
        nxt = _next_cells(self, self.centres)
        self.next = np.where(self.terminal[:, None], np.arange(n)[:, None], nxt).astype(np.int32)
        self.n_cells, (a0, a1, a2) = n, self.next.T
        once = np.stack([np.ones(n, bool), a1 != a0, (a2 != a0) & (a2 != a1)], 1)
        keep = (once & ~self.terminal[:, None]).ravel()  # a terminal cell is nobody's predecessor
        src, tgt = np.repeat(np.arange(n, dtype=np.int32), 3)[keep], self.next.ravel()[keep]
        self.pred = src[np.argsort(tgt, kind="stable")]  # each edge once, by its target
        self.ptr = np.r_[0, np.cumsum(np.bincount(tgt, minlength=n))].astype(np.int32)
        self.flag = _bfs(self, np.flatnonzero(self.terminal), UNREACHABLE - 1)

    def index(self, states):
        """(ix, iv) of each state (x, v), unclipped, by its offset from the edge
        (goal_position, goal_velocity): the signs of x - 0.5 and v decide the flag exactly."""
        offset = (np.asarray(states, np.float64) - self.origin) / self.h
        return self.below + np.floor(offset).astype(int)

    def cell(self, states):
        """The cell ix * nv + iv of each state (x, v)."""
        i = np.clip(self.index(states), 0, np.array(self.shape) - 1)
        return i[..., 0] * self.shape[1] + i[..., 1]


def ball_cells(grid, g, delta):
    """The target cells of goal g: those whose centre passes gcplan.reached(centre, g,
    delta); for a terminal g (a flag waypoint) only the terminal ones among them."""
    g, delta = np.asarray(g, np.float64), np.asarray(delta, np.float64)
    i0 = np.maximum(grid.index(g - delta), 0)
    i1 = np.minimum(grid.index(g + delta), np.array(grid.shape) - 1)
    ix, iv = np.meshgrid(np.arange(i0[0], i1[0] + 1), np.arange(i0[1], i1[1] + 1), indexing="ij")
    cells = (ix * grid.shape[1] + iv).ravel()
    inside = reached(grid.centres[cells], g, delta)
    if is_terminal(g, grid.env):
        inside &= grid.terminal[cells]
    return cells[inside]


def _bfs(grid, targets, horizon):
    """D(c) = min{t >= 0: some t-step grid path from c ends in `targets`}, a path never
    leaving a terminal cell (absorbing, nobody's predecessor); UNREACHABLE beyond `horizon`.
    Backward breadth-first search on the predecessor lists, one level per step."""
    if not 0 <= horizon < UNREACHABLE:
        raise ValueError(f"horizon must lie in [0, {UNREACHABLE - 1}], got {horizon}")
    D = np.full(grid.n_cells, UNREACHABLE, np.uint8)
    frontier = np.asarray(targets, np.int32)
    D[frontier] = 0
    mark = np.empty(grid.n_cells, np.int32)
    for level in range(1, horizon + 1):
        starts = grid.ptr[frontier]
        counts = grid.ptr[frontier + 1] - starts
        ends = np.cumsum(counts)
        if len(ends) == 0 or ends[-1] == 0:
            break
        idx = np.arange(ends[-1], dtype=np.int32) + np.repeat(starts - (ends - counts), counts)
        p = grid.pred[idx]  # the predecessors of the frontier, with repeats
        p = p[D[p] == UNREACHABLE]
        D[p] = level
        order = np.arange(len(p), dtype=np.int32)
        mark[p] = order  # the last write of each cell wins: p without its duplicates
        frontier = p[mark[p] == order]
    return D


def distances(grid, goals, delta, horizon=200):
    """D_g(c) for each goal g (rows) and cell c: the exact steps-to-go on the grid into g's
    ball (`ball_cells`: for a flag waypoint, the flag region near it), 0 inside it,
    UNREACHABLE beyond `horizon`. uint8 (len(goals), n_cells). d*(s, g) = 1 + min_a
    D_g(cell(f(s, a))) (`exact_action`); `grid.flag` is the same for the whole flag."""
    return np.stack([_bfs(grid, ball_cells(grid, g, delta), horizon) for g in np.atleast_2d(goals)])


def _next_cells(grid, S):
    S = np.asarray(S, np.float64).reshape(-1, 2)
    return np.stack([grid.cell(mountaincar_step(S, np.full(len(S), a), grid.env)[0])
                     for a in range(3)], 1)


def exact_action(grid, tables, S, rows=None):
    """The exact goal-reaching controller: a(s) = argmin_a D_g(cell(f(s, a))) with the exact
    continuous step f (ties: the lowest a), and d*(s, g) = 1 + that minimum (> the
    horizon: unreachable). `tables`: one D_g (n_cells,) for every s, or several, row
    `rows[i]` for S[i] (default row i). Returns (actions, d*) as int64 arrays."""
    C, tables = _next_cells(grid, S), np.asarray(tables)
    if tables.ndim == 1:
        D = tables[C]
    else:
        D = tables[(np.arange(len(C)) if rows is None else np.asarray(rows))[:, None], C]
    a = np.argmin(D, 1)
    return a, 1 + D[np.arange(len(C)), a].astype(np.int64)


def exact_pair_values(grid, S, G, delta, gamma, horizon=200, chunk=64):
    """Algorithm 2's pre-plan made exact, shaped as planner.pair_values (len(S), len(G)):
    d = d*(S_i, G_j) (int16), V = V*_{G_j}(S_i) = gamma^d in [0, gamma], R = R*_{G_j}(S_i)
    = -(1 - gamma^d) / (1 - gamma), a the exact controller's action; "V_target", "R_target"
    the same values. A pair unreachable within `horizon` has V = 0 and R = -1 / (1 - gamma),
    planner.reward_bounds' lower bound at V = 0 for rewards -1 (the limit d -> inf).

    Terminal waypoints (`flag_states`, or a buffer's terminal s'), Lemma 1 with nothing
    after termination: a terminal S_i's row is absorbing with value 0 (V = R = 0, so the
    DP gives v(w) = 0), and reaching a terminal G_j means entering the flag region of its
    ball (`ball_cells`), so that R + V v(w) is exactly the return of ending the episode
    there. Those rows lie outside reward_bounds (no step is taken): plan with
    PlanConfig(bounds=False), or the projection would clip their R = 0 to -1.
    Goals go through the search `chunk` at a time (memory ~ chunk x n_cells bytes)."""
    G = np.asarray(G, np.float64).reshape(-1, 2)
    parts = [table_pair_values(grid, distances(grid, G[lo:lo + chunk], delta, horizon), S, gamma,
                               horizon) for lo in range(0, len(G), chunk)]
    return {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}


def table_pair_values(grid, tables, S, gamma, horizon=200):
    """exact_pair_values of the states S against the goals whose tables D_g (`distances`,
    one row per goal) are given."""
    S = np.asarray(S, np.float64).reshape(-1, 2)
    D = np.asarray(tables)[:, _next_cells(grid, S)]  # (goals, states, actions)
    best = np.argmin(D, 2)
    d = 1 + np.take_along_axis(D, best[..., None], 2)[..., 0].T.astype(np.int16)
    return _pre_plan(best.T.astype(np.int64), d, is_terminal(S, grid.env), gamma, horizon)


def _pre_plan(a, d, end, gamma, horizon):
    """The pre-plan of pair_values' shape from the steps d = d*(S_i, G_j) and the actions a:
    V = gamma^d, R = -(1 - gamma^d) / (1 - gamma) (reward -1 per step) within `horizon`,
    else V = 0, R = -1 / (1 - gamma); the rows of the terminal S (`end`) absorbing."""
    hit = d <= horizon
    V = np.where(hit, float(gamma) ** d, 0.0)
    R = np.where(hit, -(1 - V) / (1 - gamma), -1 / (1 - gamma))
    V, R = V.astype(np.float32), R.astype(np.float32)
    a[end] = 0
    pv = {"a": a, "V": V, "R": R, "V_target": V.copy(), "R_target": R.copy(), "d": d}
    return absorbing(pv, end)


def ball_pair_values(grid, tables, W, delta, gamma, horizon=200, chunk=64):
    """table_pair_values of W against W, each segment valued from the worst cell of the
    reach ball it starts in: d(w_i, w_j) = max over the cells c of ball(w_i) (`ball_cells`)
    of d*(c, w_j) = 1 + min_a D_{w_j}(next(c, a)). Lemma 1 composes R_{w_j}(w_i) +
    V_{w_j}(w_i) v(w_j) as if a segment ended at w_i itself; it ends anywhere in w_i's
    ball, and from the ball's edge the next segment can take several times d*(w_i, w_j)
    (RESULTS.md). With these values every plan's value is one the grid controller
    realises on the grid MDP wherever in the ball it arrives (in the simulator, up to the
    grid's error on long segments). `tables`: D_g of every waypoint."""
    W = np.asarray(W, np.float64).reshape(-1, 2)
    end = is_terminal(W, grid.env)
    # arriving in a flag cell ends the episode, better than any continuation: not the worst
    balls = [b if e else b[~grid.terminal[b]] for b, e in
             zip((ball_cells(grid, w, delta) for w in W), end)]
    pad = max(len(b) for b in balls)  # ragged balls padded with their own first cell
    cells = np.stack([np.resize(b, pad) for b in balls])
    d = np.empty((len(W), len(tables)), np.int16)
    for lo in range(0, len(W), chunk):  # (goals, rows, cells, actions) uint8, chunk rows at a time
        D = np.asarray(tables)[:, grid.next[cells[lo:lo + chunk]]]
        d[lo:lo + chunk] = 1 + D.min(3).max(2).T.astype(np.int16)
    a = np.argmin(np.asarray(tables)[:, _next_cells(grid, W)], 2).T.astype(np.int64)  # from w_i
    return _pre_plan(a, d, end, gamma, horizon)


def flag_states(grid, n=None, rng=None):
    """Terminal waypoints: centres (float32) of the flag cells that a non-terminal cell steps
    into, all of them or `n` drawn without replacement. Add them to W; `exact_pair_values`
    gives their rows value 0 and the distance into them as the distance to their flag cells."""
    entry = np.flatnonzero(grid.terminal & (grid.ptr[1:] > grid.ptr[:-1]))
    if n is not None and n < len(entry):
        entry = np.sort(rng.choice(entry, n, replace=False))
    return grid.centres[entry].astype(np.float32)


def reset_states(n=2001):
    """A sweep of MountainCar's reset distribution: x0 evenly over [-0.6, -0.4], v0 = 0."""
    return np.stack([np.linspace(-0.6, -0.4, n), np.zeros(n)], 1)


def optimal_return(grid, start_states, gamma, limit=200):
    """The optimal return from each start state on the grid: d = d*(s, flag) steps, the
    undiscounted return -min(d, limit) (the time limit truncates) and the discounted
    -(1 - gamma^min(d, limit)) / (1 - gamma). Returns (return, discounted, d)."""
    d = exact_action(grid, grid.flag, start_states)[1]
    steps = np.minimum(d, limit)
    return -steps.astype(np.float64), -(1 - float(gamma) ** steps) / (1 - gamma), d


def run_controller(grid, tables, S, goals=None, delta=None, max_steps=200, rows=None):
    """The exact controller in the true continuous simulator (float64, `mountaincar_step`)
    from each S[i], its goal's table `tables[rows[i]]` (or the one table). Returns the
    realised steps until gcplan.reached(float32 observation, goals[i], delta) passes, or
    with goals=None until the flag; inf if the episode terminates first or `max_steps`
    (per row, or one number) pass."""
    s, n = np.array(S, np.float64).reshape(-1, 2), len(S)
    rows = np.arange(n) if rows is None else np.asarray(rows)
    cap = np.broadcast_to(max_steps, (n,))
    steps, active = np.full(n, np.inf), np.ones(n, bool)
    for t in range(1, int(np.max(cap, initial=0)) + 1):
        i = np.flatnonzero(active & (cap >= t))
        if len(i) == 0:
            break
        s[i], end = mountaincar_step(s[i], exact_action(grid, tables, s[i], rows[i])[0], grid.env)
        obs = s[i].astype(np.float32)
        hit = end if goals is None else reached(obs, np.asarray(goals, np.float32)[i], delta)
        steps[i[hit]] = t
        active[i[hit | end]] = False
    return steps


def discretisation_error(grid, S, G, delta, horizon=200, chunk=64):
    """The grid's d*(s, g) against the steps the exact controller takes in the simulator,
    on the pairs (S_i, G_i) with finite d* and non-terminal S_i (each run for at most
    2 d* + 10 steps). Returns the shares exactly equal, within +-1, +-2 and never
    reached, the largest |error| over the reached, the mean signed error (realised - d*),
    and the arrays d, steps."""
    S, G = np.asarray(S, np.float64).reshape(-1, 2), np.asarray(G, np.float32).reshape(-1, 2)
    ds, realised = [], []
    for lo in range(0, len(S), chunk):
        s, g = S[lo:lo + chunk], G[lo:lo + chunk]
        T = distances(grid, g, delta, horizon)
        d = exact_action(grid, T, s)[1]
        ok = np.flatnonzero((d <= horizon) & ~is_terminal(s, grid.env))
        ds.append(d[ok])
        realised.append(run_controller(grid, T, s[ok], g[ok], delta, 2 * d[ok] + 10, rows=ok))
    return _summary(np.concatenate(ds), np.concatenate(realised), len(S))


def _summary(d, steps, pairs):
    err, share = steps - d, (lambda m: float(np.mean(m)) if len(d) else float("nan"))
    hit = np.isfinite(err)
    return {"pairs": pairs, "finite": len(d), "exact": share(err == 0),
            "within_1": share(np.abs(err) <= 1), "within_2": share(np.abs(err) <= 2),
            "never": share(~hit), "max_abs": float(np.max(np.abs(err[hit]), initial=0)),
            "mean_signed": float(np.mean(err[hit])) if hit.any() else float("nan"),
            "d": d, "steps": steps}


def flag_error(grid, starts, gamma, limit=200):
    """The exact controller's realised return from `starts` against `optimal_return`:
    the mean of each, the summary of the steps to the flag (as `discretisation_error`;
    inf beyond the time limit) and the realised returns themselves."""
    opt, _, d = optimal_return(grid, starts, gamma, limit)
    steps = run_controller(grid, grid.flag, starts, max_steps=limit)
    ret = np.where(np.isfinite(steps), -steps, -float(limit))
    out = _summary(np.minimum(d, limit + 1).astype(np.float64), steps, len(starts))
    out.update(optimal_mean=float(opt.mean()), realised_mean=float(ret.mean()), realised=ret)
    return out


# ---- the decomposition: which part of waypoint planning fails (Algorithm 2) -----------

class DiagnosticPlanner(Planner):
    """Algorithm 2 with either of its parts exact: `exact_values` pre-plans and selects
    s_next with V*, R* (`table_pair_values`) instead of the networks, `exact_actions`
    executes the segment to s_next with the exact controller instead of pi_{s_next}.
    Both learned: the planner itself. An episode also counts the waypoint switches, and
    the segments chosen: each choice of w_j is followed until w_j is reached or twice
    the steps predicted at the choice (log_gamma V_{w_j}(s)) have passed. With `commit`
    the episode re-plans only when the chosen segment has ended so (reached, or past twice
    its predicted steps), not at every step: the same W and values under SGM's rule.
    `tables`: D_g (`distances`) of every waypoint, in the order of `waypoints`. A flag
    waypoint is `terminal` (absorbing) for the learned values too, as in the exact model."""

    def __init__(self, agent, waypoints, reward_range, plan, preplanned, grid, tables, delta,
                 exact_values=False, exact_actions=False, commit=False):
        self.grid, self.tables, self.delta = grid, tables, delta
        self.exact_values, self.exact_actions, self.commit = exact_values, exact_actions, commit
        super().__init__(agent, waypoints, reward_range, plan, preplanned=preplanned,
                         terminal=is_terminal(np.asarray(waypoints), grid.env))

    def pairs(self, S, targets):
        """The pair values of S against W: exact (`table_pair_values`), or the planner's."""
        if self.exact_values:
            return table_pair_values(self.grid, self.tables, S, self.gamma)
        return super().pairs(S, targets)

    def start_episode(self):
        super().start_episode()
        self.chosen, self.switches, self.open, self.reached, self.segments = None, 0, [], 0, 0
        self._step = 0

    def act(self, s):
        self._follow(s)
        if self.commit and any(j == self.chosen for j, _ in self.open):  # still pursued
            j, pv = self.chosen, None
        else:
            j, _, pv = self.next_waypoint(s)
            if j != self.chosen or self.commit:  # under commit, a choice after the last ended
                self.switches += self.chosen is not None and j != self.chosen
                V = float(pv["V"][0, j])
                self.open.append((j, self._step + 2 * np.log(V) / np.log(self.gamma) if V > 0 else np.inf))
                self.segments += 1
                self.chosen = j
        self._step += 1
        if self.exact_actions:
            return int(exact_action(self.grid, self.tables[j], np.asarray(s)[None])[0][0])
        if self.exact_values or pv is None:
            return self.agent.act(s, self.W[j])
        return int(pv["a"][0, j])

    def _follow(self, s):
        """Close the segments whose waypoint s reaches (counted) or whose deadline passed."""
        if self.open:
            js = np.array([j for j, _ in self.open])
            hit = reached(np.asarray(s, np.float32), self.W[js], self.delta)
            self.reached += int(hit.sum())
            self.open = [seg for seg, h in zip(self.open, hit) if not h and self._step <= seg[1]]


def plan_value(planner, s, exact_pv_W, exact_pv_s):
    """The exact value of the plan the planner chose from s (Lemma 1, Eq. 1): s -> w_j0 (its
    choice at s), then w -> j*(w) of its pre-plan, each segment worth R*, V*:
    u = R*[w, j*(w)] + V*[w, j*(w)] u[j*(w)] (a linear solve), and R*_{j0}(s) + V*_{j0}(s) u[j0]."""
    sel, rows = planner.selection, np.arange(len(planner.selection))
    A = np.eye(len(sel))
    A[rows, sel] -= exact_pv_W["V"][rows, sel].astype(np.float64)
    u = np.linalg.solve(A, exact_pv_W["R"][rows, sel].astype(np.float64))
    j0 = planner.next_waypoint(s)[0]
    return float(exact_pv_s["R"][0, j0] + exact_pv_s["V"][0, j0] * u[j0])


class Variant(NamedTuple):
    """One variant of the decomposition: which parts are exact, and what W and rule it plans with."""
    exact_values: bool               # V*, R* (`table_pair_values`) in place of the networks
    exact_actions: bool              # the exact controller in place of pi_g
    flag: bool                       # 20 flag states added to W
    reward_from_values: bool = False  # R = r (1 - V) / (1 - gamma) from the learned V
    commit: bool = False             # re-plan only when the chosen segment ends
    ball: bool = False               # W x W valued from the worst cell of each reach ball


VARIANTS = {
    "a": Variant(False, False, False),         # the planner: learned values, learned pi_g
    "a_flag": Variant(False, False, True),     # the same with the flag in W: (b)'s W
    "a_flag_rv": Variant(False, False, True, reward_from_values=True),  # is R the fault?
    "b": Variant(True, False, True),           # exact values, learned pi_g
    "b_commit": Variant(True, False, True, commit=True),  # re-planning only when a segment ends
    "b_ball": Variant(True, False, True, ball=True),      # exact values from ball to ball
    "c": Variant(False, True, False),          # learned values, the exact controller
    "c_flag": Variant(False, True, True),      # the same with the flag in W: (d)'s W
    "d": Variant(True, True, True),            # both exact: planning with this W, re-planned every step
    "d_commit": Variant(True, True, True, commit=True),   # the same committed: is re-planning the fault?
    "d_ball": Variant(True, True, True, ball=True),       # from ball to ball: Lemma 1 as a bound
    "d_noflag": Variant(True, True, False),    # the same without the flag in W: is there a path?
}
# Without the flag in W no plan ends the episode, so every plan is worth -1 / (1 - gamma)
# exactly: (a) against (b) compares two W's; (a_flag) against (b) compares the values.


def decomposition(agent, plan, waypoints, reward_range, preplanned, env, seeds, delta, rng,
                  flags=20):
    """The decomposition of Algorithm 2 on MountainCar at one evaluation: every variant of
    VARIANTS on the same waypoints W (with `flags` flag states added where the variant
    says) and the same start states (`seeds`). Per variant the mean return, discounted
    return and planned V(s0), the exact value of the plan chosen at s0 (`plan_value`),
    the waypoint switches per episode and the share of chosen segments that reached their
    waypoint; and the grid's optimal return and the exact controller's from the starts."""
    grid = Grid(env, delta)
    W = np.asarray(waypoints, np.float32)
    WF = np.concatenate([W, flag_states(grid, flags, rng)])
    tables = distances(grid, WF, delta)
    exact_WF = table_pair_values(grid, tables, WF, agent.cfg.gamma)
    ball_WF = ball_pair_values(grid, tables, WF, delta, agent.cfg.gamma)
    # The learned W + F pre-plan, once for every variant with learned values and the flag
    # (the run's `preplanned` holds W's alone); each planner makes the flag rows absorbing.
    learned_WF = pair_values(agent, WF, WF, targets=agent.cfg.clipped,
                             cutoff=plan.cutoff(agent.cfg.gamma))
    n = len(W)
    starts = []
    for seed in seeds:
        env.reset(seed=seed)
        starts.append(np.array(env.unwrapped.state, np.float64))
    flag = flag_error(grid, np.array(starts), agent.cfg.gamma)
    out = {"exact_optimal_return": flag["optimal_mean"], "exact_controller_return": flag["realised_mean"]}
    for name, v in VARIANTS.items():
        m = len(WF) if v.flag else n
        exact_pv = {k: x[:m, :m] for k, x in (ball_WF if v.ball else exact_WF).items()}
        if v.exact_values:  # R* lies within the bounds, and is R* whatever the run's R
            variant_plan, pre = replace(plan, bounds=False, reward_from_values=False), exact_pv
        else:  # the run's plan, with R from V where the variant says
            variant_plan = replace(plan, reward_from_values=True) if v.reward_from_values else plan
            pre = learned_WF if v.flag else preplanned
        planner = DiagnosticPlanner(agent, WF[:m], reward_range, variant_plan, pre, grid,
                                    tables[:m], delta, v.exact_values, v.exact_actions, v.commit)
        runs, stats = [], []
        for seed in seeds:
            s = env.reset(seed=seed)[0]
            value = plan_value(planner, s, exact_pv, table_pair_values(grid, tables[:m], s[None],
                                                                       agent.cfg.gamma))
            runs.append((*plan_episode(env, planner, seed), value))
            stats.append((planner.switches, planner.reached / max(planner.segments, 1)))
        runs, stats = np.array(runs), np.array(stats)
        out.update({f"dec_{name}_return": float(runs[:, 0].mean()),
                    f"dec_{name}_value_true": float(runs[:, 1].mean()),
                    f"dec_{name}_value_est": float(runs[:, 2].mean()),
                    f"dec_{name}_plan_exact": float(runs[:, 3].mean()),
                    f"dec_{name}_switches": float(stats[:, 0].mean()),
                    f"dec_{name}_segments_reached": float(stats[:, 1].mean())})
    return out


# ---- CartPole: the best possible goal-conditioned return (beside Fig. 1a) -------------

def cartpole_step(env, states, action):
    """CartPole-v1's dynamics (gymnasium's Euler step, its constants read from `env`) for
    a (..., 4) float64 batch of states and an action (0 or 1) or an array of them that
    broadcasts against the batch: (next states (..., 4), terminated (...))."""
    u = env.unwrapped
    x, x_dot, theta, theta_dot = np.moveaxis(states, -1, 0)
    force = np.where(np.asarray(action) == 1, u.force_mag, -u.force_mag)
    cos, sin = np.cos(theta), np.sin(theta)
    temp = (force + u.polemass_length * theta_dot**2 * sin) / u.total_mass
    theta_acc = (u.gravity * sin - cos * temp) / (u.length * (4.0 / 3.0 - u.masspole * cos**2 / u.total_mass))
    x_acc = temp - u.polemass_length * theta_acc * cos / u.total_mass
    nxt = np.stack(np.broadcast_arrays(x + u.tau * x_dot, x_dot + u.tau * x_acc,
                                       theta + u.tau * theta_dot, theta_dot + u.tau * theta_acc), axis=-1)
    terminated = (np.abs(nxt[..., 0]) > u.x_threshold) | (np.abs(nxt[..., 2]) > u.theta_threshold_radians)
    return nxt, terminated


def reach_search(env, state, g, delta, beam=4096, max_steps=500):
    """The first step T <= max_steps at which an action sequence from the simulator state
    `state` (float64) reaches g by the reach test of Sec. 4.1 (`gcplan.reached` on the float32
    observation, counted also on the step that ends the episode, as `gc_evaluate` does).

    Breadth first over both actions at every step: exhaustive while at most `beam` states
    are alive, then a beam search that keeps the `beam` living states nearest g
    (`goal_distance`). Returns (T or None, the actions (T,) or None, complete): complete
    is the last step up to which every action sequence was checked, so gamma^T is the
    best possible return if T <= complete + 1, and none exists if every sequence ended
    (the pole fell) by then (complete = max_steps, T None)."""
    frontier, levels, complete, exhaustive = np.asarray(state, np.float64)[None], [], 0, True
    for t in range(1, max_steps + 1):
        n = len(frontier)
        nxt, ended = cartpole_step(env, frontier[None], np.array([[0], [1]]))
        nxt, ended = nxt.reshape(-1, 4), ended.reshape(-1)  # row k: action k // n from state k % n
        distance = goal_distance(nxt.astype(np.float32), g, delta)
        hit = np.flatnonzero(distance <= 1.0)  # gcplan.reached, its distance kept to rank by
        if len(hit):
            k = int(hit[0])
            actions, p = [k // n], k % n
            for acts, parents in reversed(levels):  # back to s_0
                actions.append(int(acts[p]))
                p = int(parents[p])
            return t, np.array(actions[::-1]), complete
        complete = t if exhaustive else complete
        alive = np.flatnonzero(~ended)
        if len(alive) == 0:  # every sequence kept has ended: proven unreachable if all were kept
            return None, None, max_steps if exhaustive else complete
        if len(alive) > beam:
            alive, exhaustive = alive[np.argpartition(distance[alive], beam)[:beam]], False
        levels.append((alive // n, alive % n))
        frontier = nxt[alive]
    return None, None, complete


def best_gc_return(env, delta, rng, goals=200, beam=4096, gamma=0.99, d_range=(1.0, 10.0)):
    """Beside Fig. 1a: bounds on the best possible goal-conditioned return E[gamma^T] on the
    paper's goals (Sec. 4.1: g = s_0 + d delta z from reset states, as `gc_evaluate` draws
    them) on CartPole, over the whole episode. CartPole is deterministic, so the best
    closed-loop return is the best open-loop one, which `reach_search` looks for: a goal
    reached at step T counts gamma^T in the lower bound (an action sequence achieves it);
    in the upper bound gamma^T if no shorter sequence was left unchecked, else
    gamma^(complete + 1), and 0 if it is proven unreachable. Returns (lower, upper)."""
    max_steps = env.spec.max_episode_steps
    lower = upper = 0.0
    for _ in range(goals):
        s0, _ = env.reset(seed=int(rng.integers(2**31)))
        g = sample_goal(np.asarray(s0, np.float32), delta, rng, d_range)
        T, _, complete = reach_search(env, env.unwrapped.state, g, delta, beam, max_steps)
        if T is not None:
            lower += gamma**T
        if complete < max_steps:
            upper += gamma ** (T if T is not None and T <= complete + 1 else complete + 1)
    return lower / goals, upper / goals


def pi_g_choices(env, agent, state, g, delta, max_steps=150, beam=4096, horizon=150):
    """Beside Fig. 1a: where greedy pi_g leaves the fastest way to g on CartPole. pi_g,
    a_t = argmax_a Q(s_t, a, g), runs from the simulator state `state` (float64) on the
    exact dynamics until s_t reaches g, the pole falls or max_steps pass; at every s_t
    on the way each action's exact steps to g are

        T*_a(s_t) = 1 if s'_a reaches g, inf if s'_a ends the episode, else 1 + T*(s'_a),

    T*(s) the first step of `reach_search` (inf if none within `horizon`; beyond the steps
    its beam checked exhaustively, an upper bound). pi_g's action is optimal where
    T*_{a_t} = min_a T*_a; the choice matters (is decisive) where T*_0 != T*_1; and
    V*_g(s_t) = gamma^(min_a T*_a), the optimal V_g(s) = E[gamma^T] of Sec. 3.2, which
    max_a Q(s_t, a, g) estimates; the reach test is Sec. 4.1's (`gcplan.reached`).
    Returns (T_star (n, 2), actions (n,), Q (n, 2)) for pi_g's n steps."""
    x, T_star, actions, Q = np.array(state, np.float64), [], [], []
    for _ in range(max_steps):
        q = agent.q_values(x.astype(np.float32), g)[0]
        a = int(np.argmax(q))
        nxt, ended = cartpole_step(env, x[None], np.array([[0], [1]]))  # both actions
        T = []
        for s2, end in zip(nxt[:, 0], ended[:, 0]):
            if reached(s2.astype(np.float32), g, delta):  # on the ending step too, as gc_evaluate
                T.append(1.0)
            elif end:
                T.append(np.inf)
            else:
                t = reach_search(env, s2, g, delta, beam, horizon)[0]
                T.append(np.inf if t is None else 1.0 + t)
        T_star.append(T), actions.append(a), Q.append(q)
        x = nxt[a, 0]
        if T[a] == 1.0 or ended[a, 0]:
            break
    return np.array(T_star), np.array(actions), np.array(Q, np.float64)


# ---- CartPole: the planner's segments against pi_g on the exact dynamics --------------

def pi_g_segments(env, agent, S, G, delta, max_steps=200):
    """pi_{G_i} (greedy) run from each simulator state S_i (float64) on CartPole's exact
    dynamics (`cartpole_step`), all i at once: T_i, the first step whose state reaches
    G_i (the reach test on the float32 observation, on the falling step too), inf if the
    pole falls first or max_steps pass; and R_i = sum_{t < end} gamma^t r_t, the return
    until the segment ends (CartPole pays r = 1 at every step, the falling one too).
    pi_g's true V_{G_i}(S_i) = E[gamma^T] is then gamma^T_i (0 if unreached), its
    R_{G_i}(S_i) R_i (when reached, or when the pole falls)."""
    S, G, gamma = np.array(S, np.float64), np.asarray(G, np.float32), agent.cfg.gamma
    T, R, alive = np.full(len(S), np.inf), np.zeros(len(S)), np.arange(len(S))
    for t in range(1, max_steps + 1):
        if len(alive) == 0:
            break
        a, _ = agent.policy_values(agent.inputs(S[alive].astype(np.float32), G[alive]))
        S[alive], fell = cartpole_step(env, S[alive], a)
        R[alive] += gamma ** (t - 1)
        hit = reached(S[alive].astype(np.float32), G[alive], delta)
        T[alive[hit]] = t
        alive = alive[~(hit | fell)]
    return T, R


def cartpole_plan_check(agent, plan, waypoints, reward_range, preplanned, env, seeds, delta,
                        max_steps=200):
    """Where the planned V(s0) of Sec. 4.3 goes wrong on CartPole, with the exact dynamics:
    the planner `plan` on W (the run's pre-plan), and for every waypoint w the segment
    w -> w_j* its DP chose (`Planner.selection`), run by pi_{w_j*} (`pi_g_segments`).
      exact_seg_reached: the share of waypoints whose chosen segment pi_g reaches;
      exact_seg_V_ratio, exact_seg_R_ratio: over those segments, the median of the
        planner's V and R as its backup evaluates them (`Planner.selected`; the
        pessimistic min(V, V'), min(R, R')) over the true gamma^T and R;
      exact_plan_value: the mean over the start states (`seeds`) of the plan chosen at
        s0 valued by Lemma 1 with the true segment values (`plan_value`): the plan's
        worth executed segment by segment by pi_g, an unreached segment ending it."""
    planner = Planner(agent, waypoints, reward_range, plan, preplanned=preplanned)
    W, gamma = planner.W, agent.cfg.gamma
    T, R = pi_g_segments(env, agent, W, W[planner.selection], delta, max_steps)
    V = gamma ** T  # 0 where unreached (T = inf)
    n, rows = len(W), np.arange(len(W))
    true_W = {"R": np.zeros((n, n)), "V": np.zeros((n, n))}
    true_W["R"][rows, planner.selection], true_W["V"][rows, planner.selection] = R, V
    ok = np.isfinite(T)
    R_plan, V_plan = (np.asarray(x, np.float64)[ok] for x in planner.selected)
    values = []
    for seed in seeds:
        s = env.reset(seed=seed)[0]
        j0 = planner.next_waypoint(s)[0]
        T0, R0 = pi_g_segments(env, agent, np.array(env.unwrapped.state)[None], W[[j0]], delta,
                               max_steps)
        true_s = {"R": np.zeros((1, n)), "V": np.zeros((1, n))}
        true_s["R"][0, j0] = R0[0]
        true_s["V"][0, j0] = gamma ** T0[0]
        values.append(plan_value(planner, s, true_W, true_s))
    nan = float("nan")
    return {"exact_seg_reached": float(ok.mean()),
            "exact_seg_V_ratio": float(np.median(V_plan / V[ok])) if ok.any() else nan,
            "exact_seg_R_ratio": float(np.median(R_plan / R[ok])) if ok.any() else nan,
            "exact_plan_value": float(np.mean(values))}
