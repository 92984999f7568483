"""Waypoint-based planning (Sec. 3.3 Eq. 1-3, Sec. 3.4 Eq. 7, Algorithm 2, Appendix B).

A plan p = (s_0, s_1, ...) through waypoints W is executed by running pi_{s_1} until
s_1 is reached, then pi_{s_2}, and so on. By Lemma 1 its expected external return is
R(p) = R_{s_1}(s_0) + V_{s_1}(s_0) R(p') (Eq. 1), so the value of the best plan obeys a
Bellman equation over waypoints, V(s) = max_{s' in W} R_{s'}(s) + V_{s'}(s) V(s') (Eq. 2),
solved by iterating it (Eq. 3): the R-network is the reward model, the goal-conditioned
value V_g(s) = E[gamma^T] the (state-dependent, multi-step) discount.
"""
import warnings

import numpy as np


def _check_matrix(name, M, shape=None):
    M = np.asarray(M)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or (shape is not None and M.shape != shape):
        want = f"{shape}" if shape is not None else "square (N, N)"
        raise ValueError(f"{name} must be {want}, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} has non-finite entries")
    return M


def solve(R, V, R_target=None, V_target=None, tol=1e-6, max_iters=10_000):
    """The value v[i] = V(w_i) of the best plan from every waypoint, R[i, j] = R_{w_j}(w_i),
    V[i, j] = V_{w_j}(w_i).

    Without targets, the fixed point of Eq. 3, v[i] <- max_j R[i, j] + V[i, j] v[j].
    With targets, Eq. 7: select j* = argmax_j R[i, j] + V[i, j] v[j], then evaluate
    v[i] <- min(R, R')[i, j*] + min(V, V')[i, j*] v[j*]. Stops when no entry changes by
    more than `tol`; Eq. 7 need not converge, and a warning says so when it does not.
    """
    R = _check_matrix("R", R)
    V = _check_matrix("V", V, R.shape)
    if (R_target is None) != (V_target is None):
        raise ValueError("give both R_target and V_target, or neither")
    targets = R_target is not None
    if targets:
        R_eval = np.minimum(R, _check_matrix("R_target", R_target, R.shape))
        V_eval = np.minimum(V, _check_matrix("V_target", V_target, R.shape))
    for name, M in (("V", V), ("V_target", V_target)):
        if M is not None and not (np.min(M) >= 0 and np.max(M) < 1):
            raise ValueError(f"{name} must lie in [0, 1) for the iteration to converge, "
                             f"got range [{np.min(M):.4g}, {np.max(M):.4g}]")
    rows = np.arange(len(R))
    v = np.zeros(len(R))  # float64: float32 cannot resolve tol on values near 1/(1-gamma)
    for _ in range(max_iters):
        scores = R + V * v
        if targets:
            best = np.argmax(scores, axis=1)
            v_new = R_eval[rows, best] + V_eval[rows, best] * v[best]
        else:
            v_new = np.max(scores, axis=1)
        change = np.max(np.abs(v_new - v))
        v = v_new
        if change <= tol:
            return v
    warnings.warn(f"waypoint DP did not converge in {max_iters} iterations "
                  f"(last change {change:.3g} > tol {tol:g})", RuntimeWarning, stacklevel=2)
    return v


def pair_values(agent, S, G, targets=True, chunk_pairs=4096):
    """Pre-plan of Algorithm 2 for all pairs (s_i, g_j), as (len(S), len(G)) float32 arrays:

    a[i, j] = argmax_a Q(s_i, a, g_j),  V = Q(s_i, a, g_j),  R = R(s_i, a, g_j),
    and with `targets` the target networks' V' = Q'(s_i, a, g_j), R' = R'(s_i, a, g_j).
    V and V' are clipped to [0, gamma]: the true V_g(s) = E[gamma^T] with T >= 1 lies
    there, and it keeps Eq. 3 a contraction. Pairs go through the networks in chunks of
    about `chunk_pairs`, so memory stays bounded whatever N is.
    """
    S, G = np.asarray(S, np.float32), np.asarray(G, np.float32)
    n, m = len(S), len(G)
    nets = {"V": agent.Q.online, "R": agent.R.online}
    if targets:
        nets.update(V_target=agent.Q.target, R_target=agent.R.target)
    out = {name: np.empty((n, m), np.float32) for name in nets}
    out["a"] = np.empty((n, m), np.int64)
    rows_per_chunk = max(1, chunk_pairs // m)
    for lo in range(0, n, rows_per_chunk):
        hi = min(n, lo + rows_per_chunk)
        x = np.concatenate([np.repeat(S[lo:hi], m, axis=0), np.tile(G, (hi - lo, 1))], axis=1)
        q = nets["V"](x)
        a = np.argmax(q, axis=1)
        pick = np.arange(len(a))
        out["a"][lo:hi] = a.reshape(hi - lo, m)
        for name, net in nets.items():
            y = (q if name == "V" else net(x))[pick, a]
            out[name][lo:hi] = y.reshape(hi - lo, m)
    gamma = agent.cfg.gamma
    for name in ("V", "V_target"):
        if name in out:
            np.clip(out[name], 0.0, gamma, out=out[name])
    return out


class Planner:
    """Algorithm 2: pre-plan over the waypoints W, then act by re-planning at every step."""

    def __init__(self, agent, waypoints, chunk_pairs=4096, tol=1e-6, max_iters=10_000):
        self.agent, self.chunk_pairs = agent, chunk_pairs
        self.W = np.asarray(waypoints, np.float32)
        self.targets = agent.cfg.clipped  # Eq. 7 with the TD3-style correction, else Eq. 3
        pv = pair_values(agent, self.W, self.W, self.targets, chunk_pairs)
        self.v = solve(pv["R"], pv["V"], pv.get("R_target"), pv.get("V_target"), tol, max_iters)

    def _next_waypoint(self, s, targets):
        pv = pair_values(self.agent, np.atleast_2d(s), self.W, targets, self.chunk_pairs)
        j = int(np.argmax(pv["R"][0] + pv["V"][0] * self.v))
        return j, pv

    def act(self, s):
        """s_next = argmax_{s'} R_{s'}(s) + V_{s'}(s) V(s'); return pi_{s_next}(s)."""
        j, pv = self._next_waypoint(s, targets=False)
        return int(pv["a"][0, j])

    def value(self, s):
        """The planner's estimate V(s) of the external discounted return from s: one
        backup of the pre-planned values, evaluated as in pre-planning (Eq. 7 or Eq. 3)."""
        j, pv = self._next_waypoint(s, targets=self.targets)
        if self.targets:
            R = min(pv["R"][0, j], pv["R_target"][0, j])
            V = min(pv["V"][0, j], pv["V_target"][0, j])
            return float(R + V * self.v[j])
        return float(pv["R"][0, j] + pv["V"][0, j] * self.v[j])
