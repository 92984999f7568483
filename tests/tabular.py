"""Exact tabular toolkit for testing the waypoint planner (`planner.solve`).

Everything here is plain NumPy and, apart from value iteration (converged to 1e-12 and
then polished by exact policy iteration), exact: values come from linear solves.

Conventions (Sec. 3.2 / 3.3 / Appendix B of the paper)
------------------------------------------------------
A finite MDP has S states and A actions:

* ``P[s, a, s']``  transition probabilities, each row ``P[s, a, :]`` sums to 1;
* ``r[s, a]``      the external reward received on the transition out of s with action a;
* ``terminal[s]``  boolean mask. Terminal states absorb (``P[t, a, t] = 1``, ``r[t, a] = 0``).
  The reward of the transition *into* a terminal state is received, after that the
  episode is over: no more reward, and (for goal reaching) no goal can be reached.

The discount is ``gamma`` in (0, 1). For a start state s the episode starts at t = 0;
a reward r_t collected on the transition s_t -> s_{t+1} is discounted by gamma^t.

The goal-reaching MDP M_g (Sec. 3.2) has the reward 1[s_{t+1} = g] and ends when g is
(re-)entered or a terminal state is entered. T >= 1 is the first time t >= 1 with
s_t = g (so a start state s = g has to *re-enter* g), and

    V_g(s) = E[gamma^T]                           (gamma^T := 0 if g is never reached)
    R_g(s) = E[sum_{t=0}^{T'-1} gamma^t r_t]      (T' = min(T, time of termination))

are the two quantities of Lemma 1. For a terminal start state both are 0.

Waypoints are a list W of states; matrices follow `planner.solve`:
``R[i, j] = R_{W[j]}(W[i])``, ``V[i, j] = V_{W[j]}(W[i])``; policies are stored as an
integer array ``policies[j, s]`` = the action of pi_{W[j]} in state s.
"""
from dataclasses import dataclass
import math

import numpy as np

__all__ = [
    "MDP", "Waypoints", "random_deterministic_mdp", "random_stochastic_mdp",
    "optimal_goal_policy", "goal_values", "waypoint_matrices", "optimal_value",
    "optimal_policy",
    "policy_value", "plan_execution_value", "finite_plan_return", "simulate_plan",
    "finite_plan_return_lemma1", "exact_waypoint_value",
]

VI_TOL = 1e-12   # value-iteration stopping tolerance (max-norm change)
TIE_TOL = 1e-9   # actions whose Q is within TIE_TOL * (1 + |max Q|) of the max are ties


# ---- MDPs ----------------------------------------------------------------------------

@dataclass(frozen=True)
class MDP:
    """A finite MDP: P[s, a, s'], r[s, a], terminal[s] (see the module docstring)."""
    P: np.ndarray
    r: np.ndarray
    terminal: np.ndarray

    def __post_init__(self):
        P = np.asarray(self.P, dtype=float)
        r = np.asarray(self.r, dtype=float)
        term = np.asarray(self.terminal, dtype=bool)
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "r", r)
        object.__setattr__(self, "terminal", term)
        S, A = r.shape
        if P.shape != (S, A, S) or term.shape != (S,):
            raise ValueError(f"inconsistent shapes P {P.shape}, r {r.shape}, terminal {term.shape}")
        if np.any(P < 0) or not np.allclose(P.sum(axis=2), 1.0, atol=1e-12):
            raise ValueError("P[s, a, :] must be probability vectors")
        for t in np.flatnonzero(term):
            if not np.all(P[t, :, t] == 1.0) or np.any(r[t] != 0.0):
                raise ValueError(f"terminal state {t} must absorb with zero reward")

    @property
    def S(self):
        return self.r.shape[0]

    @property
    def A(self):
        return self.r.shape[1]


def _rng(rng):
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _pick_terminals(rng, S, n_terminal):
    n_terminal = int(min(max(n_terminal, 0), S - 1))  # keep at least one live state
    terminal = np.zeros(S, bool)
    terminal[rng.choice(S, size=n_terminal, replace=False)] = True
    return terminal


def _make_absorbing(P, r, terminal):
    for t in np.flatnonzero(terminal):
        P[t] = 0.0
        P[t, :, t] = 1.0
        r[t] = 0.0


def random_deterministic_mdp(rng, S, A, n_terminal=0, reward_range=(-1.0, 1.0)):
    """A deterministic MDP in which, from every non-terminal state, the A actions lead to
    A pairwise distinct next states (Sec. 3.3: "no two actions will lead to the same
    state"; needs A <= S). Self-loops are allowed.

        P[s, a, next[s, a]] = 1,   next[s, a] != next[s, b] for a != b,
        r[s, a] ~ Unif(reward_range),

    `n_terminal` states (at most S - 1) are terminal: absorbing, reward 0.
    `rng` is a numpy Generator or a seed.
    """
    rng = _rng(rng)
    if A > S:
        raise ValueError("distinct next states need A <= S")
    terminal = _pick_terminals(rng, S, n_terminal)
    P = np.zeros((S, A, S))
    for s in range(S):
        nxt = rng.choice(S, size=A, replace=False)
        P[s, np.arange(A), nxt] = 1.0
    r = rng.uniform(*reward_range, size=(S, A))
    _make_absorbing(P, r, terminal)
    return MDP(P, r, terminal)


def random_stochastic_mdp(rng, S, A, n_terminal=1, density=0.5, reward_range=(-1.0, 1.0)):
    """A general stochastic MDP. For each (s, a) the support of P[s, a, :] is a random
    subset of the states (each state kept with probability `density`, at least one),
    with Dirichlet(1) probabilities on it:

        P[s, a, :] ~ Dirichlet(1) on supp(s, a),   r[s, a] ~ Unif(reward_range).

    `n_terminal` states (at most S - 1) are terminal: absorbing, reward 0. Sparse supports
    make some goals unreachable (V_g = 0) and some transitions deterministic.
    `rng` is a numpy Generator or a seed.
    """
    rng = _rng(rng)
    terminal = _pick_terminals(rng, S, n_terminal)
    P = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            support = np.flatnonzero(rng.random(S) < density)
            if support.size == 0:
                support = rng.choice(S, size=1)
            P[s, a, support] = rng.dirichlet(np.ones(support.size))
    P /= P.sum(axis=2, keepdims=True)
    r = rng.uniform(*reward_range, size=(S, A))
    _make_absorbing(P, r, terminal)
    return MDP(P, r, terminal)


# ---- generic exact machinery ---------------------------------------------------------
#
# Every value below solves an equation of the form
#     X(s) = c[s, a] + gamma * sum_{s'} C[s, a, s'] X(s'),        a = pi(s) or argmax_a,
# where C is the *continuation* kernel: P with the transitions that end the episode
# (into a terminal state, or into the goal) removed, and with rows of terminal start
# states zeroed (together with c), so X(terminal) = 0.

def _continuation(mdp, stop):
    """C[s, a, s'] = P[s, a, s'] * (not stop[s']) for non-terminal s, 0 for terminal s."""
    C = mdp.P * (~stop)[None, None, :]
    C[mdp.terminal] = 0.0
    return C


def _evaluate(c, C, pi, gamma):
    """Exact X = (I - gamma C_pi)^{-1} c_pi with c_pi[s] = c[s, pi(s)], C_pi[s] = C[s, pi(s)]."""
    S = c.shape[0]
    rows = np.arange(S)
    return np.linalg.solve(np.eye(S) - gamma * C[rows, pi], c[rows, pi])


def _greedy(Q):
    """Deterministic tie-break: the lowest action index within TIE_TOL of the row max."""
    best = Q.max(axis=1, keepdims=True)
    return np.argmax(Q >= best - TIE_TOL * (1.0 + np.abs(best)), axis=1)


def _optimize(c, C, gamma, tol=VI_TOL, max_iters=100_000):
    """Optimal deterministic policy of X(s) = max_a c[s, a] + gamma sum_s' C[s, a, s'] X(s').

    Value iteration from X = 0 until max|X_new - X| <= tol, greedy policy (deterministic
    tie-break), then exact policy iteration that only switches an action when it is
    strictly better (by more than TIE_TOL), so the result is optimal up to TIE_TOL (exactly
    optimal unless two actions are within TIE_TOL) and deterministic. Returns (pi, X_pi)
    with X_pi the exact value of pi."""
    X = np.zeros(c.shape[0])
    for _ in range(max_iters):
        X_new = (c + gamma * (C @ X)).max(axis=1)
        done = np.max(np.abs(X_new - X)) <= tol
        X = X_new
        if done:
            break
    pi = _greedy(c + gamma * (C @ X))
    rows = np.arange(c.shape[0])
    for _ in range(1000):
        X = _evaluate(c, C, pi, gamma)
        Q = c + gamma * (C @ X)
        best = Q.max(axis=1)
        better = best > Q[rows, pi] + TIE_TOL * (1.0 + np.abs(best))
        if not better.any():
            return pi, X
        pi = np.where(better, _greedy(Q), pi)
    raise RuntimeError("policy iteration did not terminate")


def _goal_kernel(mdp, g, gamma):
    """(c, C) of M_g: c[s, a] = gamma P[s, a, g] (for non-terminal s), C stops at g or terminal."""
    stop = mdp.terminal.copy()
    stop[g] = True
    C = _continuation(mdp, stop)
    c = gamma * mdp.P[:, :, g]
    c[mdp.terminal] = 0.0
    return c, C


# ---- goal-conditioned quantities (Sec. 3.2, Lemma 1) ----------------------------------

def optimal_goal_policy(mdp, g, gamma):
    """Optimal deterministic policy of the goal-reaching MDP M_g (Sec. 3.2), by value
    iteration on

        V_g(s) = max_a sum_{s'} P[s, a, s'] gamma (1 if s' == g else
                                                   (0 if terminal(s') else V_g(s'))),

    V_g(terminal) = 0, converged to 1e-12 and polished by exact policy iteration. Ties are
    broken deterministically (lowest action index). Returns an int array pi[s].
    """
    c, C = _goal_kernel(mdp, g, gamma)
    pi, _ = _optimize(c, C, gamma)
    return pi


def goal_values(mdp, policy_g, g, gamma):
    """Exact (R_g, V_g) of the deterministic policy `policy_g` (pi[s]) for goal g:

        V_g(s) = gamma P[s, pi, g] + gamma sum_{s' != g, not terminal} P[s, pi, s'] V_g(s')
               = E[gamma^T],
        R_g(s) = r[s, pi] + gamma sum_{s' != g, not terminal} P[s, pi, s'] R_g(s')
               = E[sum_{t < T'} gamma^t r_t],

    both 0 at a terminal start state; s == g as a start state means re-entering g (T >= 1).
    Each is one linear solve (I - gamma C_pi) X = c_pi (V_g is clipped to [0, gamma] to
    remove round-off).
    """
    pi = np.asarray(policy_g, dtype=int)
    c, C = _goal_kernel(mdp, g, gamma)
    # 0 <= V_g <= gamma holds exactly; the clip only removes round-off (e.g. -1e-18)
    V = np.clip(_evaluate(c, C, pi, gamma), 0.0, gamma)
    r = mdp.r.copy()
    r[mdp.terminal] = 0.0
    R = _evaluate(r, C, pi, gamma)
    return R, V


@dataclass(frozen=True)
class Waypoints:
    """W (states), R[i, j] = R_{W[j]}(W[i]), V[i, j] = V_{W[j]}(W[i]), policies[j, s]."""
    W: np.ndarray
    R: np.ndarray
    V: np.ndarray
    policies: np.ndarray


def _waypoint_list(mdp, W):
    return np.arange(mdp.S) if W is None else np.asarray(W, dtype=int)


def waypoint_matrices(mdp, gamma, W=None, policies=None):
    """The planner's inputs over the waypoint list W (default: all states):

        R[i, j] = R_{W[j]}(W[i]),   V[i, j] = V_{W[j]}(W[i])   (goal_values of pi_{W[j]}),

    with pi_{W[j]} = optimal_goal_policy(mdp, W[j], gamma) unless `policies` (an int
    array policies[j, s]) is given. Returns a `Waypoints`."""
    W = _waypoint_list(mdp, W)
    if policies is None:
        policies = np.stack([optimal_goal_policy(mdp, g, gamma) for g in W])
    policies = np.asarray(policies, dtype=int)
    R = np.empty((len(W), len(W)))
    V = np.empty((len(W), len(W)))
    for j, g in enumerate(W):
        Rg, Vg = goal_values(mdp, policies[j], g, gamma)
        R[:, j], V[:, j] = Rg[W], Vg[W]
    return Waypoints(W, R, V, policies)


# ---- external values ------------------------------------------------------------------

def _external_kernel(mdp):
    r = mdp.r.copy()
    r[mdp.terminal] = 0.0
    return r, _continuation(mdp, mdp.terminal)


def optimal_value(mdp, gamma):
    """V*(s) of the external reward, by value iteration (then exact policy iteration):

        V*(s) = max_a r[s, a] + gamma sum_{s' not terminal} P[s, a, s'] V*(s'),
        V*(terminal) = 0.
    """
    c, C = _external_kernel(mdp)
    _, X = _optimize(c, C, gamma)
    return X


def optimal_policy(mdp, gamma):
    """An optimal deterministic policy pi*[s] of the external reward (greedy w.r.t. V*,
    see `optimal_value`; lowest action index among ties)."""
    c, C = _external_kernel(mdp)
    pi, _ = _optimize(c, C, gamma)
    return pi


def policy_value(mdp, pi, gamma):
    """Exact external value of a stationary deterministic policy pi[s]:
    X(s) = r[s, pi] + gamma sum_{s' not terminal} P[s, pi, s'] X(s'), X(terminal) = 0."""
    c, C = _external_kernel(mdp)
    return _evaluate(c, C, np.asarray(pi, dtype=int), gamma)


# ---- executing plans in the primitive MDP ---------------------------------------------

def plan_execution_value(mdp, policies, choice, gamma, W=None, full=False):
    """Exact expected external return of *executing* the stationary waypoint plan
    `choice` (after reaching W[k], the next target is W[choice[k]]) with the goal
    policies `policies[k, s]`, on the augmented Markov chain over (s, k) = (state,
    current target index):

        X(s, k) = r[s, a] + gamma sum_{s' not terminal} P[s, a, s']
                            * (X(s', choice[k]) if s' == W[k] else X(s', k)),
        a = policies[k, s],   X(terminal, k) = 0.

    One linear solve of size S * len(W). This is a primitive-level computation: it does not
    use R_g or V_g, so comparing it with the waypoint DP checks Lemma 1 / Eq. 1.
    Returns x[i] = X(W[i], choice[i]), the value of the plan started at waypoint i
    (and the whole X[s, k] as well if `full`)."""
    W = _waypoint_list(mdp, W)
    choice = np.asarray(choice, dtype=int)
    pol = np.asarray(policies, dtype=int)
    S, K = mdp.S, len(W)
    n = S * K
    idx = lambda s, k: k * S + s  # noqa: E731
    M = np.zeros((n, n))
    c = np.zeros(n)
    states = np.arange(S)
    for k in range(K):
        a = pol[k]
        Pa = mdp.P[states, a] * (~mdp.terminal)[None, :]     # (s, s') continuing transitions
        Pa[mdp.terminal] = 0.0
        rows = idx(states, k)
        c[rows] = np.where(mdp.terminal, 0.0, mdp.r[states, a])
        stay = Pa.copy()
        stay[:, W[k]] = 0.0
        M[np.ix_(rows, idx(states, k))] += gamma * stay
        M[rows, idx(W[k], choice[k])] += gamma * Pa[:, W[k]]
    X = np.linalg.solve(np.eye(n) - M, c).reshape(K, S).T   # X[s, k]
    x = X[W, choice]
    return (x, X) if full else x


def finite_plan_return(mdp, policies, plan, gamma, W=None):
    """Exact expected external return of executing the finite plan
    (W[plan[0]], W[plan[1]], ..., W[plan[L]]): run pi_{W[plan[1]]} from W[plan[0]] until
    W[plan[1]] is reached, then pi_{W[plan[2]]}, ..., and stop once W[plan[L]] is reached
    (or a terminal state is entered). Augmented chain over (s, stage l = 1..L):

        Y(s, l) = r[s, a] + gamma sum_{s' not terminal} P[s, a, s']
                            * (Y(s', l + 1) if s' == W[plan[l]] else Y(s', l)),
        a = policies[plan[l], s],   Y(s, L + 1) = 0,   Y(terminal, l) = 0;

    returns Y(W[plan[0]], 1) (0 for L = 0). `plan` holds indices into W (default W = all
    states, so plan entries are states)."""
    W = _waypoint_list(mdp, W)
    plan = np.asarray(plan, dtype=int)
    pol = np.asarray(policies, dtype=int)
    L = len(plan) - 1
    if L <= 0:
        return 0.0
    S = mdp.S
    n = S * L
    M = np.zeros((n, n))
    c = np.zeros(n)
    states = np.arange(S)
    for l in range(1, L + 1):
        k = plan[l]
        w = W[k]
        a = pol[k]
        Pa = mdp.P[states, a] * (~mdp.terminal)[None, :]
        Pa[mdp.terminal] = 0.0
        rows = (l - 1) * S + states
        c[rows] = np.where(mdp.terminal, 0.0, mdp.r[states, a])
        stay = Pa.copy()
        stay[:, w] = 0.0
        M[np.ix_(rows, rows)] += gamma * stay
        if l < L:
            M[rows, l * S + w] += gamma * Pa[:, w]
    Y = np.linalg.solve(np.eye(n) - M, c)
    return float(Y[W[plan[0]]])


def finite_plan_return_lemma1(R, V, plan):
    """The return of a finite plan by Lemma 1 / Eq. 1, on waypoint matrices:

        R(p) = R_{s_1}(s_0) + V_{s_1}(s_0) R(p'),   R((s_L)) = 0,

    i.e. R(p) = sum_{i<L} (prod_{j<i} V[plan[j], plan[j+1]]) R[plan[i], plan[i+1]]."""
    plan = list(plan)
    total = 0.0
    for i in reversed(range(len(plan) - 1)):
        total = R[plan[i], plan[i + 1]] + V[plan[i], plan[i + 1]] * total
    return float(total)


def simulate_plan(mdp, policies, plan, gamma, n_episodes, rng, W=None, horizon=None):
    """Monte-Carlo returns of executing the finite plan of `finite_plan_return`:
    `n_episodes` independent episodes (vectorised), each the discounted sum
    sum_t gamma^t r_t until W[plan[L]] is reached, a terminal state is entered, or
    `horizon` steps have passed. The default horizon makes the truncation bias
    gamma^H max|r| / (1 - gamma) < 1e-13. `rng` is a numpy Generator or a seed.
    Returns the per-episode returns (shape (n_episodes,))."""
    rng = _rng(rng)
    W = _waypoint_list(mdp, W)
    plan = np.asarray(plan, dtype=int)
    pol = np.asarray(policies, dtype=int)
    L = len(plan) - 1
    S = mdp.S
    rmax = float(np.max(np.abs(mdp.r))) if mdp.r.size else 0.0
    if horizon is None:
        horizon = 1 if rmax == 0 else max(1, math.ceil(
            math.log(1e-13 * (1 - gamma) / rmax) / math.log(gamma)))
    cumP = np.cumsum(mdp.P, axis=2)
    cumP[..., -1] = 1.0
    s = np.full(n_episodes, W[plan[0]], dtype=int)
    stage = np.ones(n_episodes, dtype=int)
    G = np.zeros(n_episodes)
    disc = np.ones(n_episodes)
    alive = np.full(n_episodes, L >= 1) & ~mdp.terminal[s]
    for _ in range(horizon):
        live = np.flatnonzero(alive)
        if live.size == 0:
            break
        k = plan[stage[live]]
        st = s[live]
        a = pol[k, st]
        G[live] += disc[live] * mdp.r[st, a]
        disc[live] *= gamma
        u = 1.0 - rng.random(live.size)          # in (0, 1]
        nxt = np.sum(cumP[st, a] < u[:, None], axis=1)
        reached = nxt == W[k]
        stage[live] += reached
        s[live] = nxt
        alive[live] = ~mdp.terminal[nxt] & (stage[live] <= L)
    return G


# ---- an independent exact solver of the waypoint Bellman equation (Eq. 2) --------------

def exact_waypoint_value(R, V, max_iters=1000):
    """The exact solution of Eq. 2, v[i] = max_j R[i, j] + V[i, j] v[j] (0 <= V < 1), by
    policy iteration over choices c[i]: evaluate v = R[i, c_i] + V[i, c_i] v[c_i] with a
    linear solve, switch c[i] only where some j is strictly better (by > 1e-12 relative).
    Returns (v, c)."""
    R = np.asarray(R, dtype=float)
    V = np.asarray(V, dtype=float)
    n = len(R)
    rows = np.arange(n)
    c = np.argmax(R, axis=1)
    for _ in range(max_iters):
        M = np.eye(n)
        M[rows, c] -= V[rows, c]
        v = np.linalg.solve(M, R[rows, c])
        Q = R + V * v[None, :]
        best = Q.max(axis=1)
        better = best > Q[rows, c] + 1e-12 * (1.0 + np.abs(best))
        if not better.any():
            return v, c
        c = np.where(better, np.argmax(Q, axis=1), c)
    raise RuntimeError("policy iteration did not terminate")


# ---- shortest goal-reaching times of a deterministic MDP (appended) --------------------

def successor_table(mdp):
    """next[s, a]: the unique successor of s under a in a deterministic MDP (every row
    P[s, a, :] a unit vector); a ValueError if some row is not."""
    if not np.all((mdp.P == 0.0) | (mdp.P == 1.0)):
        raise ValueError("the MDP is not deterministic")
    return np.argmax(mdp.P, axis=2)


def shortest_steps(mdp):
    """d*(s, g) for every pair of a deterministic MDP, by breadth-first search: the least
    T >= 1 such that some action sequence from s enters g at step T without entering a
    terminal state before (entering g itself ends the episode, terminal or not), with
    np.inf where no sequence does, and for a terminal start state. Then (Sec. 3.2)

        V*_g(s) = gamma^{d*(s, g)}      (gamma^inf := 0),

    the optimal value of the goal-reaching MDP M_g of the module docstring: s == g has
    to re-enter g (T >= 1). Returns an (S, S) float array D[s, g]."""
    nxt = successor_table(mdp)
    S = mdp.S
    D = np.full((S, S), np.inf)
    for s in np.flatnonzero(~mdp.terminal):
        level, seen, T = np.unique(nxt[s]), np.zeros(S, bool), 1
        while level.size:
            new = level[~seen[level]]
            seen[new] = True
            D[s, new] = T
            live = new[~mdp.terminal[new]]  # an episode goes on only from non-terminal states
            level, T = np.unique(nxt[live]), T + 1
    return D


__all__ += ["successor_table", "shortest_steps"]
