"""Tests of the goal-conditioned agent (gcplan.py): reach test, goal sampling, the TD update
of Algorithm 1 checked against hand-computed targets, and a short CartPole integration run."""
import itertools

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gcplan
import planner
from gcplan import (Agent, AgentConfig, dqn_episode, goal_episode, goal_scale, knn_density, reached,
                    sample_goal)
from replay import ReplayBuffer


# ---- reach test ------------------------------------------------------------------------------

def test_reached_boundary_cases():
    delta = np.array([1.0, 2.0, 4.0, 0.25])
    g = np.array([3.0, -1.0, 0.5, 10.0])
    on_boundary = g + np.array([0.5, -1.0, 2.0, -0.125])  # ratios +-0.5: sum of squares = 1
    assert reached(on_boundary, g, delta)
    assert reached(g, on_boundary, delta)
    assert reached(g, g, delta)
    just_out = on_boundary.copy()
    just_out[0] = np.nextafter(just_out[0], np.inf)
    assert not reached(just_out, g, delta)
    # a single component exactly one delta away is reached, a bit more is not
    for i in range(4):
        s = g.copy()
        s[i] += delta[i]
        assert reached(s, g, delta)
        s[i] += delta[i] * 1e-6
        assert not reached(s, g, delta)
    # the test scales each component by its own delta (not a plain l2 or l-inf ball)
    assert reached(g + np.array([0.75, 1.0, 0.0, 0.0]), g, delta)      # 0.5625 + 0.25
    assert not reached(g + np.array([0.75, 1.5, 0.0, 0.0]), g, delta)  # 0.5625 + 0.5625
    assert reached(g + np.array([0.0, 0.0, 0.0, 0.2]), g, delta)       # 0.64
    assert not reached(g + np.array([0.0, 0.0, 0.0, 0.3]), g, delta)   # 1.44
    assert reached(g + np.array([0.0, 0.0, 3.9, 0.0]), g, delta)       # 0.95


def test_reached_small_delta_component():
    delta = np.array([1.0, 0.25])
    g = np.zeros(2)
    assert not reached(np.array([0.0, 0.3]), g, delta)  # (0.3/0.25)^2 = 1.44
    assert reached(np.array([0.9, 0.0]), g, delta)


@settings(deadline=None, max_examples=60)
@given(shape=st.lists(st.integers(1, 4), min_size=0, max_size=2), dim=st.integers(1, 5),
       seed=st.integers(0, 2**32 - 1), broadcast_goal=st.booleans())
def test_reached_batched(shape, dim, seed, broadcast_goal):
    rng = np.random.default_rng(seed)
    delta = rng.uniform(0.1, 2.0, size=dim)
    s = rng.normal(size=(*shape, dim))
    g = rng.normal(size=dim) if broadcast_goal else rng.normal(size=(*shape, dim))
    s = s * 0.5 * delta / np.sqrt(dim) * rng.uniform(0, 4) + g  # a mix of inside and outside
    out = np.asarray(reached(s, g, delta))
    assert out.shape == tuple(shape)
    assert out.dtype == np.bool_
    gg = np.broadcast_to(g, s.shape)
    for idx in np.ndindex(*shape):
        value = sum(((s[idx][i] - gg[idx][i]) / delta[i]) ** 2 for i in range(dim))
        assert bool(out[idx]) == (value <= 1.0) or abs(value - 1.0) < 1e-12
    # symmetric in s and g
    np.testing.assert_array_equal(reached(gg, s, delta), out)


# ---- goal sampling -------------------------------------------------------------------------

def test_sample_goal_statistics():
    rng = np.random.default_rng(0)
    delta = np.array([0.01, 1.0, 30.0], np.float32)
    s = np.array([1.0, -2.0, 100.0], np.float32)
    n = 20000
    ratio = np.array([(sample_goal(s, delta, rng) - s) / delta for _ in range(n)], np.float64)
    # mean 0: std of d z is sqrt(E[d^2]) = sqrt(37)
    sd = np.sqrt((10 ** 3 - 1) / (3 * 9))
    assert np.all(np.abs(ratio.mean(0)) < 5 * sd / np.sqrt(n))
    np.testing.assert_allclose(ratio.std(0), sd, rtol=0.05)
    # same magnitude distribution in each component: E|d z| = E[d] sqrt(2/pi)
    np.testing.assert_allclose(np.abs(ratio).mean(0), 5.5 * np.sqrt(2 / np.pi), rtol=0.04)
    for q in (0.25, 0.5, 0.9):
        qs = np.quantile(np.abs(ratio), q, axis=0)
        np.testing.assert_allclose(qs, qs.mean(), rtol=0.06)


def test_sample_goal_shared_uniform_step_size():
    """With many components, |g - s| / delta / sqrt(n) ~ d: it is one d ~ Unif[d_range] per goal."""
    rng = np.random.default_rng(1)
    dim = 2000
    delta = rng.uniform(0.1, 3.0, size=dim).astype(np.float32)
    s = rng.normal(size=dim).astype(np.float32)
    for lo, hi in ((1.0, 10.0), (2.0, 3.0)):
        d_hat, zs = [], []
        for _ in range(400):
            g = sample_goal(s, delta, rng, (lo, hi))
            assert g.dtype == np.float32 and g.shape == s.shape
            r = (g.astype(np.float64) - s) / delta
            d_hat.append(np.linalg.norm(r) / np.sqrt(dim))
            zs.append(r / d_hat[-1])
        d_hat = np.array(d_hat)
        assert d_hat.min() > lo * 0.93 and d_hat.max() < hi * 1.07
        # uniform on [lo, hi]: mean and spread; independent per-component d would concentrate
        assert abs(d_hat.mean() - (lo + hi) / 2) < 0.1 * (hi - lo)
        assert abs(d_hat.std() - (hi - lo) / np.sqrt(12)) < 0.15 * (hi - lo) / np.sqrt(12)
        z = np.concatenate(zs)
        assert abs(np.mean(np.abs(z) < 1) - 0.6827) < 0.01  # standard normal z


# ---- Agent.update against hand-computed targets -----------------------------------------

B, STATE_DIM, N_ACTIONS = 8, 2, 3


def make_agent(clipped, seed, goal_conditioned=True, lr=1e-3, tau=0.1, gamma=0.9, **options):
    cfg = AgentConfig(hidden=(5,), gamma=gamma, lr=lr, tau=tau, batch_size=B, clipped=clipped,
                      **options)
    rng = np.random.default_rng(seed)
    agent = Agent(STATE_DIM, N_ACTIONS, cfg, rng, goal_conditioned=goal_conditioned)
    # Targets that differ from the online networks, so that min(Q, Q') and argmax over Q vs
    # Q' matter.
    for td in (agent.Q, agent.R) if goal_conditioned else (agent.Q,):
        td.target.flat += rng.normal(0, 0.4, size=td.target.flat.size).astype(np.float32)
    return agent


def q64(net, x):
    return net(x).astype(np.float64)


def make_batch(agent, seed):
    """Rows: 0 terminal; 1 r_g = 1 not terminal; 2 truncated (non-terminal) r_g = 0;
    3 terminal and r_g = 1; others ordinary. Even rows on-policy, odd rows off-policy."""
    rng = np.random.default_rng(seed + 1000)
    s = rng.normal(size=(B, STATE_DIM)).astype(np.float32)
    s2 = rng.normal(size=(B, STATE_DIM)).astype(np.float32)
    g = rng.normal(size=(B, STATE_DIM)).astype(np.float32)
    greedy = np.argmax(agent.Q.online(np.concatenate([s, g], 1)), axis=1)
    a = np.where(np.arange(B) % 2 == 0, greedy, (greedy + 1 + (np.arange(B) % 3 == 1)) % N_ACTIONS)
    terminated = np.array([1, 0, 0, 1, 0, 0, 0, 0], bool)
    r_g = np.array([0, 1, 0, 1, 0, 0, 1, 0], np.float32)
    r = rng.normal(size=B).astype(np.float32)
    return dict(s=s, a=a.astype(np.int64), r=r, r_g=r_g, s2=s2, g=g, terminated=terminated)


def hand_targets(agent, batch, clipped, done=None, goal_conditioned=True, mask_on_policy=True,
                 reward_scale=None, clipped_r=None, pi=None):
    """The TD targets and losses of Algorithm 1 / Eq. 4-6, computed from the networks'
    outputs before the update; the goal reward r_g counts gamma r_g (Sec. 3.2's V_g =
    E[gamma^T]) unless reward_scale says otherwise. Rows of an n-step batch (its "steps"
    m, `replay.n_step`) have gamma^m for gamma. clipped_r=False: y_R from R' alone at
    Eq. 6's a' (AgentConfig.unclipped_r); default: as `clipped`. pi = (pi_g(s), pi_g(s')):
    the actions of R's mask and of a' (Eq. 6; Eq. 5 too); default: argmax_a Q."""
    gamma = agent.cfg.gamma
    if "steps" in batch:
        gamma = gamma ** batch["steps"].astype(np.float64)
    g = batch["g"] if goal_conditioned else np.zeros_like(batch["s"])
    x = np.concatenate([batch["s"], g], 1)
    x2 = np.concatenate([batch["s2"], g], 1)
    rows, a = np.arange(B), batch["a"]
    if done is None:
        done = batch["terminated"] | (batch["r_g"] == 1) if goal_conditioned else batch["terminated"]
    cont = gamma * (1.0 - done.astype(np.float64))
    Qs, Qn, Qt = q64(agent.Q.online, x), q64(agent.Q.online, x2), q64(agent.Q.target, x2)
    if clipped:
        a1 = np.argmax(Qn, axis=1) if pi is None else pi[1]
        boot_q = np.minimum(Qn[rows, a1], Qt[rows, a1])
    else:
        a1 = np.argmax(Qt, axis=1) if pi is None else pi[1]
        boot_q = Qt[rows, a1]
    if reward_scale is None:
        reward_scale = gamma if goal_conditioned else 1.0
    reward = batch["r_g"] if goal_conditioned else batch["r"]
    y_q = reward_scale * reward.astype(np.float64) + cont * boot_q
    out = {"x": x, "y_q": y_q, "loss_q": np.mean((Qs[rows, a] - y_q) ** 2)}
    if goal_conditioned:
        Rs, Rn, Rt = q64(agent.R.online, x), q64(agent.R.online, x2), q64(agent.R.target, x2)
        clipped_r = clipped if clipped_r is None else clipped_r
        boot_r = np.minimum(Rn[rows, a1], Rt[rows, a1]) if clipped_r else Rt[rows, a1]
        y_r = batch["r"].astype(np.float64) + cont * boot_r
        mask = (a == (np.argmax(Qs, axis=1) if pi is None else pi[0])).astype(np.float64)
        if not mask_on_policy:
            mask = np.ones(B)
        out.update(y_r=y_r, mask=mask, loss_r=np.mean(mask * (Rs[rows, a] - y_r) ** 2))
    return out


def float64_clone(net32):
    """A float64 copy of a float32 network, for central differences."""
    from mlp import MLP
    net = MLP(net32.sizes, np.random.default_rng(0), dtype=np.float64)
    net.flat[...] = net32.flat
    return net


def central_difference(net, loss, h=1e-6):
    """The central-difference gradient of loss() w.r.t. the parameters of `net`."""
    grad = np.zeros_like(net.flat)
    for i in range(net.flat.size):
        old = net.flat[i]
        net.flat[i] = old + h
        up = loss()
        net.flat[i] = old - h
        grad[i] = (up - loss()) / (2 * h)
        net.flat[i] = old
    return grad


def fd_grad(net32, x, a, y, w):
    """Central-difference gradient (float64) of mean_i w_i (net(x_i)[a_i] - y_i)^2 w.r.t. the
    parameters of a float64 clone of net32 (targets y held fixed: a semi-gradient)."""
    net, rows = float64_clone(net32), np.arange(len(a))
    return central_difference(net, lambda: np.mean(w * (net(x)[rows, a] - y) ** 2))


@pytest.mark.parametrize("clipped", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_update_losses_match_hand_targets(clipped, seed):
    agent = make_agent(clipped, seed)
    batch = make_batch(agent, seed)
    exp = hand_targets(agent, batch, clipped)
    truncated_as_terminal = batch["terminated"] | (batch["r_g"] == 1)
    truncated_as_terminal[2] = True
    # The batch exercises every branch: each wrong variant gives a clearly different loss.
    wrong_q = [hand_targets(agent, batch, not clipped)["loss_q"],
               hand_targets(agent, batch, clipped, done=batch["terminated"])["loss_q"],
               hand_targets(agent, batch, clipped, done=np.ones(B, bool))["loss_q"],
               hand_targets(agent, batch, clipped, done=np.zeros(B, bool))["loss_q"],
               hand_targets(agent, batch, clipped, done=truncated_as_terminal)["loss_q"],
               hand_targets(agent, batch, clipped, reward_scale=1.0)["loss_q"]]  # E[gamma^(T-1)]
    wrong_r = [hand_targets(agent, batch, not clipped)["loss_r"],
               hand_targets(agent, batch, clipped, done=batch["terminated"])["loss_r"],
               hand_targets(agent, batch, clipped, mask_on_policy=False)["loss_r"],
               hand_targets(agent, batch, clipped, done=truncated_as_terminal)["loss_r"]]
    assert 0 < exp["mask"].sum() < B
    for w in wrong_q:  # 10x the tolerance of the comparison below
        assert abs(w - exp["loss_q"]) > 1e-4 * exp["loss_q"]
    for w in wrong_r:
        assert abs(w - exp["loss_r"]) > 1e-4 * exp["loss_r"]

    losses = agent.update(batch)
    assert set(losses) == {"loss_q", "loss_r"}
    np.testing.assert_allclose(losses["loss_q"], exp["loss_q"], rtol=1e-5)
    np.testing.assert_allclose(losses["loss_r"], exp["loss_r"], rtol=1e-5)


@pytest.mark.parametrize("clipped", [True, False])
def test_the_learned_goal_value_is_e_gamma_to_the_t(clipped):
    """Sec. 3.2: V_g(s) = E[sum_t gamma^(t+1) r_g(s_(t+1))] = E[gamma^T], the value that
    Lemma 1 composes. Agent.update on every transition of a 4-state chain (s' = clip(s +-
    1, 0, 3), g = 3, so T = 3, 2, 1, 1 from states 0-3), repeated to convergence, learns
    V_g(s) = gamma^T within 0.01; the target r_g + gamma (1 - d) Q' of Algorithm 1's loss
    as printed would learn gamma^(T-1), 0.07-0.1 higher at gamma = 0.9."""
    gamma = 0.9
    cfg = AgentConfig(hidden=(32,), gamma=gamma, lr=3e-3, tau=0.05, batch_size=8, clipped=clipped)
    V = chain_values(cfg, goals=[3.0])
    np.testing.assert_allclose(V, gamma ** np.array([3.0, 2.0, 1.0, 1.0]), atol=0.01)


def chain_values(cfg, goals, updates=3000):
    """A fresh Agent(cfg) updated `updates` times on every transition of the 4-state chain
    s' = clip(s +- 1, 0, 3) towards each goal of `goals`, one full batch (8 rows a goal);
    returns V_g(s) for s = 0..3 and each goal in turn."""
    agent = Agent(1, 2, cfg, np.random.default_rng(0))
    n = 8 * len(goals)
    s = np.tile(np.repeat(np.arange(4.0), 2), len(goals))[:, None].astype(np.float32)
    a = np.tile([0, 1], 4 * len(goals))
    s2 = np.clip(s + np.where(a == 0, -1, 1)[:, None], 0, 3).astype(np.float32)
    g = np.repeat(np.asarray(goals, np.float32), 8)[:, None]
    batch = dict(s=s, a=a, r=np.zeros(n, np.float32), r_g=(s2 == g)[:, 0].astype(np.float32),
                 s2=s2, g=g, terminated=np.zeros(n, bool))
    for _ in range(updates):
        agent.update(batch)
    return agent.policy_values(agent.inputs(s[::2], g[::2]))[1]


@settings(deadline=None, max_examples=60)
@given(seed=st.integers(0, 2**32 - 1), clipped=st.booleans(),
       terminated=st.lists(st.booleans(), min_size=B, max_size=B),
       r_g=st.lists(st.booleans(), min_size=B, max_size=B),
       actions=st.lists(st.integers(0, N_ACTIONS - 1), min_size=B, max_size=B))
def test_update_losses_random_batches(seed, clipped, terminated, r_g, actions):
    agent = make_agent(clipped, seed % 1000)
    batch = make_batch(agent, seed)
    batch.update(terminated=np.array(terminated), r_g=np.array(r_g, np.float32),
                 a=np.array(actions, np.int64))
    exp = hand_targets(agent, batch, clipped)
    losses = agent.update(batch)
    np.testing.assert_allclose(losses["loss_q"], exp["loss_q"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(losses["loss_r"], exp["loss_r"], rtol=1e-5, atol=1e-8)


@settings(deadline=None, max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), clipped=st.booleans(), goal_conditioned=st.booleans(),
       steps=st.lists(st.integers(1, 6), min_size=B, max_size=B))
def test_n_step_rows_discount_by_gamma_to_the_m(seed, clipped, goal_conditioned, steps):
    """A row carried m steps (`replay.n_step`: r its m steps' discounted return, s' the state
    after them) has y_Q = gamma^m r_g + gamma^m (1 - d) min(Q, Q')(s', a', g) and y_R = r +
    gamma^m (1 - d) min(R, R')(s', a', g); the DQN baseline y = r + gamma^m (1 - d) Q'. With
    every m = 1 the update is bit for bit the one-step update of a batch without steps."""
    agent = make_agent(clipped, seed % 1000, goal_conditioned=goal_conditioned)
    twin = make_agent(clipped, seed % 1000, goal_conditioned=goal_conditioned)
    batch = dict(make_batch(agent, seed), steps=np.array(steps, np.int64))
    exp = hand_targets(agent, batch, clipped, goal_conditioned=goal_conditioned)
    one_step = hand_targets(agent, {k: v for k, v in batch.items() if k != "steps"}, clipped,
                            goal_conditioned=goal_conditioned)
    losses = agent.update(batch)
    for name in losses:
        np.testing.assert_allclose(losses[name], exp[name], rtol=1e-5, atol=1e-8)
    if max(steps) == 1:
        assert twin.update({k: v for k, v in batch.items() if k != "steps"}) == losses
        np.testing.assert_array_equal(twin.params, agent.params)


@pytest.mark.parametrize("goal_conditioned", [True, False])
def test_gamma_in_place_of_gamma_to_the_m_is_another_loss(goal_conditioned):
    """The test above tells gamma^m from gamma: on rows carried 6 steps, the hand loss with
    gamma differs from the one with gamma^m far beyond the rtol 1e-5 it compares at (on a
    random draw the two may lie closer, where few rows carry m > 1 into a bootstrap)."""
    agent = make_agent(True, 3, goal_conditioned=goal_conditioned)
    batch = dict(make_batch(agent, 3), steps=np.full(B, 6, np.int64))
    batch["terminated"][:] = False
    exp = hand_targets(agent, batch, True, goal_conditioned=goal_conditioned)
    one_step = hand_targets(agent, {k: v for k, v in batch.items() if k != "steps"}, True,
                            goal_conditioned=goal_conditioned)
    assert abs(one_step["loss_q"] - exp["loss_q"]) > 1e-3 * exp["loss_q"]
    np.testing.assert_allclose(agent.update(batch)["loss_q"], exp["loss_q"], rtol=1e-5)


# ---- beyond the paper: the learner's two options (tests/test_learner.py) ---------------------

@settings(deadline=None, max_examples=30)
@given(seed=st.integers(0, 2**32 - 1), clipped=st.booleans(), shift=st.floats(-3, 3))
def test_clip_target_clips_y_q_to_the_range_of_v_g(seed, clipped, shift):
    """With clip_target, L_Q is the loss against y_Q clipped to [0, gamma]; L_R is untouched.
    The networks' last bias is shifted so that the bootstraps leave [0, gamma]."""
    agent = make_agent(clipped, seed % 1000, clip_target=True)
    for net in (agent.Q.online, agent.Q.target):
        net.params[-1][...] += np.float32(shift)
    batch = make_batch(agent, seed)
    exp = hand_targets(agent, batch, clipped)
    Qs = q64(agent.Q.online, exp["x"])[np.arange(B), batch["a"]]
    loss_q = np.mean((Qs - np.clip(exp["y_q"], 0, agent.cfg.gamma)) ** 2)
    losses = agent.update(batch)
    np.testing.assert_allclose(losses["loss_q"], loss_q, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(losses["loss_r"], exp["loss_r"], rtol=1e-5, atol=1e-8)


@settings(deadline=None, max_examples=30)
@given(seed=st.integers(0, 2**32 - 1), clipped=st.booleans(),
       k=st.lists(st.integers(0, 30), min_size=B, max_size=B))
def test_hindsight_bound_raises_y_q_to_gamma_k_where_the_trajectory_reached_g(seed, clipped, k):
    """With hindsight_bound, L_Q is the loss against max(y_Q, gamma^k) on the rows whose
    stored trajectory reached g k >= 1 steps on, y_Q itself where k = 0; L_R is untouched.
    Without the option reach_steps changes nothing."""
    batch = make_batch(make_agent(clipped, seed % 1000), seed)
    batch["reach_steps"] = np.array(k, np.int64)
    exp = hand_targets(make_agent(clipped, seed % 1000), batch, clipped)
    gamma = make_agent(clipped, 0).cfg.gamma
    bound = np.where(batch["reach_steps"] > 0, gamma ** batch["reach_steps"].astype(np.float64), 0.0)
    for option, y_q in ((True, np.maximum(exp["y_q"], bound)), (False, exp["y_q"])):
        agent = make_agent(clipped, seed % 1000, hindsight_bound=option)
        Qs = q64(agent.Q.online, exp["x"])[np.arange(B), batch["a"]]
        losses = agent.update({key: value.copy() for key, value in batch.items()})
        np.testing.assert_allclose(losses["loss_q"], np.mean((Qs - y_q) ** 2), rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(losses["loss_r"], exp["loss_r"], rtol=1e-5, atol=1e-8)


@settings(deadline=None, max_examples=30)
@given(seed=st.integers(0, 2**32 - 1), rows=st.lists(st.booleans(), min_size=B, max_size=B))
def test_unclipped_terminal_goals_take_eq5_on_their_rows_and_eq6_elsewhere(seed, rows):
    """With unclipped_terminal_goals, the rows of batch["terminal_goal"] get Eq. 5's targets
    (a' = argmax Q', y = ... Q'(s', a')) for Q and R, every other row Eq. 6's; the losses
    are the means over the rows so mixed. Without the option the mask changes nothing."""
    mask = np.array(rows)
    batch = make_batch(make_agent(True, seed % 1000), seed)
    batch["terminal_goal"] = mask
    eq6 = hand_targets(make_agent(True, seed % 1000), batch, True)
    eq5 = hand_targets(make_agent(True, seed % 1000), batch, False)
    agent = make_agent(True, seed % 1000, terminal_goals=0.5, unclipped_terminal_goals=True)
    rows_, a = np.arange(B), batch["a"]
    Qs = q64(agent.Q.online, eq6["x"])[rows_, a]
    Rs = q64(agent.R.online, eq6["x"])[rows_, a]
    y_q, y_r = np.where(mask, eq5["y_q"], eq6["y_q"]), np.where(mask, eq5["y_r"], eq6["y_r"])
    losses = agent.update(batch)
    np.testing.assert_allclose(losses["loss_q"], np.mean((Qs - y_q) ** 2), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(losses["loss_r"], np.mean(eq6["mask"] * (Rs - y_r) ** 2),
                               rtol=1e-5, atol=1e-8)
    plain = make_agent(True, seed % 1000).update(batch)
    np.testing.assert_allclose(plain["loss_q"], eq6["loss_q"], rtol=1e-5, atol=1e-8)
    with pytest.raises(ValueError, match="unclipped_terminal_goals needs terminal_goals"):
        AgentConfig(unclipped_terminal_goals=True)


@settings(deadline=None, max_examples=30)
@given(seed=st.integers(0, 2**32 - 1))
def test_unclipped_r_reads_r_target_alone_and_leaves_q_as_eq6(seed):
    """With unclipped_r, y_R = r + gamma (1 - d) R'(s', a', g) at Eq. 6's a' = argmax_b
    Q(s', b, g), and y_Q stays Eq. 6's."""
    batch = make_batch(make_agent(True, seed % 1000), seed)
    eq6 = hand_targets(make_agent(True, seed % 1000), batch, True)
    eq5 = hand_targets(make_agent(True, seed % 1000), batch, False)
    want = hand_targets(make_agent(True, seed % 1000), batch, True, clipped_r=False)
    np.testing.assert_array_equal(want["y_q"], eq6["y_q"])
    losses = make_agent(True, seed % 1000, unclipped_r=True).update(batch)
    np.testing.assert_allclose(losses["loss_q"], eq6["loss_q"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(losses["loss_r"], want["loss_r"], rtol=1e-5, atol=1e-8)
    with pytest.raises(ValueError, match="unclipped_r needs clipped"):
        AgentConfig(clipped=False, unclipped_r=True)


def test_unclipped_r_is_neither_eq6_nor_eq5():
    """The premise of the test above: on its batches y_R from R' alone at Eq. 6's a' gives
    another loss than Eq. 6's min and than Eq. 5's a' (seed 3; on some draws the min
    picks R' on every on-policy row, or Q' picks Eq. 6's a')."""
    batch = make_batch(make_agent(True, 3), 3)
    want = hand_targets(make_agent(True, 3), batch, True, clipped_r=False)["loss_r"]
    for clipped in (True, False):
        other = hand_targets(make_agent(True, 3), batch, clipped)["loss_r"]
        assert abs(other - want) > 1e-3 * want


def test_act_on_target_reads_pi_g_and_v_g_from_the_target_networks():
    """With act_on_target, pi_g(s) = argmax_a Q'(s, a, g) and V_g(s) = Q'(s, pi_g(s), g) in
    act, q_values and policy_values (and so in goal episodes, gc_evaluate and the planner);
    without, the online Q. The targets differ from Q here, so the two are told apart."""
    x = np.random.default_rng(5).normal(size=(64, 2 * STATE_DIM)).astype(np.float32)
    for option in (False, True):
        agent = make_agent(True, 3, act_on_target=option)
        Q = (agent.Q.target if option else agent.Q.online)(x)
        a, V = agent.policy_values(x)
        np.testing.assert_array_equal(a, np.argmax(Q, axis=1))
        np.testing.assert_array_equal(V, Q[np.arange(len(x)), a])
        np.testing.assert_array_equal(agent.q_values(x[:, :STATE_DIM], x[:, STATE_DIM:]), Q)
        assert [agent.act(s[:STATE_DIM], s[STATE_DIM:]) for s in x] == list(np.argmax(Q, axis=1))
    other = np.argmax(agent.Q.online(x), axis=1)
    assert (other != a).any()


@settings(deadline=None, max_examples=25)
@given(seed=st.integers(0, 2**31 - 1), clipped=st.booleans())
def test_relative_goals_feed_the_displacement_g_minus_s_everywhere(seed, clipped):
    """With relative_goals the UVFA reads (s, g - s). Its first layer is linear, x W_1 =
    s (W_s - W_g) + g W_g for x = (s, g - s), so an agent on (s, g) whose first-layer rows
    are (W_s - W_g, W_g) computes the same function: their Q values, TD losses (on the
    s and s' rows alike) and pre-plans agree within float32 rounding, and a mistake at
    any one place that builds the input breaks the agreement."""
    relative = make_agent(clipped, seed % 1000, relative_goals=True)
    absolute = make_agent(clipped, seed % 1000)
    for rel, ab in zip([n for td in relative.Qs + relative.Rs for n in (td.online, td.target)],
                       [n for td in absolute.Qs + absolute.Rs for n in (td.online, td.target)]):
        W = rel.params[0]
        ab.params[0][:STATE_DIM] = W[:STATE_DIM] - W[STATE_DIM:]
        ab.params[0][STATE_DIM:] = W[STATE_DIM:]
    batch = make_batch(relative, seed)
    s, g = batch["s"], batch["g"]
    np.testing.assert_allclose(relative.q_values(s, g), absolute.q_values(s, g), rtol=1e-4, atol=1e-5)
    plain = make_agent(clipped, seed % 1000)  # the untransformed weights read (s, g): another function
    assert np.abs(plain.q_values(s, g) - relative.q_values(s, g)).max() > 1e-3
    np.testing.assert_allclose(planner.pair_values(relative, s[:6], g[:5])["V"],
                               planner.pair_values(absolute, s[:6], g[:5])["V"], rtol=1e-4, atol=1e-5)
    lr, la = relative.update(batch), absolute.update(batch)
    for name in ("loss_q", "loss_r"):
        np.testing.assert_allclose(lr[name], la[name], rtol=1e-4, atol=1e-7)


# ---- beyond the paper: an ensemble of critics (SoRB) ------------------------------------------

def make_ensemble(clipped, seed, critics=2):
    """A goal-conditioned agent of `critics` members whose networks and targets all differ."""
    cfg = AgentConfig(hidden=(5,), gamma=0.9, tau=0.1, batch_size=B, clipped=clipped, critics=critics)
    rng = np.random.default_rng(seed)
    agent = Agent(STATE_DIM, N_ACTIONS, cfg, rng)
    for td in agent.Qs + agent.Rs:
        td.target.flat += rng.normal(0, 0.4, size=td.target.flat.size).astype(np.float32)
    return agent


def ensemble_hand_losses(agent, batch, clipped, shared=True):
    """The members' mean TD losses: pi_g greedy on the members' mean Q, so a' = argmax of
    the mean Q(s', ., g) (of the mean Q' unclipped), the R mask from the mean Q(s, ., g),
    every member's target from itself and its own target network (Eq. 6/5, Eq. 4).
    `shared=False`: each member its own a' and mask instead (a wrong reading)."""
    gamma, rows, a = agent.cfg.gamma, np.arange(B), batch["a"]
    x = np.concatenate([batch["s"], batch["g"]], 1)
    x2 = np.concatenate([batch["s2"], batch["g"]], 1)
    cont = gamma * (1.0 - (batch["terminated"] | (batch["r_g"] == 1)).astype(np.float64))
    Qs = [(q64(m.online, x), q64(m.online, x2), q64(m.target, x2)) for m in agent.Qs]
    a1 = np.argmax(np.mean([n if clipped else t for _, n, t in Qs], axis=0), axis=1)
    greedy = np.argmax(np.mean([q for q, _, _ in Qs], axis=0), axis=1)
    losses = {"loss_q": [], "loss_r": []}
    for (q, n, t), R in zip(Qs, agent.Rs):
        if not shared:
            a1, greedy = np.argmax(n if clipped else t, axis=1), np.argmax(q, axis=1)
        boot = np.minimum if clipped else (lambda online, target: target)
        y_q = gamma * batch["r_g"] + cont * boot(n[rows, a1], t[rows, a1])
        losses["loss_q"].append(np.mean((q[rows, a] - y_q) ** 2))
        r, rn, rt = q64(R.online, x), q64(R.online, x2), q64(R.target, x2)
        y_r = batch["r"] + cont * boot(rn[rows, a1], rt[rows, a1])
        losses["loss_r"].append(np.mean((a == greedy) * (r[rows, a] - y_r) ** 2))
    return {k: float(np.mean(v)) for k, v in losses.items()}


@settings(deadline=None, max_examples=30)
@given(seed=st.integers(0, 2**32 - 1), clipped=st.booleans(), critics=st.integers(2, 3),
       actions=st.lists(st.integers(0, N_ACTIONS - 1), min_size=B, max_size=B))
def test_an_ensemble_learns_the_value_of_one_policy(seed, clipped, critics, actions):
    agent = make_ensemble(clipped, seed % 1000, critics)
    batch = dict(make_batch(agent, seed), a=np.array(actions, np.int64))
    expected = ensemble_hand_losses(agent, batch, clipped)
    losses = agent.update(batch)
    for key in ("loss_q", "loss_r"):
        np.testing.assert_allclose(losses[key], expected[key], rtol=1e-5, atol=1e-8)


def test_ensemble_hand_losses_tell_a_shared_policy_from_each_members_own():
    """The batch of the test above distinguishes the shared a' and mask from each
    member's own, so that test checks which one the update uses."""
    differ = 0
    for seed in range(20):
        agent = make_ensemble(True, seed)
        batch = make_batch(agent, seed)
        shared, own = (ensemble_hand_losses(agent, batch, True, s) for s in (True, False))
        differ += any(abs(shared[k] - own[k]) > 1e-4 * shared[k] for k in shared)
    assert differ >= 10


@pytest.mark.parametrize("clipped", [True, False])
def test_an_ensemble_of_identical_members_is_the_single_agent(clipped):
    """Members that start equal stay equal and do exactly what one agent does: every
    update, every network and every value, bit for bit."""
    single = make_agent(clipped, 4)
    ensemble = make_ensemble(clipped, 9, critics=3)
    for members, td in ((ensemble.Qs, single.Q), (ensemble.Rs, single.R)):
        for member in members:
            member.online.flat[...] = td.online.flat
            member.target.flat[...] = td.target.flat
    for step in range(5):
        batch = make_batch(single, step)
        assert ensemble.update(batch) == single.update(batch)
    for members, td in ((ensemble.Qs, single.Q), (ensemble.Rs, single.R)):
        for member in members:
            np.testing.assert_array_equal(member.online.flat, td.online.flat)
            np.testing.assert_array_equal(member.target.flat, td.target.flat)
    x = np.random.default_rng(0).normal(size=(50, 2 * STATE_DIM)).astype(np.float32)
    for got, want in zip(ensemble.policy_values(x), single.policy_values(x)):
        np.testing.assert_array_equal(got, want)


def test_policy_values_of_an_ensemble():
    """pi_g greedy on the members' mean Q; V_g(s) the members' lowest Q at that action."""
    agent = make_ensemble(True, 3, critics=3)
    x = np.random.default_rng(1).normal(size=(200, 2 * STATE_DIM)).astype(np.float32)
    qs = np.array([q64(m.online, x) for m in agent.Qs])
    a, V = agent.policy_values(x)
    np.testing.assert_array_equal(a, np.argmax(qs.mean(axis=0), axis=1))
    np.testing.assert_allclose(V, qs[:, np.arange(200), a].min(axis=0), rtol=1e-6)
    assert np.any(a != np.argmax(qs[0], axis=1))  # the mean's action is not member 0's
    np.testing.assert_array_equal(a, [agent.act(xi[:2], xi[2:]) for xi in x])


def adam_step_expected(grad, lr, v0, b1=0.9, b2=0.999, eps=1e-8):
    """The parameter change of Adam's first step from m = 0, v = v0."""
    m = (1 - b1) * grad
    v = b2 * v0 + (1 - b2) * grad ** 2
    return -lr * (m / (1 - b1)) / (np.sqrt(v / (1 - b2)) + eps)


@pytest.mark.parametrize("clipped", [True, False])
def test_update_gradient_step_and_polyak(clipped):
    """The parameter change equals Adam's step on the central-difference gradient of the
    hand-computed losses (Adam's second moment preset to 1 so the step is ~linear in the
    gradient and its size is checked, not just its sign); then targets move by Polyak."""
    lr, tau = 0.05, 0.1
    agent = make_agent(clipped, 7, lr=lr, tau=tau)
    batch = make_batch(agent, 7)
    exp = hand_targets(agent, batch, clipped)
    g_q = fd_grad(agent.Q.online, exp["x"], batch["a"], exp["y_q"], np.ones(B))
    g_r = fd_grad(agent.R.online, exp["x"], batch["a"], exp["y_r"], exp["mask"])
    before = {k: (td.online.flat.astype(np.float64), td.target.flat.astype(np.float64))
              for k, td in (("Q", agent.Q), ("R", agent.R))}
    for v in agent.opt.v:
        v[...] = 1.0

    agent.update(batch)

    for key, td, grad in (("Q", agent.Q, g_q), ("R", agent.R, g_r)):
        online0, target0 = before[key]
        step = adam_step_expected(grad, lr, 1.0)
        assert np.abs(step).max() > 1e-4  # the check below is not vacuous
        moved = td.online.flat.astype(np.float64) - online0
        np.testing.assert_allclose(moved, step, rtol=2e-3, atol=3e-7, err_msg=key)
        # target <- tau * online(after the step) + (1 - tau) * target
        expected_target = tau * td.online.flat.astype(np.float64) + (1 - tau) * target0
        np.testing.assert_allclose(td.target.flat, expected_target, rtol=1e-6, atol=1e-7,
                                   err_msg=key)
        assert np.abs(td.target.flat - target0).max() > 1e-3
    # the R gradient ignores off-policy rows entirely: an R step with the unmasked loss differs
    g_r_all = fd_grad(agent.R.online, exp["x"], batch["a"], exp["y_r"], np.ones(B))
    assert np.abs(g_r_all - g_r).max() > 1e-3


def test_update_first_adam_step_sign():
    """With the optimiser's real initial state the first step is -lr g / (|g| + eps)."""
    lr = 1e-3
    agent = make_agent(True, 3, lr=lr)
    batch = make_batch(agent, 3)
    exp = hand_targets(agent, batch, True)
    g_q = fd_grad(agent.Q.online, exp["x"], batch["a"], exp["y_q"], np.ones(B))
    g_r = fd_grad(agent.R.online, exp["x"], batch["a"], exp["y_r"], exp["mask"])
    q0, r0 = agent.Q.online.flat.astype(np.float64), agent.R.online.flat.astype(np.float64)
    agent.update(batch)
    for grad, net, p0 in ((g_q, agent.Q.online, q0), (g_r, agent.R.online, r0)):
        moved = net.flat.astype(np.float64) - p0
        big = np.abs(grad) > 1e-4
        assert big.sum() > 10
        np.testing.assert_allclose(moved[big], -lr * np.sign(grad[big]), rtol=2e-3)
        assert np.all(np.abs(moved[~big]) <= lr * 1.001)
        assert np.all(moved[grad == 0] == 0)  # parameters the loss does not depend on


def test_dqn_baseline_update():
    """goal_conditioned=False: no R, goal replaced by zeros, reward = r, done = terminated only
    (r_g in the batch is ignored), through the same update."""
    agent = make_agent(True, 5, goal_conditioned=False)
    twin = make_agent(True, 5, goal_conditioned=False)
    assert agent.R is None
    np.testing.assert_array_equal(agent.Q.online.flat, twin.Q.online.flat)
    batch = make_batch(agent, 5)
    exp = hand_targets(agent, batch, True, goal_conditioned=False)
    # Sanity: using the goal-conditioned reward / done / goal would give a different loss.
    gc_like = dict(batch, r=batch["r_g"])
    assert abs(hand_targets(agent, gc_like, True, goal_conditioned=False)["loss_q"]
               - exp["loss_q"]) > 1e-3 * exp["loss_q"]
    assert abs(hand_targets(agent, batch, True, goal_conditioned=False,
                            done=batch["terminated"] | (batch["r_g"] == 1))["loss_q"]
               - exp["loss_q"]) > 1e-3 * exp["loss_q"]
    target0 = agent.Q.target.flat.astype(np.float64)
    losses = agent.update(batch)
    assert set(losses) == {"loss_q"}
    np.testing.assert_allclose(losses["loss_q"], exp["loss_q"], rtol=1e-5)
    np.testing.assert_allclose(agent.Q.target.flat,
                               0.1 * agent.Q.online.flat.astype(np.float64) + 0.9 * target0,
                               rtol=1e-6, atol=1e-7)
    # the batch's goal and r_g do not matter at all
    other = dict(batch, g=batch["g"] + 5.0, r_g=1.0 - batch["r_g"])
    twin_losses = twin.update(other)
    assert twin_losses == losses
    np.testing.assert_array_equal(twin.Q.online.flat, agent.Q.online.flat)
    np.testing.assert_array_equal(twin.Q.target.flat, agent.Q.target.flat)


def test_act_greedy_and_epsilon():
    agent = make_agent(True, 0)
    rng = np.random.default_rng(0)
    s, g = np.array([0.3, -0.2], np.float32), np.array([1.0, 0.5], np.float32)
    q = agent.Q.online(np.concatenate([s, g])[None])[0]
    np.testing.assert_array_equal(agent.q_values(s, g)[0], q)
    assert agent.act(s, g) == int(np.argmax(q))
    acts = [agent.act(s, g, rng, epsilon=1.0) for _ in range(600)]
    counts = np.bincount(acts, minlength=N_ACTIONS)
    assert np.all(counts > 140)


# ---- integration on CartPole -------------------------------------------------------------

def test_goal_scale_cartpole():
    env = gym.make("CartPole-v1")
    delta = goal_scale(env, np.random.default_rng(0), steps=1500)
    assert delta.dtype == np.float32 and delta.shape == env.observation_space.shape
    assert np.all(delta > 0)
    # an independent estimate of the mean |s_{t+1} - s_t| under random actions agrees
    rng = np.random.default_rng(123)
    s, _ = env.reset(seed=99)
    total, n = np.zeros(4), 0
    for _ in range(1500):
        s2, _, term, trunc, _ = env.step(int(rng.integers(2)))
        total += np.abs(s2 - s)
        n += 1
        s = env.reset()[0] if term or trunc else s2
    np.testing.assert_allclose(delta, total / n, rtol=0.25)


def test_goal_scale_rejects_constant_component():
    env = gym.wrappers.TransformObservation(
        gym.make("CartPole-v1"), lambda o: np.append(o, np.float32(1.0)),
        gym.spaces.Box(-np.inf, np.inf, (5,), np.float32))
    with pytest.raises(ValueError):
        goal_scale(env, np.random.default_rng(0), steps=50)


def check_chain(buf, lo, hi):
    np.testing.assert_array_equal(buf.s[lo + 1:hi], buf.s2[lo:hi - 1])


def cartpole_failed(env, s2):
    """CartPole's own termination condition on the next states (independent of the flag)."""
    u = env.unwrapped
    return (np.abs(s2[:, 0]) > u.x_threshold) | (np.abs(s2[:, 2]) > u.theta_threshold_radians)


def test_goal_episode_cartpole():
    limit = 12  # a short time limit, so some episodes end by truncation
    env = gym.make("CartPole-v1", max_episode_steps=limit)
    rng = np.random.default_rng(0)
    cfg = AgentConfig(hidden=(16,), batch_size=8, her_window=4, epsilon=0.3)
    agent = Agent(4, 2, cfg, rng)
    delta = goal_scale(env, rng, steps=300)
    buf = ReplayBuffer(5000, 4)
    n_before = 0
    params0 = agent.Q.online.flat.copy()
    ends = set()
    for _ in range(10):
        steps, hit, _ = goal_episode(env, agent, buf, delta, rng)
        assert 1 <= steps <= limit
        assert len(buf) == n_before + steps
        lo, hi = n_before, n_before + steps
        check_chain(buf, lo, hi)  # one episode: s_{t+1} of a row is s of the next
        g = buf.g[lo:hi]
        np.testing.assert_array_equal(buf.r_g[lo:hi], reached(buf.s2[lo:hi], g, delta))
        # goals: one common episode goal, or a state t' in [t+1, t+K] of this episode
        states = np.concatenate([buf.s[lo:hi], buf.s2[hi - 1:hi]])
        from_episode = np.array([any(np.array_equal(g[t], states[u])
                                     for u in range(t + 1, min(t + cfg.her_window, steps) + 1))
                                 for t in range(steps)])
        others = g[~from_episode]
        if len(others):
            assert np.all(others == others[0])
            assert not np.any(np.all(states == others[0], axis=1))
            # the goal-reached flag agrees with the last state and the real goal
            assert hit == bool(reached(states[-1], others[0], delta))
        # terminated is the environment's own termination only (truncation stays False)
        failed = cartpole_failed(env, buf.s2[lo:hi])
        np.testing.assert_array_equal(buf.terminated[lo:hi], failed)
        assert not failed[:-1].any()
        if hit:
            ends.add("hit")
        elif failed[-1]:
            ends.add("terminated")
        else:
            assert steps == limit
            ends.add("truncated")
        n_before = hi
    assert {"terminated", "truncated"} <= ends, ends
    # the buffer exceeded batch_size during collection, so updates happened
    assert not np.array_equal(agent.Q.online.flat, params0)


def test_goal_episode_max_steps_and_no_learning():
    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(4)
    cfg = AgentConfig(hidden=(8,), batch_size=4)
    agent = Agent(4, 2, cfg, rng)
    delta = np.full(4, 1e-4, np.float32)  # goals (almost) never reached
    buf = ReplayBuffer(100, 4)
    params0 = agent.Q.online.flat.copy(), agent.R.online.flat.copy()
    for k in range(3):
        n = len(buf)
        steps, hit, _ = goal_episode(env, agent, buf, delta, rng, max_steps=5, learn=False)
        assert steps == 5 and not hit  # CartPole cannot fail within 5 steps from reset
        assert len(buf) == n + 5
        assert not buf.terminated[n:n + 5].any()  # cut short by max_steps: not terminal
    np.testing.assert_array_equal(agent.Q.online.flat, params0[0])
    np.testing.assert_array_equal(agent.R.online.flat, params0[1])


def test_dqn_episode_cartpole():
    limit = 15
    env = gym.make("CartPole-v1", max_episode_steps=limit)
    rng = np.random.default_rng(1)
    cfg = AgentConfig(hidden=(16,), batch_size=8, epsilon=0.5)
    agent = Agent(4, 2, cfg, rng, goal_conditioned=False)
    buf = ReplayBuffer(5000, 4)
    params0 = agent.Q.online.flat.copy()
    total, ends = 0, set()
    for _ in range(8):
        steps, ret = dqn_episode(env, agent, buf, rng)
        lo, hi = total, total + steps
        total = hi
        assert len(buf) == total
        assert 1 <= steps <= limit
        np.testing.assert_allclose(ret, buf.r[lo:hi].sum())
        assert ret == steps  # CartPole gives +1 per step
        check_chain(buf, lo, hi)
        assert np.all(buf.g[lo:hi] == 0) and np.all(buf.r_g[lo:hi] == 0)
        failed = cartpole_failed(env, buf.s2[lo:hi])
        np.testing.assert_array_equal(buf.terminated[lo:hi], failed)
        assert failed[-1] or steps == limit
        ends.add("terminated" if failed[-1] else "truncated")
    assert ends == {"terminated", "truncated"}, ends
    assert not np.array_equal(agent.Q.online.flat, params0)
    # max_steps cuts an episode short without marking it terminal
    steps, _ = dqn_episode(env, agent, buf, rng, max_steps=3)
    assert steps == 3 and len(buf) == total + 3 and not buf.terminated[total:total + 3].any()


class LineWorld:
    """A 1-D walk from s = 0: action 1 steps +1, action 0 steps -1; s = -5 is terminal,
    and the episode is truncated after 8 steps."""

    def reset(self, seed=None):
        self.s, self.t = 0.0, 0
        return np.array([self.s], np.float32), {}

    def step(self, a):
        self.s += 1.0 if a == 1 else -1.0
        self.t += 1
        return np.array([self.s], np.float32), 0.0, self.s == -5, self.t == 8, {}


class TowardsGoal:
    """pi_g walks towards g, V_g(s) = |g|. Records the goals."""
    cfg = AgentConfig()

    def __init__(self):
        self.goals = []

    def inputs(self, s, g):
        return np.concatenate([s, g], axis=-1)

    def policy_values(self, x):
        g = x[0, 1]
        self.goals.append(float(g))
        return np.array([int(g > x[0, 0])]), np.array([abs(g)])

    def act(self, s, g):
        return int(g[0] > s[0])


def test_gc_evaluate_is_the_mean_discounted_time_to_the_goal():
    """By hand, with delta = 1: walking towards g from 0, g is reached after
    T = max(1, ceil(|g| - 1)) steps, counted as gamma^T if T <= 8 (the time limit) for
    g > 0 and T <= 5 (the terminal state, itself still a hit) for g < 0, else 0."""
    agent, gamma = TowardsGoal(), AgentConfig().gamma
    true, estimate = gcplan.gc_evaluate(LineWorld(), agent, np.ones(1, np.float32),
                                        np.random.default_rng(2), episodes=200)
    g = np.array(agent.goals, np.float32)
    T = np.maximum(1, np.ceil(np.abs(g) - 1))
    hit = T <= np.where(g > 0, 8, 5)
    assert len(g) == 200 and 0.2 < hit.mean() < 0.8  # both kinds of episode occur
    assert np.any(hit & (g < 0) & (T == 5))  # a goal reached on the terminal step
    assert true == pytest.approx(np.mean(np.where(hit, gamma ** T, 0.0)), rel=1e-12)
    assert estimate == pytest.approx(np.mean(np.abs(g)), rel=1e-6)


# ---- beyond the paper: frontier goals and goal chaining (Sec. 5) -----------------------------

@settings(deadline=None, max_examples=30)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 300), d=st.integers(1, 4))
def test_frontier_goal_is_always_a_visited_state(seed, n, d):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(400, d)
    s = rng.standard_normal((n, d)).astype(np.float32)
    buf.add(s, np.zeros(n, int), np.zeros(n), np.zeros(n), s + 1, s, np.zeros(n, bool))
    g = gcplan.frontier_goal(buf, np.ones(d, np.float32), rng)
    assert np.any(np.all(buf.s[:n] == g, axis=1))


def test_frontier_goal_picks_the_rarely_visited_state():
    """A dense cluster of 200 states and one far-away state: with every state a
    candidate, the far one has the lowest density and is the goal."""
    rng = np.random.default_rng(1)
    s = np.concatenate([rng.normal(0, 0.1, (200, 2)), [[5.0, 5.0]]]).astype(np.float32)
    buf = ReplayBuffer(300, 2)
    buf.add(s, np.zeros(201, int), np.zeros(201), np.zeros(201), s, s, np.zeros(201, bool))
    np.testing.assert_array_equal(gcplan.frontier_goal(buf, np.ones(2, np.float32), rng), s[-1])


def test_choose_goal_strategies():
    """local: the paper's g = s + d delta z (never a stored state); frontier: always a
    stored state; mixed: both, in proportion frontier_p."""
    rng = np.random.default_rng(2)
    s = rng.standard_normal((50, 3)).astype(np.float32)
    buf = ReplayBuffer(100, 3)
    buf.add(s, np.zeros(50, int), np.zeros(50), np.zeros(50), s, s, np.zeros(50, bool))
    delta = np.ones(3, np.float32)
    stored = lambda g: bool(np.any(np.all(s == g, axis=1)))
    for goals, share in (("local", 0.0), ("frontier", 1.0), ("mixed", 0.3)):
        cfg = AgentConfig(goals=goals, frontier_p=0.3)
        hits = [stored(gcplan.choose_goal(s[0], buf, delta, rng, cfg)) for _ in range(400)]
        assert abs(np.mean(hits) - share) < 0.07, (goals, np.mean(hits))
    # an empty buffer has no frontier yet: the local goal stands in
    cfg = AgentConfig(goals="frontier")
    g = gcplan.choose_goal(s[0], ReplayBuffer(10, 3), delta, rng, cfg)
    assert g.shape == (3,) and not stored(g)


@pytest.mark.parametrize("chain", [False, True])
def test_goal_chaining_continues_only_from_reached_goals(chain):
    """With chain, an episode that reached its goal hands its last state on and the
    next goal episode starts there (no reset); an episode that ended by termination or
    the time limit hands nothing on. Without chain every episode resets."""
    limit = 30
    env = gym.make("CartPole-v1", max_episode_steps=limit)
    rng = np.random.default_rng(3)
    agent = Agent(4, 2, AgentConfig(hidden=(8,), batch_size=4, chain=chain), rng)
    delta = np.array([0.3, 0.3, 0.05, 0.3], np.float32)  # many goals reached, not all
    buf = ReplayBuffer(5000, 4)
    start, elapsed, ends = None, 0, []
    for _ in range(150):
        n0 = len(buf)
        steps, hit, nxt = goal_episode(env, agent, buf, delta, rng, learn=False, start=start)
        if start is not None:  # it continued from where the previous one ended
            np.testing.assert_array_equal(buf.s[n0], start)
        elapsed = (elapsed if start is not None else 0) + steps  # steps since the reset
        last = n0 + steps - 1
        terminated, truncated = bool(buf.terminated[last]), elapsed >= limit
        if chain and hit and not terminated and not truncated:
            np.testing.assert_array_equal(nxt, buf.s2[last])
        else:
            assert nxt is None
        ends.append((terminated or truncated, nxt is not None))
        start = nxt
    if chain:  # both kinds of ending happened
        assert any(e[1] for e in ends) and any(e[0] for e in ends)


def test_update_refuses_a_diverged_loss_and_leaves_the_networks_alone():
    """A NaN state makes the loss NaN: the update raises instead of writing NaN into
    every weight and into Adam's moments for good."""
    agent = make_agent(True, 5)
    batch = make_batch(agent, 5)
    batch["s"][3, 0] = np.nan
    params, targets = agent.params.copy(), agent.target_params.copy()
    with pytest.raises(FloatingPointError, match="diverged"):
        agent.update(batch)
    np.testing.assert_array_equal(agent.params, params)
    np.testing.assert_array_equal(agent.target_params, targets)
    assert np.all(agent.opt.m[0] == 0) and agent.opt.t == 0


@pytest.mark.parametrize("field, value", [
    ("goals", "fronteir"), ("gamma", 1.0), ("gamma", 0.0), ("her_window", 0),
    ("random_goals", 1.5), ("terminal_goals", -0.5), ("epsilon", -0.1), ("batch_size", 0),
    ("lr", 0.0), ("critics", 0),
    ("critics", 2.0), ("n_step", 0), ("n_step", 2.0)])
def test_config_refuses_values_that_would_silently_mean_something_else(field, value):
    with pytest.raises(ValueError, match=field.split("_")[0]):
        AgentConfig(**{field: value})


@pytest.mark.parametrize("field, value", [("max_segment", 0), ("max_segment", 2.5),
                                          ("solver", "exact"), ("k_nearest", 5),
                                          ("near_fallback", True), ("dead_ends", True),
                                          ("min_segment", 3), ("min_segment", 1)])
def test_plan_config_refuses_values_that_would_silently_mean_something_else(field, value):
    from planner import PlanConfig
    with pytest.raises(ValueError, match=field):
        PlanConfig(**{field: value})


def test_distance_calibration_of_a_perfect_and_a_constant_distance():
    """On a chain trajectory s_t = t: a Q that predicts V = gamma^k for states k apart has
    rank correlation 1 and no false-short pair; one that predicts V = gamma everywhere
    calls every far pair short."""
    gamma = 0.99
    agent = Agent(1, 2, AgentConfig(hidden=(4,), gamma=gamma), np.random.default_rng(0))
    buf = ReplayBuffer(400, 1)
    s = np.arange(401, dtype=np.float32)[:, None]
    buf.add(s[:-1], np.zeros(400, int), np.ones(400), np.zeros(400), s[1:], s[1:], np.zeros(400, bool))
    agent.policy_values = lambda x: (np.zeros(len(x), int), gamma ** np.abs(x[:, 1] - x[:, 0]))
    exact = gcplan.distance_calibration(agent, buf, np.random.default_rng(1), pairs_per_k=20)
    assert exact["calib_rank"] == pytest.approx(1.0) and exact["calib_false_short"] == 0.0
    for k in gcplan.CALIBRATION_K:
        assert exact[f"calib_d_k{k}"] == pytest.approx(k, rel=1e-4)
    agent.policy_values = lambda x: (np.zeros(len(x), int), np.full(len(x), gamma))
    constant = gcplan.distance_calibration(agent, buf, np.random.default_rng(1), pairs_per_k=20)
    assert constant["calib_false_short"] == 1.0 and constant["calib_d_k160"] == pytest.approx(1.0)
    assert constant["calib_rank"] == 0.0


# ---- goal selection from the buffer (Sec. 5, beyond the paper) -------------------------------

def test_knn_density_by_hand():
    """1-D reference {0, 1, 3}, query 0.5, k = 2: r_2 = 0.5, c_1 = 2 (the interval
    [-1, 1]), so p = 2 / (3 * 2 * 0.5) = 2/3; with scale 2, r_2 = 0.25 and p = 4/3."""
    ref = np.array([[0.0], [1.0], [3.0]])
    np.testing.assert_allclose(knn_density([[0.5]], ref, 2, 1.0), [2 / 3])
    np.testing.assert_allclose(knn_density([[0.5]], ref, 2, 2.0), [4 / 3])
    np.testing.assert_allclose(knn_density([[3.0]], ref, 1, 1.0), [np.inf])
    with pytest.raises(ValueError, match="k"):
        knn_density([[0.5]], ref, 4, 1.0)


def test_knn_density_recovers_known_densities():
    """On 20,000 samples the estimate (k = 400) matches the density that drew them: the
    uniform density 1/4 on [0, 2]^2 away from its edges, and the standard 2-D normal (its
    relative error is about 1/sqrt(k) = 5% per point)."""
    rng = np.random.default_rng(0)
    uniform = knn_density(rng.uniform(0.5, 1.5, (50, 2)), rng.uniform(0, 2, (20_000, 2)), 400, 1.0)
    np.testing.assert_allclose(uniform, 0.25, rtol=0.25)
    assert abs(np.mean(uniform) - 0.25) < 0.02
    x = rng.uniform(-1, 1, (50, 2))  # within one standard deviation per component
    normal = knn_density(x, rng.standard_normal((20_000, 2)), 400, 1.0)
    truth = np.exp(-0.5 * np.sum(x**2, 1)) / (2 * np.pi)
    np.testing.assert_allclose(normal, truth, rtol=0.25)


@settings(deadline=None, max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), d=st.integers(1, 4), k=st.integers(1, 5),
       scale=st.floats(0.01, 100))
def test_knn_density_is_invariant_to_rescaling_by_the_scale(seed, d, k, scale):
    """Measured in units of `scale`, moving every state by scale * x gives the same
    estimate as the unscaled states in unit scale; the densest point is where the
    reference points are."""
    rng = np.random.default_rng(seed)
    ref, pts = rng.standard_normal((40, d)), rng.standard_normal((7, d))
    per_component = scale * np.linspace(1, 2, d)
    np.testing.assert_allclose(knn_density(pts * per_component, ref * per_component, k, per_component),
                               knn_density(pts, ref, k, 1.0), rtol=1e-6)


# ---- beyond the paper: the distributional critic (AgentConfig.distance_bins, SoRB) --------

def test_distributional_cross_entropy_gradient_is_the_numerical_one():
    """Outputs.cross_entropy_grad: L = -(1/B) sum_i sum_k t_ik log p_k(s_i, a_i, g_i) with p
    each action's softmax over its H outputs; its gradient into the online network's
    parameters is the central-difference gradient of L (targets t held fixed)."""
    H, rng = 4, np.random.default_rng(3)
    agent = Agent(STATE_DIM, N_ACTIONS, AgentConfig(hidden=(5,), distance_bins=H), rng)
    x = rng.normal(size=(2 * B, 2 * STATE_DIM)).astype(np.float32)
    a = rng.integers(N_ACTIONS, size=B)
    t = rng.dirichlet(np.ones(H), size=(1, B)).astype(np.float32)
    loss = gcplan.Outputs(agent.Qs, x).cross_entropy_grad(a, t)
    net = float64_clone(agent.Q.online)

    def ce():
        z = net(x[:B]).reshape(B, N_ACTIONS, H)[np.arange(B), a]
        log_p = z - np.log(np.exp(z).sum(-1, keepdims=True))
        return -np.sum(t[0] * log_p) / B

    assert loss == pytest.approx(ce(), rel=1e-5)
    np.testing.assert_allclose(agent.Q.online.grad, central_difference(net, ce), rtol=1e-3, atol=1e-5)


@settings(deadline=None, max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), clipped=st.booleans(), H=st.integers(2, 6))
def test_distance_target_by_hand(seed, clipped, H):
    """The distribution y_Q of T: T = 1 where s' reached g (also on a terminal step), the
    last bin where the episode terminated otherwise, else the distribution at (s', a') one
    step later, the last bin keeping its mass, read from Q or Q', whichever is lower
    (Eq. 6; unclipped: Q', Eq. 5). Its E[gamma^T] then is gamma r_g + gamma (1 - d)
    min(Q, Q') wherever no mass sits in bin H - 1."""
    agent = make_agent(clipped, seed % 1000, distance_bins=H)
    batch = make_batch(agent, seed)
    gamma, rows = agent.cfg.gamma, np.arange(B)
    x = np.concatenate([np.concatenate([batch["s"], batch["g"]], 1),
                        np.concatenate([batch["s2"], batch["g"]], 1)])
    Q = gcplan.Outputs(agent.Qs, x)
    online, target = (gcplan.step_distribution(y, H)[0] for y in (Q.s2, Q.target_s2))
    w = gamma ** np.arange(1.0, H + 1)
    w[-1] = 0
    v_online, v_target = online @ w, target @ w
    a2 = np.argmax(v_online, axis=1) if clipped else np.argmax(v_target, axis=1)
    reached, terminated = batch["r_g"] == 1, batch["terminated"]
    got = agent.distance_target(Q, v_online[rows, a2][None], v_target[rows, a2][None], a2,
                                reached, terminated)[0]
    for i in range(B):
        if reached[i]:
            want = np.eye(H)[0]
        elif terminated[i]:
            want = np.eye(H)[-1]
        else:
            lower = v_target[i, a2[i]] <= v_online[i, a2[i]] or not clipped
            p = (target if lower else online)[i, a2[i]]
            want = np.concatenate([[0.0], p[:-1]])
            want[-1] += p[-1]
            np.testing.assert_allclose(want @ w, gamma * min(v_online[i, a2[i]], v_target[i, a2[i]])
                                       if clipped else gamma * v_target[i, a2[i]],
                                       atol=p[-2] + 1e-6 if H > 1 else 1e-6)
        np.testing.assert_allclose(got[i], want, rtol=1e-5, atol=1e-7)
    assert np.allclose(got.sum(-1), 1.0)


def test_distributional_critic_learns_e_gamma_to_the_t_and_nothing_for_an_unreachable_goal():
    """On the 4-state chain of the scalar test (T = 3, 2, 1, 1), Agent.update with H = 6
    bins learns V_g(s) = E[gamma^T] = gamma^T within 0.01; for a goal off the chain
    (never reached, r_g = 0 everywhere) the mass moves to the last bin, V_g(s) < 0.01."""
    gamma = 0.9
    cfg = AgentConfig(hidden=(32,), gamma=gamma, lr=3e-3, tau=0.05, batch_size=16, distance_bins=6)
    V = chain_values(cfg, goals=[3.0, 10.0])
    np.testing.assert_allclose(V[:4], gamma ** np.array([3.0, 2.0, 1.0, 1.0]), atol=0.01)
    assert np.all(V[4:] < 0.01)


def test_a_distributional_agent_plans_saves_and_loads(tmp_path):
    """Everything that reads Q reads its values: pair_values' V and V' are E[gamma^T] of the
    online and target distributions, and a saved agent loads with its distribution head."""
    H, rng = 5, np.random.default_rng(0)
    agent = Agent(STATE_DIM, N_ACTIONS, AgentConfig(hidden=(8,), distance_bins=H), rng)
    agent.Q.target.flat += rng.normal(0, 0.3, agent.Q.target.flat.size).astype(np.float32)
    S = rng.normal(size=(6, STATE_DIM)).astype(np.float32)
    pv = planner.pair_values(agent, S, S)
    x = agent.inputs(np.repeat(S, 6, axis=0), np.tile(S, (6, 1)))
    w = agent.cfg.gamma ** np.arange(1.0, H + 1)
    w[-1] = 0
    for net, key in ((agent.Q.online, "V"), (agent.Q.target, "V_target")):
        values = gcplan.step_distribution(net(x).astype(np.float64), H) @ w
        np.testing.assert_allclose(pv[key].ravel(), values[np.arange(36), pv["a"].ravel()], rtol=1e-5)
    assert np.array_equal(pv["a"].ravel(), np.argmax(agent.values(agent.Q.online(x)), axis=1))
    agent.save(tmp_path / "agent.npz")
    loaded, _ = Agent.load(tmp_path / "agent.npz")
    assert (loaded.n_actions, loaded.cfg.distance_bins) == (N_ACTIONS, H)
    np.testing.assert_array_equal(loaded.q_values(S, S[::-1]), agent.q_values(S, S[::-1]))


def test_distance_bins_refuse_the_baseline_bad_counts_and_a_clipped_target():
    with pytest.raises(ValueError, match="distance_bins and policy_head are for goal reaching"):
        Agent(STATE_DIM, N_ACTIONS, AgentConfig(distance_bins=4), np.random.default_rng(0),
              goal_conditioned=False)
    for bad in (1, -2, 2.5, True):
        with pytest.raises(ValueError, match="distance_bins must be 0 or an integer >= 2"):
            AgentConfig(distance_bins=bad)
    with pytest.raises(ValueError, match="clip_target clips a scalar y_Q"):
        AgentConfig(distance_bins=4, clip_target=True)
    with pytest.raises(ValueError, match="hindsight_bound raises a scalar y_Q"):
        AgentConfig(distance_bins=4, hindsight_bound=True)


# ---- beyond the paper: pi_g read one step ahead through a linear next-state model ------

@settings(deadline=None, max_examples=25)
@given(seed=st.integers(0, 2**31 - 1))
def test_fit_model_recovers_a_linear_system_from_the_buffer(seed):
    """Transitions s' = [s, 1] M_a of a linear system: fit_model's least squares finds M_a
    for each action taken, to float32 rounding; the action never taken keeps f_a(s) = s."""
    rng = np.random.default_rng(seed)
    agent = make_agent(True, 0, next_state_model=True)
    M = rng.normal(0, 1, size=(N_ACTIONS, STATE_DIM + 1, STATE_DIM))
    buf = ReplayBuffer(200, STATE_DIM)
    S = rng.normal(size=(200, STATE_DIM)).astype(np.float32)
    A = np.arange(200) % (N_ACTIONS - 1)  # the last action never taken
    S2 = (np.c_[S, np.ones(200)] @ M)[A, np.arange(200)].astype(np.float32)
    buf.add(S, A, np.zeros(200), np.zeros(200), S2, S2, np.zeros(200, bool))
    agent.fit_model(buf, np.ones(STATE_DIM))
    for a in range(N_ACTIONS - 1):
        np.testing.assert_allclose(agent.model[a], M[a], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(agent.model[-1], np.eye(STATE_DIM + 1, STATE_DIM))


class _Values:
    """A stand-in Q network for the tests of model_actions: every action's value is
    sign * ||s - g||^2 for rows x = (s, g), so V_g(s') is known in closed form."""
    def __init__(self, sign):
        self.sign = sign

    def __call__(self, x):
        v = self.sign * np.sum((x[:, :STATE_DIM] - x[:, STATE_DIM:]) ** 2, axis=1, keepdims=True)
        return np.repeat(v, N_ACTIONS, axis=1).astype(np.float32)


@settings(deadline=None, max_examples=25)
@given(seed=st.integers(0, 2**31 - 1), sign=st.sampled_from([-1.0, 1.0]))
def test_model_actions_choose_the_best_value_one_step_ahead(seed, sign):
    """pi_g(s) = argmax_a (1 if f_a(s) reaches g else V_g(f_a(s))), in model_actions, act
    and policy_values, whose V_g(s) stays Q(s, pi_g(s), g); without a model, argmax_a Q."""
    rng = np.random.default_rng(seed)
    agent = make_agent(True, 1, next_state_model=True)
    x = rng.normal(size=(64, 2 * STATE_DIM)).astype(np.float32)
    s, g = x[:, :STATE_DIM], x[:, STATE_DIM:]
    Q = agent.Q.online(x)
    assert [agent.act(*row) for row in zip(s, g)] == list(np.argmax(Q, axis=1))  # no model yet
    agent.model = rng.normal(0, 1, size=(N_ACTIONS, STATE_DIM + 1, STATE_DIM)).astype(np.float32)
    agent.delta = np.full(STATE_DIM, 0.5, np.float32)
    agent.model[1, :STATE_DIM] *= 0  # f_1(s) = the model's bias row: put g there for some rows
    g[:16] = agent.model[1, STATE_DIM]
    agent.acting = lambda: [_Values(sign)]
    S2 = np.stack([np.c_[s, np.ones(len(s))] @ agent.model[a] for a in range(N_ACTIONS)], 1)
    ahead = sign * np.sum((S2 - g[:, None]) ** 2, axis=2)
    hit = np.sum(((S2 - g[:, None]) / 0.5) ** 2, axis=2) <= 1.0
    expected = np.argmax(np.where(hit, 1.0, ahead), axis=1)
    assert hit[:16, 1].all()
    x = np.concatenate([s, g], axis=1)
    np.testing.assert_array_equal(agent.model_actions(x), expected)
    a, V = agent.policy_values(x)
    np.testing.assert_array_equal(a, expected)
    np.testing.assert_array_equal(V, _Values(sign)(x)[np.arange(len(x)), a])
    assert [agent.act(*row) for row in zip(s, g)] == list(expected)


@settings(deadline=None, max_examples=25)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 4), sign=st.sampled_from([-1.0, 1.0]))
def test_model_actions_k_steps_ahead_take_the_first_action_of_the_best_sequence(seed, k, sign):
    """next_state_model = k: against every action sequence a_1 .. a_k enumerated one by one
    (float64), valued gamma^(t-1) where s_t = f_{a_t}(s_{t-1}) first reaches g and else
    gamma^(k-1) V_g(s_k), the chosen action's best sequence is worth the best of all (within
    float32 rounding: the model's products may round differently on another kernel)."""
    rng = np.random.default_rng(seed)
    agent = make_agent(True, 1, next_state_model=k)
    agent.model = (np.eye(STATE_DIM + 1, STATE_DIM)
                   + rng.normal(0, 0.5, size=(N_ACTIONS, STATE_DIM + 1, STATE_DIM))).astype(np.float32)
    agent.model[1, :STATE_DIM] = 0  # f_1(s) = the bias row: g there is reached by a_t = 1
    agent.delta = np.full(STATE_DIM, 0.5, np.float32)
    agent.acting = lambda: [_Values(sign)]
    s = rng.normal(size=(48, STATE_DIM)).astype(np.float32)
    g = rng.normal(size=(48, STATE_DIM)).astype(np.float32)
    g[:16] = agent.model[1, STATE_DIM]
    M, gamma = agent.model.astype(np.float64), agent.cfg.gamma
    best = np.full((len(s), N_ACTIONS), -np.inf)
    for seq in itertools.product(range(N_ACTIONS), repeat=k):
        state, value, done = s.astype(np.float64), np.zeros(len(s)), np.zeros(len(s), bool)
        for t, a in enumerate(seq, 1):
            state = np.c_[state, np.ones(len(s))] @ M[a]
            hit = ~done & (np.sum(((state - g) / 0.5) ** 2, axis=1) <= 1.0)
            value[hit], done = gamma ** (t - 1), done | hit
        leaf = sign * np.sum((state - g) ** 2, axis=1)
        value = np.where(done, value, gamma ** (k - 1) * leaf)
        best[:, seq[0]] = np.maximum(best[:, seq[0]], value)
    chosen = agent.model_actions(np.concatenate([s, g], axis=1))
    np.testing.assert_allclose(best[np.arange(len(s)), chosen], best.max(axis=1), rtol=1e-5, atol=1e-5)
    assert np.all(best[:16, 1] == 1.0)  # on those rows a_1 = 1 reaches g at once
    with pytest.raises(ValueError, match="next_state_model must be an integer k >= 0"):
        AgentConfig(next_state_model=-1)


@settings(deadline=None, max_examples=25)
@given(seed=st.integers(0, 2**31 - 1))
def test_the_update_learns_the_values_of_the_rule_it_acts_by(seed):
    """With a model fit, Eq. 6's a' = pi_g(s') and R's mask 1[a = pi_g(s)] come from the
    rule the agent acts and plans by (`model_actions`), so Q and R learn that policy's
    values; before the first fit, from argmax_a Q as in the paper."""
    rng = np.random.default_rng(seed)
    agent = make_agent(True, seed % 1000, next_state_model=True)
    batch = make_batch(agent, seed)
    before = hand_targets(agent, batch, True)
    np.testing.assert_allclose(make_agent(True, seed % 1000, next_state_model=True).update(batch)["loss_q"],
                               before["loss_q"], rtol=1e-5, atol=1e-8)
    agent.model = rng.normal(0, 1, size=(N_ACTIONS, STATE_DIM + 1, STATE_DIM)).astype(np.float32)
    agent.delta = np.full(STATE_DIM, 0.5, np.float32)
    x = np.concatenate([batch["s"], batch["g"]], 1)
    x2 = np.concatenate([batch["s2"], batch["g"]], 1)
    pi = agent.model_actions(x), agent.model_actions(x2)
    exp = hand_targets(agent, batch, True, pi=pi)
    losses = agent.update(batch)
    np.testing.assert_allclose(losses["loss_q"], exp["loss_q"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(losses["loss_r"], exp["loss_r"], rtol=1e-5, atol=1e-8)


def test_the_next_state_model_is_saved_and_loaded_with_the_agent(tmp_path):
    agent = make_agent(True, 2, next_state_model=True)
    agent.model = np.random.default_rng(0).normal(size=(N_ACTIONS, STATE_DIM + 1, STATE_DIM)).astype(np.float32)
    agent.delta = np.full(STATE_DIM, 0.3, np.float32)
    agent.save(tmp_path / "a.npz", waypoints=np.zeros((2, STATE_DIM)))
    loaded, arrays = Agent.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(loaded.model, agent.model)
    np.testing.assert_array_equal(loaded.delta, agent.delta)
    assert sorted(arrays) == ["waypoints"]
    x = np.random.default_rng(1).normal(size=(32, 2 * STATE_DIM)).astype(np.float32)
    np.testing.assert_array_equal(loaded.model_actions(x), agent.model_actions(x))


# ---- beyond the paper: a policy head by hindsight imitation (AgentConfig.policy_head) ---------

def head_inputs(seed, n=3 * B):
    rng = np.random.default_rng(seed + 2000)
    return (rng.normal(size=(n, 2 * STATE_DIM)).astype(np.float32),
            rng.integers(N_ACTIONS, size=n).astype(np.int64))


def test_the_heads_cross_entropy_gradient_is_the_numerical_one():
    """Agent.update_policy: L_pi = -(1/B) sum_i log pi(a_i | s_i, g_i), pi the softmax of the
    head's outputs; the loss it returns is L_pi before the step and the gradient it steps
    on is the central-difference gradient of L_pi."""
    agent = make_agent(True, 4, policy_head=3)
    x, a = head_inputs(4)
    net = float64_clone(agent.pi)

    def ce():
        z = net(x)
        return -np.mean(z[np.arange(len(a)), a] - np.log(np.exp(z).sum(1)))

    want, expected = ce(), central_difference(net, ce)
    loss = agent.update_policy({"s": x[:, :STATE_DIM], "g": x[:, STATE_DIM:], "a": a})
    assert loss == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(agent.pi.grad, expected, rtol=1e-3, atol=1e-6)
    assert agent.update_policy({k: v[:0] for k, v in dict(s=x, g=x, a=a).items()}) is None


def test_imitation_steps_fit_the_labelled_actions():
    """Repeated imitation steps on one labelled set drive pi_g to name each row's action:
    the head classifies, it is not a regression of values (24 rows, 3 actions)."""
    cfg = AgentConfig(hidden=(64,), lr=1e-2, policy_head=3)
    agent = Agent(STATE_DIM, N_ACTIONS, cfg, np.random.default_rng(5))
    x, a = head_inputs(5)
    batch = {"s": x[:, :STATE_DIM], "g": x[:, STATE_DIM:], "a": a}
    first = agent.update_policy(batch)
    for _ in range(300):
        last = agent.update_policy(batch)
    assert last < 0.1 * first
    np.testing.assert_array_equal(agent.greedy_actions(agent.inputs(batch["s"], batch["g"])), a)


@settings(deadline=None, max_examples=25)
@given(seed=st.integers(0, 2**31 - 1), clipped=st.booleans())
def test_with_a_head_q_and_r_learn_the_values_of_the_heads_policy(seed, clipped):
    """pi_g(s) = argmax_a pi(a | s, g) wherever the agent acts or plans (`act`,
    `policy_values`, V_g = Q(s, pi_g(s), g)), and in the update Eq. 6's a' = pi_g(s') and
    R's mask 1[a = pi_g(s)] are the head's, so Q and R evaluate the policy that acts,
    bootstrapping from Q' and R' alone (Eq. 5's targets at the head's a'), clipped or not."""
    agent = make_agent(clipped, seed % 1000, policy_head=3)
    batch = make_batch(agent, seed)
    x = np.concatenate([batch["s"], batch["g"]], 1)
    x2 = np.concatenate([batch["s2"], batch["g"]], 1)
    head = np.argmax(agent.pi(x), 1), np.argmax(agent.pi(x2), 1)
    actions, V = agent.policy_values(x)
    np.testing.assert_array_equal(actions, head[0])
    np.testing.assert_array_equal(V, agent.Q.online(x)[np.arange(B), head[0]])
    assert [agent.act(s, g) for s, g in zip(batch["s"], batch["g"])] == list(head[0])
    exp = hand_targets(agent, batch, False, pi=head)
    losses = agent.update(batch)
    np.testing.assert_allclose(losses["loss_q"], exp["loss_q"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(losses["loss_r"], exp["loss_r"], rtol=1e-5, atol=1e-8)


def test_the_head_is_saved_and_loaded_with_the_agent(tmp_path):
    agent = make_agent(True, 6, policy_head=2)
    agent.save(tmp_path / "a.npz")
    loaded, _ = Agent.load(tmp_path / "a.npz")
    assert loaded.cfg.policy_head == 2
    np.testing.assert_array_equal(loaded.pi.flat, agent.pi.flat)
    x, _ = head_inputs(6)
    np.testing.assert_array_equal(loaded.greedy_actions(x), agent.greedy_actions(x))
    assert make_agent(True, 6).pi is None  # the paper's pi_g: no head


@pytest.mark.parametrize("options, message", [
    (dict(policy_head=-1), "policy_head must be an integer >= 0"),
    (dict(policy_head=True), "policy_head must be an integer >= 0"),
    (dict(policy_head=3, policy_batch=0), "policy_batch >= 1"),
    (dict(policy_head=3, next_state_model=True), "two rules for pi_g"),
    (dict(policy_head=3, distance_bins=10), "without Eq. 6's min")])
def test_policy_head_settings_that_mean_nothing_are_refused(options, message):
    with pytest.raises(ValueError, match=message):
        AgentConfig(**options)
    with pytest.raises(ValueError, match="the baseline has no goals"):
        Agent(STATE_DIM, N_ACTIONS, AgentConfig(policy_head=3), np.random.default_rng(0),
              goal_conditioned=False)


def test_goal_episodes_take_an_imitation_step_after_every_update(monkeypatch):
    """goal_episode with cfg.policy_head: one imitation step per TD update, on the rows
    `replay.reached_rows` keeps (reached their goal within K steps)."""
    env = gym.make("CartPole-v1")
    cfg = AgentConfig(hidden=(16,), batch_size=4, policy_head=2, policy_batch=64)
    agent = Agent(4, 2, cfg, np.random.default_rng(0))
    buffer, rng = ReplayBuffer(500, 4), np.random.default_rng(1)
    delta = np.full(4, 0.05, np.float32)
    calls, seen = {"update": 0}, []
    update, update_policy = agent.update, agent.update_policy
    monkeypatch.setattr(agent, "update", lambda b: calls.__setitem__("update", calls["update"] + 1) or update(b))
    monkeypatch.setattr(agent, "update_policy", lambda b: seen.append(b) or update_policy(b))
    while len(buffer) < 200:
        goal_episode(env, agent, buffer, delta, rng)
    assert calls["update"] == len(seen) > 0
    assert sum(len(b["a"]) for b in seen) > 0
    for b in seen:
        assert len(b["a"]) <= 64 and set(b) == {"s", "g", "a"}


# ---- the weights' average (AgentConfig.average_rate, beyond the paper) -----------------------

@settings(deadline=None, max_examples=20)
@given(seed=st.integers(0, 2**31 - 1), rate=st.floats(1e-4, 1.0), updates=st.integers(1, 6))
def test_the_average_is_the_polyak_average_of_the_trained_weights(seed, rate, updates):
    """theta_avg <- (1 - rate) theta_avg + rate theta after every update, from the initial
    weights, for Q, R and for Q', R' alike; training itself is the same as without it."""
    fresh = Agent(STATE_DIM, N_ACTIONS, AgentConfig(hidden=(5,), average_rate=rate),
                  np.random.default_rng(seed))
    np.testing.assert_array_equal(fresh.average[0], fresh.params)  # from the initial weights
    np.testing.assert_array_equal(fresh.average[1], fresh.target_params)
    agent = make_agent(True, seed % 1000, average_rate=rate)  # its targets moved after that
    plain = make_agent(True, seed % 1000)
    avg = tuple(a.astype(np.float64) for a in agent.average)
    for k in range(updates):
        batch = make_batch(agent, seed + k)
        agent.update(batch)
        plain.update(batch)
        avg = tuple((1 - rate) * a + rate * p for a, p in zip(avg, (agent.params, agent.target_params)))
    np.testing.assert_array_equal(agent.params, plain.params)
    np.testing.assert_array_equal(agent.target_params, plain.target_params)
    for mine, hand in zip(agent.average, avg):
        np.testing.assert_allclose(mine, hand, rtol=1e-5, atol=1e-6)


def test_inside_averaged_the_networks_read_the_average_and_get_the_trained_weights_back():
    agent = make_agent(True, 3, average_rate=0.3)
    for k in range(3):
        agent.update(make_batch(agent, k))
    trained = agent.params.copy(), agent.target_params.copy()
    assert not np.array_equal(agent.average[0], trained[0])
    x = np.random.default_rng(0).normal(size=(16, 2 * STATE_DIM)).astype(np.float32)
    averaged_q = agent.Q.online.copy()
    averaged_q.flat[...] = agent.average[0][:averaged_q.flat.size]  # Q comes first in `params`
    with pytest.raises(KeyError):
        with agent.averaged():
            np.testing.assert_array_equal(agent.Q.online(x), averaged_q(x))
            np.testing.assert_array_equal(agent.target_params, agent.average[1])
            raise KeyError("an evaluation that fails")
    np.testing.assert_array_equal(agent.params, trained[0])
    np.testing.assert_array_equal(agent.target_params, trained[1])
    plain = make_agent(True, 3)
    assert plain.average is None
    with plain.averaged():  # off: the trained weights
        np.testing.assert_array_equal(plain.params, make_agent(True, 3).params)


def test_an_agent_saved_inside_averaged_loads_with_the_average(tmp_path):
    agent = make_agent(True, 4, average_rate=0.5)
    agent.update(make_batch(agent, 0))
    with agent.averaged():
        agent.save(tmp_path / "a.npz")
    loaded, _ = Agent.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(loaded.params, agent.average[0])
    np.testing.assert_array_equal(loaded.target_params, agent.average[1])
    with loaded.averaged():  # what was evaluated is what plans again
        np.testing.assert_array_equal(loaded.params, agent.average[0])


def test_an_average_rate_outside_zero_to_one_is_refused():
    for rate in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="average_rate"):
            AgentConfig(average_rate=rate)
