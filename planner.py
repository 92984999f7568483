"""Waypoint-based planning (Sec. 3.3 Eq. 1-3, Sec. 3.4 Eq. 7, Algorithm 2, Appendix B).

A plan p = (s_0, s_1, ...) through waypoints W is executed by running pi_{s_1} until
s_1 is reached, then pi_{s_2}, and so on. By Lemma 1 its expected external return is
R(p) = R_{s_1}(s_0) + V_{s_1}(s_0) R(p') (Eq. 1), so the value of the best plan obeys a
Bellman equation over waypoints, V(s) = max_{s' in W} R_{s'}(s) + V_{s'}(s) V(s') (Eq. 2),
solved by iterating it (Eq. 3): the R-network is the reward model, the goal-conditioned
value V_g(s) = E[gamma^T] the (state-dependent, multi-step) discount.
"""
import warnings
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from gcplan import lowest, reached


# ---- the paper: the waypoint DP (Eq. 3, Eq. 7) and Algorithm 2 -------------------------

def paper_iteration(R, V, R_target=None, V_target=None, tol=1e-6, max_iters=3000):
    """Algorithm 2's pre-plan as in the paper: from v = 0, until no entry changes by more
    than `tol` (at most `max_iters` sweeps),

        j    = argmax_j R[i, j] + V[i, j] v[j]       (Eq. 3: select with the online values)
        v[i] = R~[i, j] + V~[i, j] v[j]              (Eq. 7: evaluate with the min)

    with R~ = min(R, R'), V~ = min(V, V') given the targets R' = R_target, V' = V_target,
    and R~ = R, V~ = V (Eq. 3) without. Returns (v, {"iterations", "converged", "change"}).
    `solve` checks the inputs and runs this for the paper's planner."""
    R_e, V_e = (R, V) if R_target is None else (np.minimum(R, R_target), np.minimum(V, V_target))
    rows, v = np.arange(len(R)), np.zeros(len(R))  # float64: float32 cannot resolve tol near 1/(1-gamma)
    for it in range(1, max_iters + 1):
        # j = np.argmax(R + V * v, axis=1) (Eq. 3), with the same bits a block of rows at
        # a time, so that the scores stay in cache (faster for large N):
        j = _select((R, V, V), v)
        v_new = R_e[rows, j] + V_e[rows, j] * v[j]
        change, v = float(np.max(np.abs(v_new - v))), v_new
        if change <= tol:
            return v, {"iterations": it, "converged": True, "change": change}
    return v, {"iterations": max_iters, "converged": False, "change": change}


def solve(R, V, R_target=None, V_target=None, usable=None, solver="iterate", pessimistic=False,
          tol=1e-6, max_iters=3000, return_info=False, warn=True):
    """v[i] = V(w_i), the value of the best plan from every waypoint, for R[i, j] = R_{w_j}(w_i),
    V[i, j] = V_{w_j}(w_i), and the targets R', V' if given (R~ = min(R, R'), V~ = min(V, V')):

        Eq. 3 (no targets)   v[i] = max_j R[i, j] + V[i, j] v[j]
        Eq. 7 (targets)      v[i] = R~[i, j*] + V~[i, j*] v[j*],  j* = argmax_j R + V v[j]
        `pessimistic`        v[i] = max_j R~[i, j] + min(V[i, j] v[j], V'[i, j] v[j])

    The pessimistic backup reads the online and target networks as an ensemble of two: the
    lowest backup that R and V between theirs allow, a contraction like Eq. 3 (Eq. 7 need not
    converge). `usable` (boolean) restricts the max to those pairs, a row with none keeping
    all (`usable_pairs`); no other pair is read (they may be NaN, `pair_values`).
    solver="iterate": the paper's iteration from v = 0 until no entry changes by more than
    `tol`. solver="policy": exact policy iteration, a few dozen linear solves where the
    iteration takes thousands of sweeps; with Eq. 7's targets, the selection that solves
    Eq. 3 on the online values, evaluated exactly with the min (it cannot cycle).
    A RuntimeWarning if not converged (unless not `warn`, for callers that report
    info["converged"] themselves), a ValueError on overflow; with `return_info` also
    {"iterations", "converged", "change"}."""
    R = np.asarray(R)
    if usable is not None:
        usable = np.asarray(usable, bool)
        if usable.shape != R.shape:
            raise ValueError(f"usable must be {R.shape}, got shape {usable.shape}")
        usable = usable_pairs(usable)
    R = _check_matrix("R", R, usable=usable)
    V = _check_matrix("V", V, R.shape, usable)
    if (R_target is None) != (V_target is None):
        raise ValueError("give both R_target and V_target, or neither")
    if R_target is not None:
        R_target = _check_matrix("R_target", R_target, R.shape, usable)
        V_target = _check_matrix("V_target", V_target, R.shape, usable)
    for name, M in (("V", V), ("V_target", V_target)):
        M = M if M is None or usable is None else M[usable]
        if M is not None and not (np.min(M) >= 0 and np.max(M) < 1):
            raise ValueError(f"{name} must lie in [0, 1) for the iteration to converge, "
                             f"got range [{np.min(M):.4g}, {np.max(M):.4g}]")
    if solver not in ("iterate", "policy"):
        raise ValueError(f"solver must be 'iterate' or 'policy', got {solver!r}")
    if pessimistic and R_target is None:
        raise ValueError("pessimistic needs R_target and V_target")
    if max_iters < 1:
        raise ValueError(f"max_iters must be positive, got {max_iters}")
    if solver == "iterate" and usable is None and not pessimistic:
        v, info = paper_iteration(R, V, R_target, V_target, tol, max_iters)
    else:
        select, evaluate = backups(R, V, R_target, V_target, pessimistic, usable)
        step = _policy_iteration if solver == "policy" else _value_iteration
        v, info = step(select, evaluate, tol, max_iters)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"waypoint DP ({solver}) overflowed to non-finite values "
                         f"(max |R| = {np.max(np.abs(R if usable is None else R[usable])):.3g})")
    if warn and not info["converged"]:
        warnings.warn(f"waypoint DP ({solver}) did not converge in {info['iterations']} "
                      f"iterations (last change {info['change']:.3g})", RuntimeWarning, stacklevel=2)
    return (v, info) if return_info else v


def pair_values(agent, S, G, targets=True, chunk_pairs=4096, cutoff=None, memory_budget=4 * 2**30):
    """Pre-plan of Algorithm 2 for all pairs (s_i, g_j), as (len(S), len(G)) float32 arrays:

    a[i, j] = argmax_a Q(s_i, a, g_j),  V = Q(s_i, a, g_j),  R = R(s_i, a, g_j),
    and with `targets` the target networks' V' = Q'(s_i, a, g_j), R' = R'(s_i, a, g_j).
    V and V' are clipped to [0, gamma], where the true V_g(s) = E[gamma^T], T >= 1, lies
    (it keeps Eq. 3 a contraction). An ensemble (AgentConfig.critics) reads as one
    pessimistic network: a from the members' mean Q, each of V, R, V', R' their lowest.

    With the cut-off `cutoff` = gamma^k_max, R, V' and R' run only on the pairs the planner
    can read, "usable" = `usable_pairs`(V >= cutoff) (returned), and are NaN elsewhere; there
    a and V are bit for bit, R, V', R' within float32 rounding (`_forward_rows`), those
    without `cutoff`. Pairs run in chunks of about `chunk_pairs`; results above
    `memory_budget` bytes (about 24 len(S) len(G)) are refused with a ValueError.
    """
    S, G = np.asarray(S, np.float32), np.asarray(G, np.float32)
    n, m = len(S), len(G)
    need = n * m * (4 * (4 if targets else 2) + 8 + (cutoff is not None))
    if need > memory_budget:
        raise ValueError(f"the pair values of {n} x {m} pairs need about {need / 2**30:.1f} GiB, "
                         f"above the memory budget of {memory_budget / 2**30:.1f} GiB: use fewer "
                         "waypoints, or raise memory_budget")
    gamma = agent.cfg.gamma
    others = {"R": [net.online for net in agent.Rs]}  # an ensemble's members, each side
    if targets:
        others.update(V_target=[net.target for net in agent.Qs],
                      R_target=[net.target for net in agent.Rs])
    out = {name: np.empty((n, m), np.float32) for name in ("V", *others)}
    out["a"] = np.empty((n, m), np.int64)
    if cutoff is not None:
        out["usable"] = np.empty((n, m), bool)
    rows_per_chunk = max(1, chunk_pairs // m)
    for lo in range(0, n, rows_per_chunk):
        hi = min(n, lo + rows_per_chunk)
        x = agent.inputs(np.repeat(S[lo:hi], m, axis=0), np.tile(G, (hi - lo, 1)))
        a, V = agent.policy_values(x)
        pick = np.arange(len(a))
        out["a"][lo:hi] = a.reshape(hi - lo, m)
        out["V"][lo:hi] = np.clip(V, 0.0, gamma).reshape(hi - lo, m)
        usable = None
        if cutoff is not None:
            out["usable"][lo:hi] = usable_pairs(out["V"][lo:hi] >= cutoff)
            usable = out["usable"][lo:hi].ravel()
        outputs = _forward_rows([net for members in others.values() for net in members], x, usable)
        for name, members in others.items():  # each name's members, in the order given
            part, outputs = outputs[:len(members)], outputs[len(members):]
            if name == "V_target":  # Q' outputs as values (a distribution's E[gamma^T])
                part = [agent.values(y) for y in part]
            out[name][lo:hi] = lowest(y[pick, a] for y in part).reshape(hi - lo, m)
    if targets:
        np.clip(out["V_target"], 0.0, gamma, out=out["V_target"])
    return out


@dataclass(frozen=True)
class PlanConfig:
    """The planner variant; the defaults are the paper's planner (Algorithm 2: Eq. 7 for an
    agent trained with the TD3-style target, Eq. 3 without, iterated; every pair usable)."""
    solver: str = "iterate"        # "iterate" (Eq. 3/7 as in the paper) or "policy" (`solve`)
    bounds: bool = False           # project R onto the bounds from V and the reward range
    max_segment: int = None        # k_max: only the pairs with V >= gamma^k_max are usable
    min_segment: int = None        # k_min: of those, only the pairs with V <= gamma^k_min
    pessimistic: bool = False      # select and evaluate by the lowest backup of Q/Q', R/R'
    k_nearest: int = None          # of each waypoint's usable pairs keep the k nearest (SGM)
    near_fallback: bool = False    # a row with no usable pair keeps those within k_max of its nearest
    dead_ends: bool = False        # a waypoint with no usable pair is valued at the lowest return
    deadline_factor: float = None  # m: an edge fails unreached at m x its predicted steps (SGM)
    commit: bool = False           # follow a chosen waypoint until reached or its deadline (SGM)
    reward_from_values: bool = False  # R = r (1 - V) / (1 - gamma) for the one reward r, not R's net

    def __post_init__(self):
        if self.solver not in ("iterate", "policy"):
            raise ValueError(f"solver must be 'iterate' or 'policy', got {self.solver!r}")
        if self.max_segment is not None and not (isinstance(self.max_segment, int)
                                                 and self.max_segment >= 1):
            raise ValueError(f"max_segment must be None or an integer >= 1, got {self.max_segment}")
        k_min = self.min_segment
        if k_min is not None and not (isinstance(k_min, int) and self.max_segment is not None
                                      and 2 <= k_min <= self.max_segment):
            raise ValueError(f"min_segment must be None or an integer in [2, max_segment], with "
                             f"max_segment set, got {k_min} (V <= gamma holds already for 1)")
        if self.k_nearest is not None and not (isinstance(self.k_nearest, int) and self.k_nearest >= 1
                                               and self.max_segment is not None):
            raise ValueError(f"k_nearest must be None or an integer >= 1, with max_segment set, "
                             f"got {self.k_nearest}")
        if self.near_fallback and self.max_segment is None:
            raise ValueError("near_fallback needs max_segment: it widens the cut-off k_max")
        if self.dead_ends and (self.max_segment is None or not self.bounds):
            raise ValueError("dead_ends needs max_segment (which pairs are usable) and bounds "
                             "(the reward range, for the lowest return)")
        m = self.deadline_factor
        if m is not None and not (isinstance(m, (int, float)) and m > 0 and np.isfinite(m)):
            raise ValueError(f"deadline_factor must be None or a number > 0, got {m}")
        if self.commit and m is None:
            raise ValueError("commit needs deadline_factor, the multiple m of the predicted "
                             "steps that a waypoint is followed for")

    def cutoff(self, gamma):
        """The cut-off gamma^k_max on V_{s'}(s) of a usable pair (None without k_max:
        every pair is usable, as in the paper)."""
        return None if self.max_segment is None else gamma ** self.max_segment

    def floor(self, gamma):
        """The floor gamma^k_min: a usable pair has V_{s'}(s) <= it (None without k_min)."""
        return None if self.min_segment is None else gamma ** self.min_segment


class Planner:
    """Algorithm 2: pre-plan over the waypoints W, then act by re-planning at every step.

    The default planner, PlanConfig(bounds=True, max_segment=20, pessimistic=True)
    (run.PLANNERS' "bounds+cutoff+pessimistic"), takes these steps.
    Pre-plan (`__init__`):
      1. the pair values of W x W (`pairs`, `pair_values`): for every pair (w, w')
         a = pi_{w'}(w), V_{w'}(w), R_{w'}(w) and the target networks' V', R';
      2. R and R' projected onto the bounds that V, V' and the reward range imply
         (`reward_bounds`);
      3. the usable pairs: V_{w'}(w) >= gamma^20, a row with none keeping all (`usable`);
         R, V' and R' run only there;
      4. V(w) for every w in W, the pessimistic DP on the usable pairs (`solve`),
         V(w) = max_{w'} min(R, R')_{w'}(w) + min(V_{w'}(w) V(w'), V'_{w'}(w) V(w')).
    Get an action (`act`), at every step, from the state s:
      5. the pair values of s x W (`next_waypoint`);
      6. s_next = argmax over the usable w of min(R, R')_w(s) + min(V_w(s) V(w), V'_w(s) V(w)),
         step 4's backup at s (`backups`, `plan_step`);
      7. return pi_{s_next}(s), the action a of the pair (s, s_next).

    The other variants of `plan` (a PlanConfig; default the paper's planner): an agent
    trained with Eq. 6's clipped target (`clipped`) plans by Eq. 7 unless `pessimistic`,
    one without by Eq. 3; solver="policy" solves step 4 by policy iteration;
    without `bounds` no step 2, without `max_segment` every pair is usable, `min_segment`
    keeps of them only those k_min or more steps away, `k_nearest`
    keeps the k nearest of each row's usable pairs, `near_fallback` keeps a row without
    usable pairs only those within k_max of its nearest, `dead_ends` values the waypoints
    whose rows have no usable pair at the lowest return (`dead_ends`, after step 2; the
    mask is `dead`). `preplanned`: step 1 done already
    (`pair_values(agent, W, W)` with targets, holding every pair this planner reads),
    shared between variants; `all_pairs`: every network on every pair, as a reference;
    `warn`: whether step 4's solves warn when the DP does not converge (`solve`; off for
    callers that report `info["converged"]`: a warnings filter is process-wide, not
    per thread).
    `terminal` (beyond the paper): which waypoints are terminal states, e.g. MountainCar's
    flag from the buffer; their rows are `absorbing`, so step 4 values them at exactly 0.
    """

    def __init__(self, agent, waypoints, reward_range=None, plan=None, preplanned=None,
                 chunk_pairs=4096, all_pairs=False, terminal=None, warn=True):
        self.agent, self.chunk_pairs, self.all_pairs, self.warn = agent, chunk_pairs, all_pairs, warn
        self.plan = plan = PlanConfig() if plan is None else plan
        self.gamma, self.targets = agent.cfg.gamma, agent.cfg.clipped
        if plan.bounds and reward_range is None:
            raise ValueError("bounds need the reward range (r_lo, r_hi)")
        if plan.pessimistic and not self.targets:
            raise ValueError("the pessimistic planner needs an agent trained with the target "
                             "networks (clipped=True)")
        if plan.deadline_factor is not None:
            raise ValueError("this planner does not clean up failed edges: the plan's "
                             "deadline_factor is CleanupPlanner's (make_planner)")
        if getattr(agent, "R", None) is None:
            raise ValueError("the planner needs a goal-conditioned agent with an R-network, "
                             "not the standard-RL baseline")
        self.reward_range = reward_range if plan.bounds else None
        if plan.reward_from_values and (reward_range is None or reward_range[0] != reward_range[1]):
            raise ValueError(f"R from V needs one reward per step, got the reward range {reward_range}")
        self.reward = reward_range[0] if plan.reward_from_values else None
        self.W = self._states("waypoints", waypoints)
        self.terminal = None if terminal is None else np.asarray(terminal, bool)
        if self.terminal is not None and self.terminal.shape != (len(self.W),):
            raise ValueError(f"terminal must mark each of the {len(self.W)} waypoints, "
                             f"got shape {self.terminal.shape}")
        self.cutoff = plan.cutoff(self.gamma)
        if preplanned is None:
            pv = self.pairs(self.W, self.targets)
        else:
            pv = self._project({k: np.array(x) for k, x in preplanned.items()})
            if "usable" in pv:  # made with a cut-off: are R, V', R' there wherever this one reads?
                reads = self.usable(pv)
                if np.any((True if reads is None else reads) & ~pv["usable"]):
                    raise ValueError("the pre-plan holds R, V' and R' only on the pairs of "
                                     "another cut-off (pair_values' cutoff): this planner "
                                     "would read pairs it lacks")
        if plan.dead_ends:
            self.dead = dead_ends(pv, self.cutoff, self.lowest_return(), self.terminal)
        if self.terminal is not None:
            absorbing(pv, self.terminal)
        self._solve(pv)
        self.start_episode()

    def lowest_return(self):
        """The lowest discounted return from a state that is not terminal that the reward
        range allows: R's lower bound at V = 0 (`reward_bounds`), r_lo if r_lo > 0 (the
        episode may end after one step), else r_lo / (1 - gamma) (r_lo forever)."""
        return float(reward_bounds(0.0, *self.reward_range, self.gamma)[0])

    def _states(self, name, S):
        """S as a non-empty (n, state_dim) float32 array of finite states, else a ValueError."""
        S = np.asarray(S, np.float32)
        dim = self.agent.state_dim
        if S.ndim != 2 or len(S) == 0 or S.shape[1] != dim:
            raise ValueError(f"{name} must be a non-empty (n, {dim}) array, got shape {S.shape}")
        if not np.all(np.isfinite(S)):
            raise ValueError(f"{name} must be finite, got non-finite entries")
        return S

    def pairs(self, S, targets):
        """Steps 1-2 (5 for a state): pair_values of the states S against W, R projected
        onto its bounds; with a cut-off, R, V' and R' only on the usable pairs (unless
        `all_pairs`)."""
        cutoff = None if self.all_pairs else self.cutoff
        return self._project(pair_values(self.agent, S, self.W, targets, self.chunk_pairs, cutoff))

    def _project(self, pv):
        """With `bounds`, R (and R') clipped in place to the bounds that V (V') implies.
        With `reward_from_values`, R = r (1 - V) / (1 - gamma) (R' from V') instead: the
        return of a segment that does not end the episode on its way, every step paying
        the one reward r. With the terminal states among the waypoints (`terminal`), a
        segment need not end the episode to reach them, so this is R's exact value then
        (tests/test_exact.py); it lies within the bounds (their lower one if r <= 0).
        Without a terminal waypoint every backup is then r / (1 - gamma): no plan differs."""
        for r, v in (("R", "V"), ("R_target", "V_target")):
            if r not in pv:
                continue
            if self.reward is not None:  # within the bounds already: no clip to compute
                pv[r] = (self.reward * (1 - pv[v]) / (1 - self.gamma)).astype(np.float32)
            elif self.reward_range is not None:
                lower, upper = reward_bounds(pv[v], *self.reward_range, self.gamma)
                np.clip(pv[r], lower, upper, out=pv[r])
        return pv

    def usable(self, pv):
        """Step 3: the usable pairs of the pair values pv (None: every pair), V >= gamma^k_max,
        a row with none keeping all (`usable_pairs`). Beyond the paper: with `near_fallback`
        such a row keeps only the pairs within k_max steps of its nearest prediction,
        V >= gamma^k_max max_j V[i, j], not every far waypoint; with `min_segment`, of the
        usable pairs only those with V <= gamma^k_min, a row with none keeping them (the
        reach test ends a segment within delta of its waypoint, the DP goes on from the
        waypoint itself: a chain of one-step segments, or a waypoint its own next, valued
        r / (1 - gamma), plans to balance on waypoints the states drift away from); with
        `k_nearest`, of those only the k of largest V in each row, ties kept (SGM: the
        graph stays sparse where states crowd)."""
        if self.cutoff is None:
            return None
        V = pv["V"]
        fallback = V >= self.cutoff * V.max(axis=1, keepdims=True) if self.plan.near_fallback else True
        usable = usable_pairs(V >= self.cutoff, fallback)
        if self.plan.min_segment is not None:  # a row with none at least k_min away keeps these
            usable = usable_pairs(usable & (V <= self.plan.floor(self.gamma)), usable)
        k = self.plan.k_nearest
        if k is None or k >= usable.shape[1]:
            return usable
        V = np.where(usable, V, -np.inf)
        kth = np.partition(V, -k, axis=1)[:, [-k]]  # the k-th largest V of each row
        return usable & (V >= kth)

    def _solve(self, pv):
        """Step 4: V(w) for every waypoint (`solve`) on the usable pairs of the pre-plan pv;
        and the plan from each w, kept for diagnostics (exact.py): its next waypoint
        j*(w) (`selection`) and that segment's R and V as the backup evaluates them
        (`selected`: Eq. 3's R, V; Eq. 7's and the pessimistic backup's min(R, R'),
        min(V, V') where V(w_j*) >= 0)."""
        targets = (pv["R_target"], pv["V_target"]) if self.targets else (None, None)
        usable = self.usable(pv)
        self.v, self.info = solve(pv["R"], pv["V"], *targets, usable=usable,
                                  solver=self.plan.solver, pessimistic=self.plan.pessimistic,
                                  return_info=True, warn=self.warn)
        select, evaluate = backups(pv["R"], pv["V"], *targets, self.plan.pessimistic, usable)
        self.selection = plan_step(select, evaluate, self.v)[0]
        segment = _take(evaluate, (np.arange(len(self.v)), self.selection))
        self.selected = (segment[0], _discounts(segment, self.v, self.selection))

    def next_waypoint(self, s, evaluate=False):
        """Steps 5-6: s_next = argmax_{s'} R_{s'}(s) + V_{s'}(s) V(s') over the usable
        waypoints (the selecting backup of `backups`); returns its index, its value (the
        evaluating backup at it) and the pair values of s. The target networks run only
        where they are needed."""
        targets = self.targets and (evaluate or self.plan.pessimistic)
        pv = self.pairs(self._states("the state", np.reshape(s, (1, -1))), targets)
        select, evaluation = backups(pv["R"], pv["V"], pv.get("R_target"), pv.get("V_target"),
                                     self.plan.pessimistic, self.usable(pv))
        j, value = plan_step(select, evaluation, self.v)
        return int(j[0]), float(value[0]), pv

    def act(self, s):
        """Steps 5-7: pi_{s_next}(s) for s_next = `next_waypoint`(s)."""
        j, _, pv = self.next_waypoint(s)
        return int(pv["a"][0, j])

    def start_episode(self):
        """A new episode begins (Algorithm 2 carries nothing from step to step)."""

    def value(self, s):
        """The planner's estimate V(s) of the external discounted return from s: one
        backup of the pre-planned values, evaluated as in pre-planning (Eq. 3, Eq. 7 or
        the pessimistic backup)."""
        return self.next_waypoint(s, evaluate=True)[1]


def plan_episode(env, planner, seed):
    """One episode acting with the planner, re-planning at every step (Sec. 4.2).

    Returns (undiscounted external return, discounted return sum_t gamma^t r_t, and the
    planner's estimate V(s_0) of the latter, Sec. 4.3)."""
    s, _ = env.reset(seed=seed)
    planner.start_episode()
    estimate, gamma = planner.value(s), planner.gamma
    total, discounted, discount, done = 0.0, 0.0, 1.0, False
    while not done:
        s, r, terminated, truncated, _ = env.step(planner.act(s))
        total, discounted, discount = total + r, discounted + discount * r, discount * gamma
        done = terminated or truncated
    return total, discounted, estimate


# ---- beyond the paper: SGM's cleanup of failed edges while acting ----------------------

class Pursuit(NamedTuple):
    """The waypoint w_j pursued, from w_i, until step `deadline` of the episode."""
    waypoint: int    # j
    origin: int      # i, the waypoint nearest to s when w_j was chosen: the edge (w_i, w_j)
    deadline: float  # the step at which an unreached w_j has failed


class CleanupPlanner(Planner):
    """Algorithm 2 with SGM's cleanup of failed edges while acting (re-planning at every step).

    Choosing w_j at s starts its `pursuit` from w_i, the waypoint nearest to s (largest
    V_{w_i}(s)), with the deadline m log_gamma V_{w_j}(s) steps later: m times the steps
    the agent predicts (m = plan.deadline_factor). Reaching w_j or choosing another waypoint
    ends the pursuit; with `commit`, only reaching w_j or the deadline does, and pi_{w_j}
    acts until then without re-planning. If w_j is still pursued and unreached at the
    deadline, the edge (w_i, w_j) has failed: it is removed (`remove`), V(w) re-solved
    without it, and s plans again. Removed edges stay removed in later episodes; each row
    keeps its last usable pair. Needs `delta`, the reach test's scale (`gcplan.reached`)."""

    def __init__(self, agent, waypoints, reward_range, plan, delta=None, **kw):
        if delta is None:
            raise ValueError("the cleanup needs delta, the scale of the reach test")
        self.cleanups = 0  # the edges removed so far
        algorithm2 = replace(plan, deadline_factor=None, commit=False)  # Planner refuses these
        super().__init__(agent, waypoints, reward_range, algorithm2, **kw)
        self.plan, self.delta = plan, delta
        self.removed = np.zeros((len(self.W),) * 2, bool)  # removed[i, j]: the edge (w_i, w_j)

    def _solve(self, pv):
        self.preplan = pv  # the pre-plan's pair values, kept to solve again after a removal
        super()._solve(pv)

    def usable(self, pv):
        """The usable pairs without the removed edges: for the pre-plan (W x W) those of
        each row's waypoint, for a state (1 x W) those of its nearest waypoint (for N = 1
        the same); a row whose usable pairs were all removed keeps them: it needs a next
        waypoint, and the other pairs' values were never computed (`pair_values`' cutoff)."""
        usable = super().usable(pv)
        if not self.cleanups:
            return usable
        usable = np.ones(pv["V"].shape, bool) if usable is None else usable
        removed = self.removed if len(usable) == len(self.W) else self.removed[_nearest(pv)]
        return usable_pairs(usable & ~removed, fallback=usable)

    def remove(self, i, j):
        """Remove the edges (w_i, w_j) (indices, or index arrays as removed[i, j] takes them)
        and, if any was not removed yet, solve V(w) again without them; returns how many
        were new."""
        self.removed[i, j] = True
        new = int(np.count_nonzero(self.removed)) - self.cleanups
        if new:
            self.cleanups += new
            self._solve(self.preplan)
        return new

    def start_episode(self):
        """A new episode begins: no waypoint is pursued, at step 0."""
        self.pursuit, self.steps = None, 0

    def act(self, s):
        """pi_{s_next}(s) for Algorithm 2's s_next after the cleanup (`_clean_up`); with
        `commit`, pi_{w_j}(s) for the waypoint pursued until reached or its deadline."""
        if self.plan.commit and self._following(s):
            self.steps += 1
            return self.agent.act(s, self.W[self.pursuit.waypoint])
        j, _, pv = self.next_waypoint(s)
        j, pv = self._clean_up(s, j, pv)
        return int(pv["a"][0, j])

    def _following(self, s):
        """Whether the waypoint pursued is neither reached nor past its deadline."""
        p = self.pursuit
        return (p is not None and self.steps < p.deadline
                and not reached(s, self.W[p.waypoint], self.delta))

    def _clean_up(self, s, j, pv):
        """The pursuit after choosing w_j at s, and w_j again if its edge failed here."""
        step, p = self.steps, self.pursuit
        self.steps += 1
        unreached = p is not None and not reached(s, self.W[p.waypoint], self.delta)
        pursued = unreached and p.waypoint == j
        if unreached and step >= p.deadline and (pursued or self.plan.commit):
            if self.remove(p.origin, p.waypoint):  # else kept as a row's last edge
                j, _, pv = self.next_waypoint(s)
            pursued = False
        if not pursued:
            V = float(pv["V"][0, j])
            predicted = np.log(V) / np.log(self.gamma) if V > 0 else np.inf  # log_gamma V_{w_j}(s)
            self.pursuit = Pursuit(j, int(_nearest(pv)[0]),
                                   step + np.ceil(self.plan.deadline_factor * predicted))
        return j, pv


def make_planner(agent, waypoints, reward_range=None, plan=None, delta=None, **kw):
    """The planner of the variant `plan` (the arguments of Planner): a CleanupPlanner if
    the plan cleans up failed edges (a deadline_factor), which needs `delta`, the reach
    test's scale; else a Planner."""
    if plan is not None and plan.deadline_factor is not None:
        return CleanupPlanner(agent, waypoints, reward_range, plan, delta=delta, **kw)
    return Planner(agent, waypoints, reward_range, plan, **kw)


# ---- beyond the paper: the generalised backup, and the speed tricks ---------------------

def absorbing(pv, terminal, value=0.0):
    """Lemma 1 with nothing after termination: the rows of the terminal states (the
    boolean mask `terminal` over the rows of pv) get V = V' = 0 and R = R' = `value`
    (0 for a terminal state), in place, so that the waypoint DP values them at exactly
    `value` and a segment into one is worth its R alone."""
    for k in ("V", "V_target"):
        if k in pv:
            pv[k][terminal] = 0.0
    for k in ("R", "R_target"):
        if k in pv:
            pv[k][terminal] = value
    return pv


def dead_ends(pv, cutoff, lowest, terminal=None):
    """Beyond the paper: the waypoints w (rows of the pre-plan pv) with no usable pair,
    V_{w'}(w) < gamma^k_max for every w' in W (terminal waypoints aside), made `absorbing`
    at the value `lowest`, in place: Eq. 2's max over their row would read only pairs
    beyond the cut-off, the far distances the cut-off does not trust. Returns the mask of
    those waypoints."""
    dead = ~(pv["V"] >= cutoff).any(axis=1)
    if terminal is not None:
        dead &= ~terminal
    absorbing(pv, dead, lowest)
    return dead


def usable_pairs(pairs, fallback=True):
    """The pairs `pairs` (boolean), except that a row with none keeps all of its pairs (a
    waypoint must always have a next one), or those of `fallback` if given."""
    return pairs | (fallback & ~pairs.any(axis=-1, keepdims=True))


def backups(R, V, R_target=None, V_target=None, pessimistic=False, usable=None):
    """(select, evaluate), each a backup (R_b, V_lo, V_hi) whose value at v is
    R_b[i, j] + V_b[i, j] v[j] with V_b = V_lo where v[j] >= 0 and V_hi where v[j] < 0:
    the lowest backup over V in [V_lo, V_hi]. j* = argmax_j of `select` is the next
    waypoint, `evaluate` at j* its value. Eq. 3: (R, V, V) for both; Eq. 7: select
    (R, V, V), evaluate (min(R, R'), min(V, V'), min(V, V')); the pessimistic ensemble:
    (min(R, R'), min(V, V'), max(V, V')) for both, since with a shared R
    min(R + V v, R + V' v) = R + min(V v, V' v) (see `solve`).
    Pairs outside `usable` (with `usable_pairs`) get R = -inf, V = 0 in `select`: never chosen."""
    select = evaluate = (R, V, V)
    if R_target is not None:
        R_low, V_low = np.minimum(R, R_target), np.minimum(V, V_target)
        if pessimistic:
            select = evaluate = (R_low, V_low, np.maximum(V, V_target))
        else:
            evaluate = (R_low, V_low, V_low)
    if usable is not None:  # the pairs outside are never chosen, whatever (NaN) they hold
        usable = usable_pairs(usable)
        select = (np.where(usable, select[0], -np.inf),
                  *(V_b if V_b is V else np.where(usable, V_b, 0.0) for V_b in select[1:]))
    if R_target is None or pessimistic:
        evaluate = select  # the selecting values evaluate, too
    return select, evaluate


def plan_step(select, evaluate, v):
    """One backup of `backups` at the values v: (j*, value), j* = argmax_j of `select` (for
    each row, Algorithm 2's s_next) and `evaluate` at j*, R_b[i, j*] + V_b[i, j*] v[j*]."""
    best = _select(select, v)
    return best, _backup(evaluate, v, best)


def _discounts(backup, v, cols=None):
    """V_b of `backups`, the discount V_{s'}(s) of Eq. 3 / Eq. 7 for the values v: V_lo
    where v[j] >= 0, V_hi elsewhere, j the column (or, for a backup taken at some pairs,
    `cols`). (Rounding is monotone, so V_b v[j] = min(V_lo v[j], V_hi v[j]) exactly.)"""
    _, lo, hi = backup
    if lo is hi or np.min(v) >= 0:
        return lo
    return hi if np.max(v) < 0 else np.where((v if cols is None else v[cols]) >= 0, lo, hi)


def _scores(backup, v, cols=None):
    """The scores of Eq. 3 / Eq. 7's selection, R_{s'}(s) + V_{s'}(s) V(s'), as
    R_b + V_b v[j] for the backup (R_b, V_lo, V_hi) of `backups` and the values v, in
    float64; j the column, or `cols` for a backup taken at some pairs (`_take`)."""
    s = _discounts(backup, v, cols) * (v if cols is None else v[cols])
    s += backup[0]
    return s


def _select(backup, v, block=64):
    """The selection of Eq. 3 / Eq. 7 (Algorithm 2's s_next), j*[i] = argmax_j
    R_b[i, j] + V_b[i, j] v[j], a block of rows at a time so that the scores stay in cache."""
    n = len(backup[0])
    best = np.empty(n, np.int64)
    for lo in range(0, n, block):
        best[lo:lo + block] = np.argmax(_scores(_take(backup, slice(lo, lo + block)), v), axis=1)
    return best


def _backup(backup, v, best):
    """The value of Eq. 3 / Eq. 7 at the selection j* = best, R_b[i, j*] + V_b[i, j*] v[j*]."""
    return _scores(_take(backup, (np.arange(len(best)), best)), v, best)


def _value_iteration(select, evaluate, tol, max_iters, v=None):
    """v <- backup of `evaluate` at j* = the argmax of `select`'s (Eq. 3 / Eq. 7), from v
    (default 0). Where one backup both selects and evaluates (Eq. 3, the pessimistic
    one), a contraction, the sweeps skip the pairs that can no longer be selected
    (`_candidates`): the same iterates, one value per row being the best score."""
    v = np.zeros(len(select[0])) if v is None else v  # float64: float32 cannot resolve tol
    c = _contraction(select) if evaluate is select else None
    candidates, pruned_at, direction, change = None, np.inf, 0, np.inf
    for it in range(1, max_iters + 1):
        v_new = (plan_step(select, evaluate, v)[1] if candidates is None
                 else _best_scores(candidates, v))
        if it == 1:  # T is monotone: if T v >= v once, the iterates rise ever after
            direction = 1 if np.all(v_new >= v) else -1 if np.all(v_new <= v) else 0
        change = float(np.max(np.abs(v_new - v)))
        v = v_new
        if change <= tol:
            return v, {"iterations": it, "converged": True, "change": change}
        if c is not None and change <= pruned_at / 2:  # each prune halves the distance bound
            candidates = _candidates(select, candidates, v, c / (1 - c) * change, direction)
            pruned_at = change
    return v, {"iterations": max_iters, "converged": False, "change": change}


def _contraction(select):
    """The contraction factor c = max V_hi over the usable pairs (R_b > -inf) of a
    backup that selects and evaluates: |T u - T w| <= c |u - w| in the sup norm."""
    c = float(np.max(select[2][select[0] > -np.inf]))
    return c if c < 1 else None


def _best_scores(candidates, v):
    """One sweep of Eq. 3 (or the pessimistic backup) on the candidate pairs (rows,
    cols, starts, backup) of `_candidates`: for every row i, max_j R_b[i, j] + V_b[i, j] v[j]
    over its candidates, which is the backup at j*."""
    _, cols, starts, backup = candidates
    return np.maximum.reduceat(_scores(backup, v, cols), starts)


def _candidates(select, candidates, v, r, direction, block=64):
    """Value iteration's action elimination (MacQueen, 1967): the candidates, the pairs
    (i, j) of `candidates` (None: all) that a later sweep can still select. With
    contraction factor c every later iterate lies within r = c/(1-c) |v - v_prev| of the
    fixed point, so within 2r of v; if the iteration rises (direction 1), between v and
    v + r; if it falls, between v - r and v. A score R_b + V_b v[j] grows with v[j], so j
    can win row i only if its score at the upper end reaches the row's best score at the
    lower end. Returns (rows, cols, starts, the backup on them): the pairs flat, row by
    row, each row's first at `starts`; every row keeps its best pair."""
    r = r * (1 if direction else 2) + 1e-9 * max(1.0, float(np.max(np.abs(v))))  # + rounding
    lo, hi = v - (r if direction <= 0 else 0.0), v + (r if direction >= 0 else 0.0)
    if candidates is None:  # all pairs, a block of rows at a time
        n = len(v)
        keep = np.empty(select[0].shape, bool)
        for i in range(0, n, block):
            part = _take(select, slice(i, i + block))
            best_lo = _scores(part, lo).max(axis=1, keepdims=True)
            keep[i:i + block] = _scores(part, hi) >= best_lo
        rows, cols = np.nonzero(keep)
        backup = _take(select, (rows, cols))
    else:
        rows, cols, starts, backup = candidates
        best_lo = np.maximum.reduceat(_scores(backup, lo, cols), starts)
        keep = _scores(backup, hi, cols) >= best_lo[rows]
        rows, cols, backup = rows[keep], cols[keep], _take(backup, keep)
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    return rows, cols, starts, backup


def _take(backup, index):
    """The backup (R_b, V_lo, V_hi) at `index`, V_hi still V_lo itself where it was."""
    R, lo = backup[0][index], backup[1][index]
    return R, lo, lo if backup[2] is backup[1] else backup[2][index]


def _evaluate(backup, v, best):
    """The exact value u of a fixed selection j* = best, with the discounts V_b that the
    signs of v pick: solve u = R_b[i, j*] + V_b[i, j*] u[j*]."""
    rows = np.arange(len(best))
    at_best = _take(backup, (rows, best))
    A = np.eye(len(best))
    A[rows, best] -= _discounts(at_best, v, best)
    return np.linalg.solve(A, at_best[0].astype(np.float64))


def _policy_iteration(select, evaluate, tol, max_iters):
    """Exact policy iteration of the selecting backup: evaluate the selection j* (with the
    discounts the signs of v pick at j*, for the pessimistic backup) by one linear solve,
    re-select, stop when selection and signs repeat those of the previous round: then
    v is the exact fixed point. A longer cycle (a tie, or signs that flip) is settled by
    sweeps of the iteration, which converges from there. With Eq. 7's targets the
    selection so found on the online values is then evaluated once, exactly, with the
    min: selection and evaluation stay decoupled, and no loop between them can cycle."""
    v, seen, previous = np.zeros(len(select[0])), set(), None
    for rounds in range(1, max_iters + 1):
        best = _select(select, v)
        key = best.tobytes() + (b"" if select[1] is select[2] else (v[best] >= 0).tobytes())
        if key == previous or key in seen:
            break
        seen.add(key)
        previous = key
        v = _evaluate(select, v, best)
    info = {"iterations": len(seen), "converged": key == previous, "change": 0.0}
    if evaluate is not select:
        return _evaluate(evaluate, v, best), {**info, "converged": key in seen}
    if not info["converged"]:
        v, sweeps = _value_iteration(select, evaluate, tol, max(1, max_iters - rounds), v)
        info = {**sweeps, "iterations": len(seen) + sweeps["iterations"]}
    return v, info


def reward_bounds(V, r_lo, r_hi, gamma):
    """Bounds on R_g(s) implied by V = V_g(s) and per-step rewards in [r_lo, r_hi].

    Let tau >= 1 be the step at which the segment ends (g reached or the episode
    terminated; tau = inf if neither) and T the step at which g is reached. Then
    R_g(s) = E[sum_{t<tau} gamma^t r_t] and V = E[gamma^T 1[g reached]] <= E[gamma^tau],
    so E[sum_{t<tau} gamma^t] = E[1 - gamma^tau] / (1 - gamma) <= (1 - V) / (1 - gamma).
    If r_hi >= 0, sum_{t<tau} gamma^t r_t <= r_hi sum_{t<tau} gamma^t, so
    R_g(s) <= r_hi (1 - V) / (1 - gamma); if r_hi < 0, the first reward alone bounds it,
    R_g(s) <= r_hi. Symmetrically R_g(s) >= r_lo (1 - V) / (1 - gamma) if r_lo <= 0,
    else R_g(s) >= r_lo. Returns (lower, upper), arrays shaped like V.
    """
    V = np.asarray(V, np.float64)
    span = (1.0 - V) / (1.0 - gamma)
    upper = r_hi * span if r_hi >= 0 else np.full_like(V, r_hi)
    lower = r_lo * span if r_lo <= 0 else np.full_like(V, r_lo)
    return lower, upper


def _nearest(pv):
    """The waypoint nearest to each state of the pair values pv: argmax_w V_w(s)."""
    return np.argmax(pv["V"], axis=1)


def _forward_rows(nets, x, rows=None):
    """[net(x) for net in nets] on the rows where `rows` (boolean) holds, NaN elsewhere.
    The hidden layers run on those rows alone; the last, narrow and cheap, on a batch of
    the full shape with the rows in place, which some kernels need to round it as net(x)
    does (a narrow product, or a single row, is rounded by batch size and row position).
    The result is net(x) within float32 rounding on every kernel, and bit for bit on
    those whose wide products round alike whatever the number of rows (not the FMA
    kernels, e.g. OpenBLAS's Haswell). The nets share that batch (their last hidden
    layers are as wide)."""
    if rows is None or rows.all():
        return [net(x) for net in nets]
    idx = np.flatnonzero(rows)
    x_rows = x[np.resize(idx, max(2, len(idx)))]
    h = np.zeros((len(x), nets[0].sizes[-2]), nets[0].dtype)  # the rows outside stay 0
    outputs = []
    for net in nets:
        h[idx] = net.forward(x_rows)[1][-1][:len(idx)]
        y = h @ net.params[-2]
        y += net.params[-1]
        y[~rows] = np.nan
        outputs.append(y)
    return outputs


def _check_matrix(name, M, shape=None, usable=None):
    """M as an array, if square (of `shape`) and finite on the `usable` pairs (default all)."""
    M = np.asarray(M)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or M.size == 0 or (shape is not None and M.shape != shape):
        want = f"{shape}" if shape is not None else "square (N, N) with N >= 1"
        raise ValueError(f"{name} must be {want}, got shape {M.shape}")
    if not np.all(np.isfinite(M if usable is None else M[usable])):
        raise ValueError(f"{name} has non-finite entries")
    return M
