"""Goal-conditioned RL with an R-network (Sec. 3.2, 3.3 Eq. 4, 3.4 Eq. 5/6, 4.1; Algorithm 1).

A UVFA Q-network Q(s, a, g) learns goal reaching with the intrinsic reward
r_g(s') = 1[s' reached g], the episode ending when g is reached or the environment
terminates, so that V_g(s) = max_a Q(s, a, g) = E[gamma^T] (Sec. 3.2). An R-network
R(s, a, g) learns, by on-policy TD evaluation (Eq. 4), the discounted *external*
return R_g(s) collected by pi_g on the way to g. Both bootstrap from a TD3-style
clipped Double-DQN target against maximisation bias (Sec. 3.4, Eq. 6).

The standard-RL baseline of Sec. 4.2 is the same agent with an all-zero goal, the
external reward and no R-network: it goes through the same `Agent.update`.

Beyond the paper (Sec. 5, "Goal-selection" and "Exploration problem"), off by default:
goals among the least visited states of the replay buffer (`frontier_goal`) and goal
chaining, a new goal episode going on from a reached goal (`goal_episode(start=...)`).
"""
import json
import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields

import numpy as np

import mlp
from mlp import MLP, Adam, polyak
from replay import n_step, random_goals, reached_rows, store_episode, terminal_goals, trajectory_pairs


@dataclass
class AgentConfig:
    """The agent's hyperparameters: networks and training (Algorithm 1); the defaults are
    the paper's (Sec. 4.1) unless noted. How it plans is planner.PlanConfig."""
    gamma: float = 0.99                 # discount, also the planner's (Appendix B)
    hidden: tuple = (400, 300)          # "two-layer ... 400, 300 neurons", as TD3
    lr: float = 1e-3                    # Adam, fixed
    batch_size: int = 32                # one TD update per environment step
    tau: float = 5e-3                   # Polyak rate of the target networks
    epsilon: float = 0.05               # epsilon-greedy exploration while collecting
    goal_d: tuple = (1.0, 10.0)         # g = s + d delta z, d ~ Unif[1, 10]
    her_window: int = 10                # HER window K (Algorithm 1; not given in the paper);
                                        # None: the whole goal episode (beyond the paper)
    her_p_keep: float = 0.5             # "on-policy and off-policy transitions with equal probability"
    clipped: bool = True                # TD3-style target (Eq. 6) and planner (Eq. 7); False: Eq. 5/3
    buffer_size: int = 1_000_000        # replay capacity (not given in the paper)
    delta_steps: int = 2000             # random-action steps to measure delta (Sec. 4.1)
    # Beyond the paper (Sec. 5, "Goal-selection", "Exploration problem"); defaults = paper.
    goals: str = "local"                # "local" g = s + d delta z; "frontier"; "mixed"
    frontier_p: float = 0.5             # "mixed": probability of a frontier goal
    chain: bool = False                 # after reaching g, continue from there (no reset)
    # Beyond the paper: train on the pairs the planner asks about (README, "Beyond the paper").
    random_goals: float = 0.0           # share of minibatch goals drawn uniformly from the buffer
    terminal_goals: float = 0.0         # share of minibatch goals: its terminal s', reached at termination
    unclipped_terminal_goals: bool = False  # their y_Q, y_R by Eq. 5, without Eq. 6's min
    unclipped_r: bool = False           # y_R from R' alone at Eq. 6's a': no max over R to cancel
    critics: int = 1                    # independent (Q, R) pairs with their targets (SoRB: 3)
    # Beyond the paper, off by default (tests/test_learner.py; not confirmed on CartPole):
    clip_target: bool = False           # y_Q clipped to V_g's range [0, gamma], as HER clips its targets
    act_on_target: bool = False         # pi_g and V_g read from Q' wherever the agent acts or plans
    relative_goals: bool = False        # the UVFA reads (s, g - s) instead of (s, g)
    distance_bins: int = 0              # H > 0: Q(s, a, g) a distribution over the steps to g
                                        # (SoRB's distributional critic); 0: the paper's scalar
    n_step: int = 1                     # targets over up to n stored steps (`replay.n_step`);
                                        # 1: the paper's one-step TD (Eq. 4-6)
    next_state_model: int = 0           # k >= 1: pi_g (acting, planning and the update's) reads V_g
                                        # k steps ahead through a linear model of the next state
                                        # fit on the buffer (`Agent.model_actions`); 0: off
                                        # (True, as configs saved before it was a count, is 1)
    hindsight_bound: bool = False       # y_Q >= gamma^k where the row's own trajectory reached g
                                        # k steps on (`Agent.update`; both settings: the paper is
                                        # silent on it)
    average_rate: float = 0.0           # > 0: the agent evaluates, plans and is saved with a Polyak
                                        # average of its weights at this rate (`Agent.averaged`);
                                        # 0: the online weights, as the paper
    policy_head: int = 0                # K > 0: pi_g(s) = argmax_a pi(a | s, g), a classifier beside Q
                                        # learnt by hindsight imitation of the stored actions that
                                        # reached g within K steps (`Agent.update_policy`, GCSL);
                                        # Q and R then evaluate it; 0: the paper's argmax_a Q
    policy_batch: int = 256             # buffer rows drawn per imitation step (those within K kept)

    def __post_init__(self):
        """Refuse settings that would silently mean something else."""
        checks = [
            (0 < self.gamma < 1, f"gamma must lie in (0, 1), got {self.gamma}"),
            (self.goals in ("local", "frontier", "mixed"),
             f"goals must be 'local', 'frontier' or 'mixed', got {self.goals!r}"),
            (self.her_window is None or self.her_window >= 1,
             f"her_window must be None or >= 1, got {self.her_window}"),
            (0 <= self.her_p_keep <= 1 and 0 <= self.frontier_p <= 1 and 0 <= self.random_goals <= 1
             and 0 <= self.terminal_goals <= 1 and 0 <= self.epsilon <= 1,
             "her_p_keep, frontier_p, random_goals, terminal_goals and epsilon are "
             "probabilities in [0, 1]"),
            (self.batch_size >= 1 and self.buffer_size >= 1 and self.delta_steps >= 1,
             "batch_size, buffer_size and delta_steps must be positive"),
            (self.lr > 0 and 0 <= self.tau <= 1, f"need lr > 0 and tau in [0, 1], got {self.lr}, {self.tau}"),
            (0 <= self.average_rate <= 1, f"average_rate must lie in [0, 1], got {self.average_rate}"),
            (isinstance(self.critics, int) and not isinstance(self.critics, bool) and self.critics >= 1,
             f"critics must be an integer >= 1, got {self.critics!r}"),
            (isinstance(self.distance_bins, int) and not isinstance(self.distance_bins, bool)
             and (self.distance_bins == 0 or self.distance_bins >= 2),
             f"distance_bins must be 0 or an integer >= 2, got {self.distance_bins!r}"),
            (not self.unclipped_terminal_goals or (self.terminal_goals > 0 and not self.distance_bins),
             "unclipped_terminal_goals needs terminal_goals > 0 and the scalar Q (distance_bins 0)"),
            (not self.unclipped_r or self.clipped,
             "unclipped_r needs clipped (Eq. 6): Eq. 5's y_R reads R' alone already"),
            (isinstance(self.n_step, int) and not isinstance(self.n_step, bool) and self.n_step >= 1,
             f"n_step must be an integer >= 1, got {self.n_step!r}"),
            (not (self.distance_bins and self.n_step > 1),
             "n_step > 1 shifts a scalar target by m steps; the distribution of T of "
             "distance_bins is shifted by one"),
            (not (self.distance_bins and self.hindsight_bound),
             "hindsight_bound raises a scalar y_Q; with distance_bins y_Q is a distribution"),
            (isinstance(self.policy_head, int) and not isinstance(self.policy_head, bool)
             and self.policy_head >= 0 and self.policy_batch >= 1,
             f"policy_head must be an integer >= 0 and policy_batch >= 1, got "
             f"{self.policy_head!r}, {self.policy_batch!r}"),
            (isinstance(self.next_state_model, int) and self.next_state_model >= 0,
             f"next_state_model must be an integer k >= 0 (steps read ahead; 0: off), got "
             f"{self.next_state_model!r}"),
            (not (self.policy_head and self.next_state_model),
             "policy_head and next_state_model are two rules for pi_g: choose one"),
            (not (self.policy_head and self.distance_bins),
             "policy_head evaluates its policy without Eq. 6's min, which distance_bins' "
             "target takes by distributions"),
            (not (self.distance_bins and self.clip_target),
             "clip_target clips a scalar y_Q; with distance_bins y_Q is a distribution, whose "
             "value lies in [0, gamma] already"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"AgentConfig: {message}")


# ---- goals (Sec. 4.1) ---------------------------------------------------------------

def goal_scale(env, rng, steps):
    """delta_i: the average |s_{t+1,i} - s_{t,i}| under uniformly random actions."""
    s, _ = env.reset(seed=int(rng.integers(2**31)))
    env.action_space.seed(int(rng.integers(2**31)))
    total, count = np.zeros_like(np.asarray(s, np.float64)), 0
    for _ in range(steps):
        s2, _, terminated, truncated, _ = env.step(env.action_space.sample())
        total += np.abs(np.asarray(s2, np.float64) - s)
        count += 1
        s = env.reset()[0] if terminated or truncated else s2
    delta = total / count
    if not np.all(delta > 0):
        raise ValueError(f"state components {np.flatnonzero(delta <= 0).tolist()} never change "
                         "under random actions: cannot scale goals by them")
    return delta.astype(np.float32)


def sample_goal(s, delta, rng, d_range=(1.0, 10.0)):
    """g = s + d * delta * z, with d ~ Unif[d_range] shared by all components, z ~ N(0, I)."""
    d = rng.uniform(*d_range)
    return (s + d * delta * rng.standard_normal(np.shape(s))).astype(np.float32)


def frontier_goal(buffer, delta, rng, candidates=256, reference=4096, k=10):
    """The least visited of `candidates` states drawn from the replay buffer: the one of
    lowest k-nearest-neighbour density (`knn_density`, distances in delta units) among a
    uniform sample of `reference` visited states. Always a state that was visited."""
    pool = buffer.sample_states(candidates, rng)
    ref = buffer.sample_states(reference, rng)
    return pool[int(np.argmin(knn_density(pool, ref, min(k, len(ref)), delta)))]


def knn_density(points, reference, k, scale):
    """The k-nearest-neighbour density estimate p(x) = k / (n c_d r_k(x)^d) at each of
    `points`, r_k(x) being the distance from x to its k-th nearest neighbour among the
    n `reference` states, in units of `scale` (per component; delta for goals), and c_d
    the volume of the unit d-ball. Exact arithmetic on all (point, reference) pairs."""
    points = np.asarray(points, np.float64) / scale
    reference = np.asarray(reference, np.float64) / scale
    n, d = reference.shape
    if not 1 <= k <= n:
        raise ValueError(f"need 1 <= k <= {n} (the reference states), got k={k}")
    sq = (np.sum(points**2, 1)[:, None] - 2 * points @ reference.T
          + np.sum(reference**2, 1)[None, :])
    r_k = np.sqrt(np.maximum(np.partition(sq, k - 1, axis=1)[:, k - 1], 0.0))
    unit_ball = np.pi ** (d / 2) / math.gamma(d / 2 + 1)
    with np.errstate(divide="ignore"):
        return k / (n * unit_ball * r_k**d)


def choose_goal(s, buffer, delta, rng, cfg):
    """The goal of a new goal episode from s: the paper's local goal, or (cfg.goals
    "frontier", or "mixed" with probability cfg.frontier_p) a frontier goal."""
    frontier = cfg.goals == "frontier" or (cfg.goals == "mixed" and rng.random() < cfg.frontier_p)
    if frontier and len(buffer) > 0:
        return frontier_goal(buffer, delta, rng)
    return sample_goal(s, delta, rng, cfg.goal_d)


def reached(s, g, delta):
    """The reach test of Sec. 4.1, 1[ sum_i ((s_i - g_i) / delta_i)^2 <= 1 ], over any leading
    batch shape."""
    return goal_distance(s, g, delta) <= 1.0


def goal_distance(s, g, delta):
    """The reach test's squared distance sum_i ((s_i - g_i) / delta_i)^2 (Sec. 4.1; over the
    last axis)."""
    return np.sum(np.square((np.asarray(s) - g) / delta), axis=-1)


# ---- the agent (Algorithm 1, update step) -----------------------------------------

class TDNet:
    """An online network and its slowly-updated target copy."""

    def __init__(self, sizes, rng):
        self.online = MLP(sizes, rng)
        self.target = self.online.copy()


def at(values, actions):
    """values[..., i, actions_i]: each row's value at its own action (of every member)."""
    return values[..., np.arange(len(actions)), actions]


def log_softmax(z):
    """log softmax over the last axis, log p_k = z_k - log sum_j exp z_j (shifted by max z)."""
    z = z - z.max(-1, keepdims=True)
    return z - np.log(np.exp(z).sum(-1, keepdims=True))


def step_log_distribution(logits, bins):
    """Distributional Q (AgentConfig.distance_bins = H): log p_k(s, a, g) for T = k steps
    to g, k = 1..H, the last bin holding "H or more, or never"; each action's log-softmax
    over its H outputs: (..., n_actions * H) -> (..., n_actions, H)."""
    return log_softmax(logits.reshape(*logits.shape[:-1], -1, bins))


def step_distribution(logits, bins):
    """p_k(s, a, g) = exp(`step_log_distribution`): (..., n_actions * H) -> (..., n_actions, H)."""
    return np.exp(step_log_distribution(logits, bins))


def step_weights(bins, gamma):
    """gamma^k for k = 1..H-1, and 0 for the last bin: E[gamma^T] = p . weights counts a goal
    H or more steps away as never reached (pessimistic, as SoRB caps its distances)."""
    weights = gamma ** np.arange(1, bins + 1, dtype=np.float32)
    weights[-1] = 0.0
    return weights


def ensemble_mean(values):
    """The members' mean along the first axis, the Q values pi_g is greedy on; one
    member's values unchanged, without a NumPy call."""
    return values[0] if len(values) == 1 else np.mean(values, axis=0)


def lowest(values):
    """The members' elementwise minimum: the ensemble's pessimistic estimate (SoRB)."""
    values = list(values)
    return values[0] if len(values) == 1 else np.minimum.reduce(values)


class Outputs:
    """A network's outputs in one update, with a first axis over the members (one in the
    paper): online = [Q(s, ., g); Q(s', ., g)] from one forward pass of the 2B rows
    x = [(s, g); (s', g)], its halves s and s2, and the target's target_s2 = Q'(s', ., g)."""

    def __init__(self, members, x):
        B = len(x) // 2
        passes = [net.online.forward(x) for net in members]
        self.members, self.caches = members, [cache for _, cache in passes]
        self.online = np.array([out for out, _ in passes])
        self.s, self.s2 = self.online[:, :B], self.online[:, B:]
        self.target_s2 = np.array([net.target(x[B:]) for net in members])

    def cross_entropy_grad(self, a, target):
        """Distributional Q (AgentConfig.distance_bins): L = -(1/B) sum_i sum_k t_ik log
        p_k(s_i, a_i, g_i) of each member against the target distributions t (members, B,
        H), and its gradient (p - t) / B on the logits of a_i; returns the members' mean L."""
        B, rows, H = len(a), np.arange(len(a)), target.shape[-1]
        log_p = step_log_distribution(self.s, H)[:, rows, a]  # (members, B, H)
        dy = np.zeros(self.s.shape[:2] + (self.s.shape[-1] // H, H), self.s.dtype)
        dy[:, rows, a] = (np.exp(log_p) - target) / B
        for net, cache, dy_k in zip(self.members, self.caches, dy):
            net.online.backward([c[:B] for c in cache], dy_k.reshape(B, -1))
        losses = [float(-(t_k * lp).sum() / B) for t_k, lp in zip(target, log_p)]
        return sum(losses) / len(losses)

    def loss_grad(self, a, y, weight=1.0):
        """L = (1/B) sum_i w_i (y_i - Q(s_i, a_i, g_i))^2 of each member and its gradient
        (y held fixed) into the member's online.grad; returns the members' mean L."""
        B, rows = len(a), np.arange(len(a))
        err = self.s[:, rows, a] - y
        dy = np.zeros(self.s.shape, self.s.dtype)
        dy[:, rows, a] = (2.0 / B) * weight * err
        for net, cache, dy_k in zip(self.members, self.caches, dy):
            net.online.backward([c[:B] for c in cache], dy_k)
        losses = [float(loss.sum() / B) for loss in weight * np.square(err)]
        return sum(losses) / len(losses)


class Agent:
    """Q(s, a, g) and R(s, a, g) as UVFAs on concat(s, g), each with a target network.

    With `goal_conditioned=False` this is the standard-RL baseline of Sec. 4.2: the
    same Q-network fed an all-zero goal, learning the external reward, no R-network.
    Beyond the paper, cfg.critics > 1 trains an ensemble of independently initialised
    pairs (Q_k, R_k), each with its own target (SoRB): pi_g is greedy on the members'
    mean Q, every member learns the value of that one policy, and V_g(s), R_g(s) are
    the members' lowest (`policy_values`, planner.pair_values). `Q` and `R` are member 0.
    Beyond the paper, cfg.policy_head adds `pi`, a classifier pi(a | s, g) on the same
    inputs that pi_g follows (`greedy_actions`, `update_policy`).
    """

    def __init__(self, state_dim, n_actions, cfg, rng, goal_conditioned=True):
        if (cfg.distance_bins or cfg.policy_head) and not goal_conditioned:
            raise ValueError("distance_bins and policy_head are for goal reaching: the baseline "
                             "has no goals")
        self.cfg, self.state_dim, self.n_actions = cfg, state_dim, n_actions
        self.goal_conditioned = goal_conditioned
        sizes = (2 * state_dim, *cfg.hidden, n_actions)
        q_sizes = sizes[:-1] + (n_actions * (cfg.distance_bins or 1),)  # H outputs per action
        self.Qs = [TDNet(q_sizes, rng) for _ in range(cfg.critics)]
        self.Rs = [TDNet(sizes, rng) for _ in range(cfg.critics)] if goal_conditioned else []
        self.Q, self.R = self.Qs[0], (self.Rs[0] if goal_conditioned else None)
        # cfg.policy_head: the classifier, with its own Adam (no target, not averaged)
        self.pi = MLP(sizes, rng) if cfg.policy_head else None
        self.pi_opt = Adam([self.pi.flat], lr=cfg.lr) if cfg.policy_head else None
        nets = self.Qs + self.Rs
        # One flat array for all of Q and R (and one for Q' and R'): one Adam step and one
        # Polyak update per TD update serve every network; Adam is elementwise, so this is exact.
        self.params, grad = mlp.join([net.online for net in nets])
        self.target_params, _ = mlp.join([net.target for net in nets])
        self.grad = grad  # the gradients of Q and R, written by their backward passes
        self.opt = Adam([self.params], lr=cfg.lr)
        # cfg.average_rate: the Polyak averages of the online and of the target weights
        self.average = (self.params.copy(), self.target_params.copy()) if cfg.average_rate else None
        self.model = self.delta = None  # cfg.next_state_model's f_a and reach scale (`fit_model`)

    def acting(self):
        """The Q networks that pi_g and V_g read: the online ones, or with cfg.act_on_target
        the targets Q', whose Polyak average moves less between updates than the margin
        gamma^d (1 - gamma) between a far goal's best action and the next."""
        return [net.target if self.cfg.act_on_target else net.online for net in self.Qs]

    def inputs(self, s, g):
        """The input rows x of the UVFA Q(s, a, g) (Sec. 3.2): concat(s, g); with
        cfg.relative_goals (beyond the paper) concat(s, g - s), the displacement still to go."""
        relative = self.cfg.relative_goals and self.goal_conditioned
        return np.concatenate([s, g - s if relative else g], axis=-1)

    def values(self, out):
        """Q(s, ., g) from a Q network's outputs `out`: the outputs themselves, or with
        cfg.distance_bins = H the distribution's E[gamma^T] = sum_k p_k gamma^k."""
        bins = self.cfg.distance_bins
        return step_distribution(out, bins) @ step_weights(bins, self.cfg.gamma) if bins else out

    def q_values(self, s, g):
        """Q(s, ., g) for a batch (or one) of states and goals (the members' mean)."""
        s, g = np.broadcast_arrays(*np.atleast_2d(s, g))
        return ensemble_mean([self.values(q(self.inputs(s, g))) for q in self.acting()])

    def policy_values(self, x):
        """For rows x = inputs(s, g): pi_g(s) (`greedy_actions`) and V_g(s) = Q(s, pi_g(s), g),
        with an ensemble the members' lowest."""
        qs = [self.values(q(x)) for q in self.acting()]
        a = self.greedy_actions(x, qs)
        return a, lowest(at(q, a) for q in qs)

    def greedy_actions(self, x, qs=None):
        """pi_g(s) = argmax_a Q(s, a, g) (the members' mean) for rows x = inputs(s, g), from
        their Q values `qs` if given; with cfg.next_state_model = k, once a model is fit, pi_g
        read k steps ahead (`model_actions`); with cfg.policy_head argmax_a pi(a | s, g)."""
        if self.pi is not None:
            return np.argmax(self.pi(x), axis=1)
        if self.cfg.next_state_model and self.model is not None:
            return self.model_actions(x)
        qs = [self.values(q(x)) for q in self.acting()] if qs is None else qs
        return np.argmax(ensemble_mean(qs), axis=1)

    def act(self, s, g, rng=None, epsilon=0.0):
        """pi_g(s) (`greedy_actions`) for one state and goal; with probability epsilon a
        uniform action."""
        if epsilon > 0 and rng.random() < epsilon:
            return int(rng.integers(self.n_actions))
        return int(self.greedy_actions(self.inputs(*np.atleast_2d(s, g)))[0])

    # Beyond the paper: Q(s, a, g) ranks the actions at s by the few transitions that took
    # each, while V_g is read at every state; on CartPole's kept agents V_g one step ahead
    # reaches half as much again as argmax_a Q does (RESULTS.md).
    def fit_model(self, buffer, delta):
        """f_a(s) = [s, 1] M_a, the next state after action a, by least squares on the
        replay buffer's transitions (s, a, s'); delta, the reach test's scale, is kept for
        `model_actions`. An action with too few transitions keeps f_a(s) = s."""
        n, d = len(buffer), self.state_dim
        S = np.concatenate([buffer.s[:n], np.ones((n, 1), buffer.s.dtype)], 1).astype(np.float64)
        M = np.tile(np.eye(d + 1, d), (self.n_actions, 1, 1))
        for a in range(self.n_actions):  # one solve per action, not per transition
            rows = buffer.a[:n] == a
            if rows.sum() > d:
                M[a] = np.linalg.lstsq(S[rows], buffer.s2[:n][rows].astype(np.float64), rcond=None)[0]
        self.model, self.delta = M.astype(np.float32), np.asarray(delta, np.float32)

    def model_actions(self, x):
        """pi_g(s) read k = cfg.next_state_model steps ahead, for rows x = inputs(s, g).
        Over the A^k action sequences a_1 .. a_k through the model's s_t = f_{a_t}(s_{t-1})
        (`fit_model`), a sequence's E[gamma^T] (Sec. 3.2) is gamma^t where s_t is the first
        to reach g, else gamma^k V_g(s_k); divided by gamma,

            pi_g(s) = a_1 of argmax_{a_1 .. a_k}  gamma^(t-1) if s_t first reaches g (t <= k),
                                                  else gamma^(k-1) V_g(s_k),

        V_g(s') = max_b Q(s', b, g) (the members' mean). k = 1: argmax_a of 1 if f_a(s)
        reaches g, else V_g(f_a(s))."""
        d, k, gamma = self.state_dim, self.cfg.next_state_model, self.cfg.gamma
        s, g = x[:, :d], x[:, d:]
        g = g + s if self.cfg.relative_goals else g
        S = s[None]  # (sequences, rows, d); a sequence's index: a_t * A^(t-1) + ... + a_1
        value = np.zeros((1, len(s)), np.float32)
        done = np.zeros((1, len(s)), bool)
        for t in range(1, k + 1):
            S = np.concatenate([S, np.ones(S.shape[:2] + (1,), S.dtype)], 2) @ self.model[:, None]
            S = S.reshape(-1, *s.shape)  # (A, sequences, rows, d) -> (A * sequences, rows, d)
            value, done = np.tile(value, (self.n_actions, 1)), np.tile(done, (self.n_actions, 1))
            hit = ~done & reached(S, g, self.delta)
            value[hit], done = gamma ** (t - 1), done | hit
        ahead = ~done  # only the sequences that reach g nowhere on the way need V_g at their end
        value[ahead] = gamma ** (k - 1) * self.q_values(S[ahead], np.broadcast_to(g, S.shape)[ahead]).max(axis=1)
        return np.argmax(value.reshape(-1, self.n_actions, len(s)).max(axis=0), axis=0)

    def update(self, batch):
        """The update step of Algorithm 1 on one minibatch; returns the losses.

        a'  = pi_g(s') = argmax_b Q(s', b, g)                       (Eq. 5: argmax_b Q'(s', b, g))
        y_Q = gamma r_g + gamma (1 - d) min(Q(s', a', g), Q'(s', a', g))  (Eq. 6; Eq. 5: Q'(s', a', g))
        y_R = r         + gamma (1 - d) min(R(s', a', g), R'(s', a', g))  (Eq. 4, with Eq. 6 or 5)
        L_Q = mean (y_Q - Q(s, a, g))^2,   L_R = mean 1[a = pi_g(s)] (y_R - R(s, a, g))^2
        d = 1[terminated or r_g = 1]: a goal episode ends where g is reached.
        gamma r_g: Sec. 3.2 defines V_g(s) = E[sum_t gamma^(t+1) r_g(s_(t+1))] = E[gamma^T],
        the value Lemma 1 composes (R_w(s) + V_w(s) V(w)); Algorithm 1's loss, r_g +
        gamma Q' (1 - d), would learn E[gamma^(T-1)], 1/gamma more per segment.
        The DQN baseline: g = 0, r in place of gamma r_g, d = terminated, no R.
        An ensemble: a' and pi_g(s) from the members' mean Q, each member's y its own.
        cfg.next_state_model (beyond the paper): a' and pi_g(s) by its rule
        (`greedy_actions`), the actions the agent takes, once a model is fit.
        cfg.policy_head (beyond the paper): a' and pi_g(s) from the head, so Q and R evaluate
        the policy that acts (the head learns in `update_policy`, not here), from Q' and R'
        alone: Eq. 6's min cancels the overestimate of a max over Q, and a' = pi_g(s') takes
        none, so the min would only pull the values down (below 0 on CartPole's goals).
        cfg.clip_target (beyond the paper): y_Q clipped to [0, gamma], where V_g lies.
        cfg.hindsight_bound (beyond the paper): y_Q <- max(y_Q, gamma^k) for the rows whose
        stored trajectory reached g k steps after (s, a) (`replay.store_episode`). In a
        deterministic environment (CartPole and MountainCar are) those k actions reach g
        again, so Q*(s, a, g) >= gamma^k: a bound from the data itself, where the
        bootstrapped target carries the goal's reward back one step per update (the max of
        the TD target and the observed return, as MCAC, Wilcox et al. 2022).
        cfg.n_step > 1 (beyond the paper): a row carried m steps by `replay.n_step` has its
        gamma^m in place of each gamma above, r its m steps' discounted return, s' the
        state after them.
        cfg.unclipped_r (beyond the paper): y_R = r + gamma (1 - d) R'(s', a', g) at Eq. 6's
        a'. The min cancels the overestimate of a max; a' maximises Q, not R, so R has none,
        and the min only adds an underestimate that compounds along the segment (RESULTS.md).
        cfg.unclipped_terminal_goals (beyond the paper): the rows of batch["terminal_goal"]
        (`replay.terminal_goals`) by Eq. 5, a' and both targets without the min, whose
        underestimate compounds over the long way to termination (RESULTS.md); without
        cfg.clipped every row is Eq. 5's already.
        """
        cfg, s, a, r, s2 = self.cfg, batch["s"], batch["a"], batch["r"], batch["s2"]
        B = len(a)
        gamma = cfg.gamma  # gamma^m for rows carried m steps (replay.n_step); the paper's m = 1
        if "steps" in batch:
            gamma = np.float32(cfg.gamma) ** batch["steps"].astype(np.float32)
        if self.goal_conditioned:
            g, r_g = batch["g"], batch["r_g"]
            done = batch["terminated"] | (r_g == 1)
            reward_q = gamma * r_g  # reaching g at step T is worth gamma^T (Sec. 3.2)
        else:
            g, reward_q, done = np.zeros_like(s), r, batch["terminated"]
        discount = gamma * (1.0 - done.astype(np.float32))  # gamma^m (1 - d)
        # (s, g) and (s', g) in one forward pass of 2B rows: the update is bound by the
        # number of NumPy calls, not by arithmetic.
        x = np.concatenate([self.inputs(s, g), self.inputs(s2, g)])
        eq5 = lambda online, target: target  # Eq. 5 reads the target network alone
        clip = np.minimum if cfg.clipped else eq5  # Eq. 6; Eq. 5

        Q = Outputs(self.Qs, x)
        online, target_s2 = self.values(Q.online), self.values(Q.target_s2)
        # pi_g(s) and pi_g(s'), 2B rows: the pi_g the agent acts and plans with, so Q and R
        # learn the values of the policy that reads them (with cfg.next_state_model its rule)
        pi = self.greedy_actions(x, online)
        if self.pi is not None:  # the head's a' maximises nothing: no overestimate for a min to cancel
            a2, clip = pi[B:], eq5
        else:
            a2 = pi[B:] if cfg.clipped else np.argmax(ensemble_mean(target_s2), axis=-1)  # a'
            if cfg.clipped and cfg.unclipped_terminal_goals and "terminal_goal" in batch:
                swapped = batch["terminal_goal"]
                a2 = np.where(swapped, np.argmax(ensemble_mean(target_s2), axis=-1), a2)
                clip = lambda online, target: np.where(swapped[:, None], target, np.minimum(online, target))
        if cfg.distance_bins:  # beyond the paper: y_Q as a distribution of T (SoRB)
            target = self.distance_target(Q, at(online[:, B:], a2), at(target_s2, a2), a2,
                                          r_g == 1, batch["terminated"])
            losses = {"loss_q": Q.cross_entropy_grad(a, target)}
        else:
            y_Q = reward_q + discount * at(clip(Q.s2, Q.target_s2), a2)
            if self.goal_conditioned and cfg.hindsight_bound:
                k = batch["reach_steps"]
                y_Q = np.maximum(y_Q, np.where(k > 0, np.float32(cfg.gamma) ** k.astype(np.float32),
                                            np.float32(0)))
            if self.goal_conditioned and cfg.clip_target:  # V_g(s) = E[gamma^T] lies in [0, gamma]
                y_Q = np.clip(y_Q, 0.0, cfg.gamma)
            losses = {"loss_q": Q.loss_grad(a, y_Q)}
        if self.goal_conditioned:
            R = Outputs(self.Rs, x)
            clip_r = (lambda online, target: target) if cfg.unclipped_r else clip
            y_R = r + discount * at(clip_r(R.s2, R.target_s2), a2)
            on_policy = (a == pi[:B]).astype(np.float32)  # 1[a = pi_g(s)]
            losses["loss_r"] = R.loss_grad(a, y_R, on_policy)
        if not all(math.isfinite(loss) for loss in losses.values()):
            values = ", ".join(f"{name} {loss:.3g}" for name, loss in losses.items())
            raise FloatingPointError(f"the TD loss diverged ({values})")
        self.opt.step([self.grad])  # Q and R, every member: one flat array
        polyak(self.target_params, self.params, cfg.tau)
        if self.average is not None:
            polyak(self.average[0], self.params, cfg.average_rate)
            polyak(self.average[1], self.target_params, cfg.average_rate)
        return losses

    # Beyond the paper: argmax_a Q ranks two actions by values that differ by a fraction of
    # its fit error (gamma^12 against gamma^14 is 0.02), where a classifier of the action
    # need only name the better one (RESULTS.md, "A policy head by hindsight imitation").
    def update_policy(self, batch):
        """One imitation step of the policy head (cfg.policy_head = K), GCSL's hindsight
        imitation: on the rows of `batch` (`replay.reached_rows`) whose stored trajectory
        went on from (s, a) to reach g within k <= K steps, the stored a is an action that
        reaches g, and

            L_pi = -(1/B) sum_i log pi(a_i | s_i, g_i),   pi = softmax of the head's outputs,

        its gradient (pi - onehot(a)) / B on the outputs. Returns L_pi (None for no rows)."""
        s, g, a = batch["s"], batch["g"], batch["a"]
        if len(a) == 0:
            return None
        out, cache = self.pi.forward(self.inputs(s, g))
        log_p = log_softmax(out)
        rows = np.arange(len(a))
        dy = np.exp(log_p)
        dy[rows, a] -= 1.0
        self.pi.backward(cache, dy / len(a))
        self.pi_opt.step([self.pi.grad])
        return float(-log_p[rows, a].mean())

    # Beyond the paper: one snapshot of the online networks carries the noise of its last
    # few hundred updates, and the planner reads a million pairs from it (RESULTS.md).
    @contextmanager
    def averaged(self):
        """Inside the block Q, R (and Q', R') hold their Polyak averages (cfg.average_rate),

            theta_avg <- (1 - rate) theta_avg + rate theta   after every update,

        the weights the agent is evaluated, planned and saved with; outside it, and without
        cfg.average_rate, the weights it trains."""
        if self.average is None:
            yield self
            return
        trained = self.params.copy(), self.target_params.copy()
        self.params[...], self.target_params[...] = self.average
        try:
            yield self
        finally:
            self.params[...], self.target_params[...] = trained

    def distance_target(self, Q, value_s2, value_target_s2, a2, reached, terminated):
        """The distribution y_Q of T (cfg.distance_bins = H; Eq. 6 in distributions): T = 1
        where s' reached g, never (the last bin) where the episode terminated otherwise,
        else T' + 1 for the next state's T' ~ p(s', a', g), the last bin keeping its mass;
        p(s', a', g) from Q or Q', whichever values a' lower (Eq. 6's min; Eq. 5: Q').
        Its E[gamma^T] is y_Q's gamma r_g + gamma (1 - d) min(Q, Q'), except for the mass
        that moves from T' = H - 1 into the last bin."""
        bins, rows = self.cfg.distance_bins, np.arange(len(a2))
        B = len(a2)
        online = step_distribution(Q.s2, bins)[:, rows, a2]  # (members, B, H)
        target = step_distribution(Q.target_s2, bins)[:, rows, a2]
        if self.cfg.clipped:
            target = np.where((value_target_s2 <= value_s2)[..., None], target, online)
        later = np.zeros_like(target)
        later[..., 1:] = target[..., :-1]
        later[..., -1] += target[..., -1]
        ends = np.zeros((B, bins), target.dtype)
        ends[terminated, -1] = 1.0
        ends[reached] = np.eye(bins, dtype=target.dtype)[0]  # reached on the terminal step too
        return np.where((reached | terminated)[:, None], ends, later)

    def save(self, path, **arrays):
        """Save Q, Q', R, R' (of every member), the AgentConfig and any arrays (waypoints,
        delta) to one `.npz`."""
        model = {} if self.model is None else {"model": self.model, "model_delta": self.delta}
        mlp.save(path, **self._networks(), **model, **arrays, config=json.dumps(asdict(self.cfg)))

    def _networks(self):
        """The networks by the names that `save` gives them: Q, Q_target, R, R_target for
        member 0, Q1, Q1_target, ... for the other members of an ensemble, pi for the
        policy head."""
        nets = {}
        for name, members in (("Q", self.Qs), ("R", self.Rs)):
            for k, net in enumerate(members):
                nets.update({f"{name}{k or ''}": net.online, f"{name}{k or ''}_target": net.target})
        return nets if self.pi is None else {**nets, "pi": self.pi}

    @classmethod
    def load(cls, path, **overrides):
        """The agent saved by `save`, with its saved AgentConfig (fields in `overrides`
        replaced, e.g. clipped=False), and the other saved arrays. The optimizer state
        and cfg.average_rate's average are not kept: enough to plan, not to resume
        training. A file that holds no such agent raises one ValueError naming the file
        and the fault."""
        items = mlp.load(path)
        path = mlp._npz(path)
        try:
            saved = json.loads(str(items.pop("config")))
        except (KeyError, ValueError):
            saved = None
        if not isinstance(saved, dict):
            raise ValueError(f"{path}: no readable AgentConfig (not a saved agent?)")
        unknown = sorted(set(saved) - {f.name for f in fields(AgentConfig)})
        if unknown:  # a field this version does not know would change what the agent does
            raise ValueError(f"{path}: AgentConfig fields {', '.join(unknown)} are unknown to this "
                             "version (saved by a newer one?)")
        missing = [n for n in ("Q", "Q_target") if not isinstance(items.get(n), MLP)]
        if missing or ("R" in items) != ("R_target" in items):
            raise ValueError(f"{path}: networks Q, Q_target (and R, R_target) expected, found "
                             f"{sorted(k for k, v in items.items() if isinstance(v, MLP))}")
        Q = items["Q"]
        try:
            tuples = {k: tuple(saved[k]) for k in ("hidden", "goal_d") if k in saved}  # JSON lists
            cfg = AgentConfig(**{**saved, **tuples, **overrides})
            agent = cls(Q.sizes[0] // 2, Q.sizes[-1] // (cfg.distance_bins or 1), cfg,
                        np.random.default_rng(0), "R" in items)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: {e}") from None
        missing = [name for name in agent._networks() if not isinstance(items.get(name), MLP)]
        if missing:
            raise ValueError(f"{path}: AgentConfig.critics = {cfg.critics}, policy_head = "
                             f"{cfg.policy_head} need the networks {', '.join(missing)}, not in the file")
        for name, net in agent._networks().items():
            if items[name].sizes != net.sizes:
                raise ValueError(f"{path}: network {name} has sizes {items[name].sizes}, but Q's "
                                 f"input and output and AgentConfig.hidden {cfg.hidden} need {net.sizes}")
            net.flat[...] = items.pop(name).flat
        if "model" in items:
            agent.model, agent.delta = items.pop("model"), items.pop("model_delta")
        agent.average = None  # saved inside `averaged`: its weights are the averages already
        return agent, items


# ---- data collection (Algorithm 1, episode loop) ------------------------------------

def goal_episode(env, agent, buffer, delta, rng, max_steps=None, learn=True, start=None):
    """One goal episode of Algorithm 1: reset (or, chaining, continue from the state
    `start`), choose g, run epsilon-greedy pi_g until g is reached or the episode ends
    (or `max_steps`), an update after every step (and with cfg.policy_head an imitation
    step of the head); then relabel and store.

    Returns (steps, reached_goal, next_start): next_start is the state to continue from
    when the goal was reached and cfg.chain is set, else None (a terminal or
    truncated state is never carried into a new goal episode)."""
    cfg = agent.cfg
    if start is None:
        s = np.asarray(env.reset(seed=int(rng.integers(2**31)))[0], np.float32)
    else:
        s = start
    g = choose_goal(s, buffer, delta, rng, cfg)
    if cfg.next_state_model and len(buffer):
        agent.fit_model(buffer, delta)
    reach = lambda s_, g_: reached(s_, g_, delta)
    states, actions, rewards, terminals = [s], [], [], []
    while True:
        a = agent.act(s, g, rng, cfg.epsilon)
        s, r, terminated, truncated, _ = env.step(a)
        s = np.asarray(s, np.float32)
        states.append(s)
        actions.append(a)
        rewards.append(r)
        terminals.append(terminated)
        if learn and len(buffer) >= cfg.batch_size:
            agent.update(training_batch(buffer, cfg, rng, reach))
            if agent.pi is not None:  # beyond the paper: the policy head's imitation step
                agent.update_policy(reached_rows(buffer, cfg.policy_batch, cfg.policy_head, rng))
        hit = bool(reach(s, g))
        ended = terminated or truncated
        if hit or ended or (max_steps is not None and len(actions) >= max_steps):
            break
    store_episode(buffer, states, actions, rewards, terminals, g, cfg.her_window, rng, reach,
                  cfg.her_p_keep)
    return len(actions), hit, (s if cfg.chain and hit and not ended else None)


def training_batch(buffer, cfg, rng, reach=None):
    """The minibatch of one update step of Algorithm 1: uniform from the replay buffer,
    then the options beyond the paper, each off by default: goals from the buffer
    (`replay.random_goals`), terminal goals (`replay.terminal_goals`), n-step rows
    (`replay.n_step`, after the goals are final). `reach(s, g)` the reach test; None:
    the DQN baseline, which has no goals."""
    batch = buffer.sample(cfg.batch_size, rng)
    if reach is not None and cfg.random_goals > 0:
        random_goals(batch, buffer, cfg.random_goals, rng, reach)
    if reach is not None and cfg.terminal_goals > 0:
        terminal_goals(batch, buffer, cfg.terminal_goals, rng)
    if cfg.n_step > 1:
        n_step(batch, buffer, cfg.n_step, cfg.gamma, reach)
    return batch


def dqn_episode(env, agent, buffer, rng, max_steps=None, learn=True):
    """One episode of the standard-RL baseline (Sec. 4.2): epsilon-greedy on Q(s, ., 0),
    each transition stored at once, one update per step. Returns (steps, return)."""
    cfg = agent.cfg
    s, _ = env.reset(seed=int(rng.integers(2**31)))
    s = np.asarray(s, np.float32)
    zero = np.zeros_like(s)
    steps, ret = 0, 0.0
    while True:
        a = agent.act(s, zero, rng, cfg.epsilon)
        s2, r, terminated, truncated, _ = env.step(a)
        s2 = np.asarray(s2, np.float32)
        buffer.add(s[None], [a], [r], [0.0], s2[None], zero[None], [terminated])
        if learn and len(buffer) >= cfg.batch_size:
            agent.update(training_batch(buffer, cfg, rng))
        steps, ret, s = steps + 1, ret + r, s2
        if terminated or truncated or (max_steps is not None and steps >= max_steps):
            return steps, ret


def gc_evaluate(env, agent, delta, rng, episodes):
    """Greedy pi_g (no epsilon) from reset states on goals sampled as in training.

    Returns (true, estimate): the Monte-Carlo mean of the discounted goal-conditioned
    return gamma^T (0 if g is not reached; Fig. 1a/1b) and the mean of the agent's own
    estimate V_g(s_0) = max_a Q(s_0, a, g) (`policy_values`) over the same (s_0, g)
    (Sec. 4.3, Fig. 1e)."""
    true, estimate = 0.0, 0.0
    for _ in range(episodes):
        s, _ = env.reset(seed=int(rng.integers(2**31)))
        g = sample_goal(np.asarray(s, np.float32), delta, rng, agent.cfg.goal_d)
        estimate += float(agent.policy_values(agent.inputs(s, g)[None])[1][0])
        t, done = 0, False
        while not done:
            s, _, terminated, truncated, _ = env.step(agent.act(s, g))
            t += 1
            hit = bool(reached(s, g, delta))
            true += agent.cfg.gamma ** t if hit else 0.0
            done = hit or terminated or truncated
    return true / episodes, estimate / episodes


def dqn_evaluate(env, agent, rng, episodes):
    """Mean undiscounted external return of the greedy baseline policy argmax_a Q(s, a, 0)."""
    total = 0.0
    for _ in range(episodes):
        s, _ = env.reset(seed=int(rng.integers(2**31)))
        zero, done = np.zeros_like(np.asarray(s, np.float32)), False
        while not done:
            s, r, terminated, truncated, _ = env.step(agent.act(s, zero))
            total += r
            done = terminated or truncated
    return total / episodes


# ---- beyond the paper: are the distances right where the planner looks? -------------

CALIBRATION_K = (1, 2, 5, 10, 20, 40, 80, 160)


def distance_calibration(agent, buffer, rng, pairs_per_k=128, far=40, short=20):
    """How well V_g(s) = E[gamma^T] predicts the steps between stored states: for pairs
    (s_i, s_j) k steps apart on one stored trajectory (`trajectory_pairs`, k in
    CALIBRATION_K), the predicted distance d = log V_{s_j}(s_i) / log gamma, V clipped to
    [tiny, gamma] as the planner clips it. Returns
      calib_rank         Spearman's rank correlation of d with k (0 if d is constant),
      calib_false_short  the share of pairs at least `far` steps apart with d <= `short`,
      calib_d_k<k>       the median d of the pairs k steps apart (where there are any).
    k along a trajectory bounds the shortest distance from above, so a "false short"
    pair may have a real shortcut; on the planner's pairs it is the error that matters,
    a usable pair that pi_g cannot take."""
    pairs = trajectory_pairs(buffer, CALIBRATION_K, pairs_per_k, rng)
    pairs = {k: ij for k, ij in pairs.items() if len(ij)}
    if not pairs:
        return {}
    ij = np.concatenate(list(pairs.values()))
    k = np.concatenate([np.full(len(v), k) for k, v in pairs.items()])
    V = agent.policy_values(agent.inputs(buffer.s[ij[:, 0]], buffer.s[ij[:, 1]]))[1]
    gamma = agent.cfg.gamma
    d = np.log(np.clip(V.astype(np.float64), np.finfo(np.float32).tiny, gamma)) / np.log(gamma)
    out = {f"calib_d_k{key}": float(np.median(d[k == key])) for key in pairs}
    if len(pairs) > 1:  # a constant d ranks nothing: correlation 0
        out["calib_rank"] = float(np.corrcoef(_ranks(d), _ranks(k))[0, 1]) if np.ptp(d) > 0 else 0.0
    if np.any(k >= far):
        out["calib_false_short"] = float(np.mean(d[k >= far] <= short))
    return out


def _ranks(x):
    """Ranks 1..n of x, ties given their average rank (as Spearman's correlation needs)."""
    values, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts  # the rank - 1 of each distinct value's first copy
    return (first + (counts + 1) / 2.0)[inverse]
