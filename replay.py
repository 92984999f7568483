"""Replay buffer with hindsight relabeling (Sec. 3.2 and the storing loop of Algorithm 1).

A transition is `(s, a, r, r_g, s', g, terminated)`: `r` is the external reward of the
environment, `r_g = 1[s' reached g]` the goal-conditioned reward of Sec. 3.2. Each also
keeps `reach_steps`, the k >= 1 steps after which its own stored trajectory reached g
(0: it did not), the data of the hindsight bound (`AgentConfig.hindsight_bound`).
`terminated` is the environment's own termination only: a time-limit truncation is
stored as non-terminal, because "to maintain the Markovity, when making updates we
treat terminating transitions due to timeout as non-terminating transitions" (Sec. 4.1).

Beyond the paper, off by default: minibatch goals drawn from the buffer (`random_goals`)
or from its terminal states (`terminal_goals`), n-step rows (`n_step`), and the rows a
policy head imitates (`reached_rows`).
"""
import numpy as np


class ReplayBuffer:
    """A preallocated ring buffer: once full, new transitions overwrite the oldest."""

    def __init__(self, capacity, state_dim, dtype=np.float32):
        if capacity < 1:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.capacity, self.size, self.next = int(capacity), 0, 0
        self.s = np.zeros((capacity, state_dim), dtype)
        self.s2 = np.zeros((capacity, state_dim), dtype)
        self.g = np.zeros((capacity, state_dim), dtype)
        self.a = np.zeros(capacity, np.int64)
        self.r = np.zeros(capacity, dtype)
        self.r_g = np.zeros(capacity, dtype)
        self.terminated = np.zeros(capacity, bool)
        self.reach_steps = np.zeros(capacity, np.int64)
        self._terminal_states = None  # terminal_states(), made again after every add

    def __len__(self):
        return self.size

    def add(self, s, a, r, r_g, s2, g, terminated, reach_steps=0):
        """Store a batch of T transitions (arrays with leading dimension T)."""
        T = len(a)
        if T > self.capacity:
            raise ValueError(f"cannot store {T} transitions in a buffer of {self.capacity}")
        idx = (self.next + np.arange(T)) % self.capacity
        self.s[idx], self.a[idx], self.r[idx], self.r_g[idx] = s, a, r, r_g
        self.s2[idx], self.g[idx], self.terminated[idx] = s2, g, terminated
        self.reach_steps[idx] = reach_steps
        self.next = (self.next + T) % self.capacity
        self.size = min(self.size + T, self.capacity)
        self._terminal_states = None

    def sample(self, batch_size, rng):
        """A uniform minibatch (with replacement) as a dict of arrays; `idx` holds the
        slots the rows came from (for `n_step`)."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return {"s": self.s[idx], "a": self.a[idx], "r": self.r[idx], "r_g": self.r_g[idx],
                "s2": self.s2[idx], "g": self.g[idx], "terminated": self.terminated[idx],
                "reach_steps": self.reach_steps[idx], "idx": idx}

    def reward_range(self):
        """(r_lo, r_hi): the smallest and largest external reward stored so far; a
        ValueError if a stored reward is NaN or infinite."""
        if self.size == 0:
            raise ValueError("the reward range of an empty replay buffer is undefined")
        r = self.r[:self.size]
        lo, hi = float(r.min()), float(r.max())  # NaN if any reward is NaN
        if not (np.isfinite(lo) and np.isfinite(hi)):
            bad = np.flatnonzero(~np.isfinite(r))
            raise ValueError(f"{len(bad)} stored rewards are not finite (first at slot {bad[0]}): "
                             "the reward range is undefined")
        return lo, hi

    def sample_states(self, n, rng):
        """n distinct visited states (the waypoint set W of Sec. 4.2), fewer if fewer are stored."""
        if self.size == 0:
            raise ValueError("cannot sample waypoints from an empty replay buffer")
        idx = rng.choice(self.size, size=min(n, self.size), replace=False)
        return self.s[idx].copy()

    def terminal_states(self):
        """The stored s' at which the environment terminated (MountainCar's flag, CartPole's
        fallen pole), in slot order: the goals of `terminal_goals` and the terminal
        waypoints of `run.Experiment.terminal_waypoints` (beyond the paper). Kept between
        adds, since a minibatch may ask for it at every update."""
        if self._terminal_states is None:
            self._terminal_states = self.s2[:self.size][self.terminated[:self.size]]
        return self._terminal_states


def her_goals(states, goal, K, rng, p_keep=0.5):
    """Goals of Algorithm 1's storing loop for an episode `states = (s_0, ..., s_T)`:

    for each t < T, with probability `p_keep` (0.5) g_t = g (the episode's goal),
    else g_t = s_{t'} with t' ~ Unif[t+1, min(t+K, T)] (a future state of the same
    episode, at most K steps ahead; K = None: any future state of the episode, HER's
    "future" strategy). Returns `(goals, source)`, `source[t]` being t' or -1 where the
    real goal was kept.
    """
    states = np.asarray(states)
    T = len(states) - 1
    K = T if K is None else K
    if T < 1 or K < 1:
        raise ValueError(f"need an episode of at least one step and K >= 1, got T={T}, K={K}")
    t = np.arange(T)
    last = np.minimum(t + K, T)
    future = t + 1 + np.floor(rng.random(T) * (last - t)).astype(np.int64)
    keep = rng.random(T) < p_keep
    source = np.where(keep, -1, future)
    goals = np.where(keep[:, None], np.asarray(goal, states.dtype)[None, :], states[future])
    return goals, source


def store_episode(buffer, states, actions, rewards, terminated, goal, K, rng, reached, p_keep=0.5):
    """Relabel one goal episode with `her_goals`, label r_g = 1[s_{t+1} reached g_t]
    with the reach test `reached(s, g)`, and store its T transitions in `buffer`, each
    with the steps after which this trajectory reached its goal: t' - t for g_t = s_{t'},
    T - t for the real goal where s_T reached it, else 0.

    `terminated[t]` is True only where the environment itself terminated at s_{t+1}.
    """
    states = np.asarray(states)
    goals, source = her_goals(states, goal, K, rng, p_keep)
    r_g = reached(states[1:], goals).astype(buffer.r_g.dtype)
    t, T = np.arange(len(goals)), len(goals)
    real = T - t if reached(states[-1], goal) else 0
    reach_steps = np.where(source >= 0, source - t, real)
    buffer.add(states[:-1], actions, rewards, r_g, states[1:], goals, terminated, reach_steps)


def reached_rows(buffer, n, max_k, rng):
    """The hindsight-imitation minibatch of the policy head (`AgentConfig.policy_head`):
    of n rows drawn uniformly, those whose stored trajectory reached their goal within
    1 <= reach_steps <= max_k steps, as {"s", "g", "a"} (possibly none)."""
    batch = buffer.sample(n, rng)
    keep = (batch["reach_steps"] >= 1) & (batch["reach_steps"] <= max_k)
    return {key: batch[key][keep] for key in ("s", "g", "a")}


def random_goals(batch, buffer, p, rng, reached):
    """Beyond the paper: replace each goal of a minibatch, with probability p, by a state
    drawn uniformly from the replay buffer, and recompute r_g = 1[s' reached g] for it
    (HER's "random" strategy; SoRB trains with 20%). The planner asks Q and R about pairs
    of such states; most of them are far apart, so these are the negatives that local
    goals never give, with the ordinary bootstrapped target. In place on `batch`."""
    swap, g = _swap_goals(batch, buffer.s[:len(buffer)], p, rng)
    batch["r_g"][swap] = reached(batch["s2"][swap], g)
    return batch


def terminal_goals(batch, buffer, p, rng):
    """Beyond the paper: replace each goal of a minibatch, with probability p, by one of
    the buffer's terminal states (`ReplayBuffer.terminal_states`), none before one is
    stored. Every terminal state is the one absorbing state of the MDP, so such a goal is
    reached wherever the episode terminates: r_g = terminated, and V_g(s) = E[gamma^T]
    for the time T to termination, which Q learns by the ordinary bootstrapped target.
    These are the values of the terminal waypoints (`run.Experiment.terminal_waypoints`).
    In place on `batch`, which also gets `terminal_goal`, the rows swapped (for
    `AgentConfig.unclipped_terminal_goals`)."""
    swap, _ = _swap_goals(batch, buffer.terminal_states(), p, rng)
    batch["r_g"][swap] = batch["terminated"][swap]
    batch["terminal_goal"] = np.zeros(len(batch["a"]), bool)
    batch["terminal_goal"][swap] = True
    return batch


def _swap_goals(batch, pool, p, rng):
    """Each goal of `batch`, with probability p, becomes a state drawn uniformly from pool
    (none if pool is empty), in place; returns the rows swapped and their new goals."""
    swap = np.flatnonzero(rng.random(len(batch["a"])) < p)
    if len(swap) == 0 or len(pool) == 0:
        return swap[:0], pool[:0]
    g = pool[rng.integers(0, len(pool), size=len(swap))]
    batch["g"][swap] = g
    batch["reach_steps"][swap] = 0  # the stored trajectory says nothing of a new goal
    return swap, g


def continues(s2, s):
    """Whether a stored transition starting at s continues, on one trajectory, the one that
    ended at s2: goal episodes are stored whole, a chained goal episode starts where the
    last one ended, and a reset starts elsewhere. Exact equality, rows on the last axis."""
    return np.all(s2 == s, axis=-1)


def n_step(batch, buffer, n, gamma, reach=None):
    """Beyond the paper: n-step targets (Sutton & Barto, Sec. 7.1; Rainbow). Each row i of
    a minibatch, with its goal g, is carried along its stored trajectory by up to n - 1
    more stored transitions, and stops after m <= n steps at the first of: g reached
    (`reach(s', g)`; for the rows of `terminal_goals`, the environment's termination),
    the environment terminated, the trajectory broken (a reset: the next stored s is not
    this s'), or the newest stored transition. The row then holds

        r     = sum_{k<m} gamma^k r_{i+k}   the external return of the m steps,
        s2    = s'_{i+m-1}                  the state the target bootstraps from,
        r_g   = 1[s'_{i+m-1} reached g],    terminated: the environment's at i+m-1,
        steps = m,

    so that `Agent.update`'s target is gamma^m r_g + gamma^m (1 - d) Q(s2, a', g) (n = 1: the
    paper's one step). The later actions are those the data was collected with, not
    pi_g's: the usual uncorrected n-step bias. `reach` None: the DQN baseline (no goal).
    In place on `batch` (from `ReplayBuffer.sample`, which gives its `idx`)."""
    B, idx = len(batch["a"]), batch["idx"]
    batch["steps"] = np.ones(B, np.int64)
    age = (idx - (buffer.next - buffer.size)) % buffer.capacity  # 0: the oldest stored
    terminal_goal = batch.get("terminal_goal", np.zeros(B, bool))
    going = ~(batch["terminated"] | (batch["r_g"] == 1))
    for k in range(1, n):  # n is small; every step is vectorized over the batch
        j = (idx + k) % buffer.capacity
        going &= (age + k < buffer.size) & continues(batch["s2"], buffer.s[j])
        if not going.any():
            break
        rows, j = np.flatnonzero(going), j[going]
        batch["r"][rows] += np.float32(gamma ** k) * buffer.r[j]
        batch["s2"][rows] = buffer.s2[j]
        batch["terminated"][rows] = buffer.terminated[j]
        hit = (np.where(terminal_goal[rows], buffer.terminated[j], reach(buffer.s2[j], batch["g"][rows]))
               if reach is not None else np.zeros(len(rows), bool))
        batch["r_g"][rows] = hit
        batch["steps"][rows] = k + 1
        going[rows] = ~(hit | buffer.terminated[j])
    return batch


def trajectory_pairs(buffer, ks, n, rng):
    """For each k of `ks`, up to n index pairs (i, j) of stored transitions whose states
    lie exactly k steps apart on one trajectory: s_j was reached from s_i by the k stored
    actions between them. Consecutive stored transitions belong to one trajectory where
    the s' of the first is the s of the second (goal episodes are stored whole, and a
    chained goal episode starts where the last one ended); a reset breaks the trajectory.
    Returns {k: (m, 2) array}; the trajectories are found once for all k."""
    order = (buffer.next - buffer.size + np.arange(buffer.size)) % buffer.capacity
    linked = continues(buffer.s2[order[:-1]], buffer.s[order[1:]])
    trajectory = np.concatenate([[0], np.cumsum(~linked)])
    pairs = {}
    for k in ks:
        starts = np.flatnonzero(trajectory[:-k] == trajectory[k:]) if 0 < k < buffer.size else []
        if len(starts) == 0:
            pairs[k] = np.empty((0, 2), np.int64)
            continue
        pick = rng.choice(starts, size=min(n, len(starts)), replace=False)
        pairs[k] = np.stack([order[pick], order[pick + k]], axis=1)
    return pairs


def farthest_points(points, n, scale, rng):
    """n of `points` spread out by farthest-point sampling (SGM's waypoint selection):
    start from a random one, then add, one at a time, the point farthest (in units of
    `scale`) from all those chosen so far; a greedy 2-approximation of the k-center cover.
    Rare states, e.g. near MountainCar's flag, are kept where uniform sampling misses them."""
    x = np.asarray(points, np.float64) / scale
    n = min(n, len(x))
    chosen = [int(rng.integers(len(x)))]
    dist = np.sum((x - x[chosen[0]]) ** 2, axis=1)
    for _ in range(n - 1):  # sequential by nature: each choice depends on the last
        chosen.append(int(np.argmax(dist)))
        np.minimum(dist, np.sum((x - x[chosen[-1]]) ** 2, axis=1), out=dist)
    return np.asarray(points)[chosen]

