"""Tests of the ring replay buffer, HER goal relabeling and episode storing (replay.py)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcplan import reached
from replay import (ReplayBuffer, farthest_points, her_goals, n_step, random_goals, reached_rows,
                    store_episode, terminal_goals, trajectory_pairs)


# ---- ring buffer ---------------------------------------------------------------------------

def tagged(ids, dim):
    """Transitions whose every field encodes a unique integer id."""
    ids = np.asarray(ids)
    s = ids[:, None] + np.zeros((1, dim))
    return dict(s=s, a=ids, r=0.5 * ids, r_g=(ids % 2).astype(float), s2=s + 0.25,
                g=s - 0.25, terminated=(ids % 3 == 0))


def add_tagged(buf, ids, dim):
    t = tagged(ids, dim)
    buf.add(t["s"], t["a"], t["r"], t["r_g"], t["s2"], t["g"], t["terminated"])


def check_consistent(rows, dim):
    """Every row of a dict of arrays is a whole stored transition (no mixing of fields)."""
    ids = rows["a"]
    exp = tagged(ids, dim)
    for key in exp:
        np.testing.assert_array_equal(rows[key], exp[key].astype(rows[key].dtype), err_msg=key)
    return ids


@settings(deadline=None, max_examples=60)
@given(capacity=st.integers(1, 12), dim=st.integers(1, 3),
       chunks=st.lists(st.integers(0, 12), min_size=1, max_size=8))
def test_ring_buffer_overwrites_oldest_in_order(capacity, dim, chunks):
    buf = ReplayBuffer(capacity, dim)
    history = []
    for n in chunks:
        n = min(n, capacity)
        ids = np.arange(len(history), len(history) + n)
        add_tagged(buf, ids, dim)
        history.extend(ids.tolist())
        assert len(buf) == min(len(history), capacity)
    kept = history[-capacity:] if history else []
    assert len(buf) == len(kept)
    stored = {"s": buf.s, "a": buf.a, "r": buf.r, "r_g": buf.r_g, "s2": buf.s2, "g": buf.g,
              "terminated": buf.terminated}
    rows = {k: v[:len(buf)] for k, v in stored.items()}
    ids = check_consistent(rows, dim)
    # the oldest were overwritten, in insertion order: id i sits at slot i % capacity
    assert sorted(ids.tolist()) == kept
    for i in kept:
        assert buf.a[i % capacity] == i


def test_sample_shapes_dtypes_and_only_stored_rows():
    dim = 3
    buf = ReplayBuffer(10, dim)
    add_tagged(buf, np.arange(1, 5), dim)  # only 4 of 10 slots filled, ids 1..4
    rng = np.random.default_rng(0)
    batch = buf.sample(500, rng)
    assert set(batch) == {"s", "a", "r", "r_g", "s2", "g", "terminated", "reach_steps", "idx"}
    np.testing.assert_array_equal(batch["s"], buf.s[batch["idx"]])
    for key in ("s", "s2", "g"):
        assert batch[key].shape == (500, dim) and batch[key].dtype == np.float32
    for key in ("r", "r_g"):
        assert batch[key].shape == (500,) and batch[key].dtype == np.float32
    for key in ("a", "reach_steps"):
        assert batch[key].shape == (500,) and batch[key].dtype == np.int64
    assert batch["terminated"].shape == (500,) and batch["terminated"].dtype == np.bool_
    ids = check_consistent(batch, dim)
    # never an empty slot (id 0 would come from a zero row), every stored row appears
    assert set(ids.tolist()) == {1, 2, 3, 4}
    counts = np.bincount(ids, minlength=5)[1:]
    assert np.all(np.abs(counts - 125) < 5 * np.sqrt(500 * 0.25 * 0.75))
    # the minibatch is a copy: writing into it leaves the buffer alone
    batch["s"][:] = -1
    assert np.all(buf.s[:4] >= 1)


def test_sample_after_wrap_uses_whole_buffer():
    dim = 2
    buf = ReplayBuffer(6, dim)
    for start in range(0, 20, 4):
        add_tagged(buf, np.arange(start, start + 4), dim)
    ids = check_consistent(buf.sample(2000, np.random.default_rng(1)), dim)
    assert set(ids.tolist()) == set(range(14, 20))


@settings(deadline=None, max_examples=40)
@given(size=st.integers(1, 15), n=st.integers(1, 20), seed=st.integers(0, 2**32 - 1))
def test_sample_states_distinct_stored(size, n, seed):
    dim = 2
    buf = ReplayBuffer(15, dim)
    add_tagged(buf, np.arange(100, 100 + size), dim)
    states = buf.sample_states(n, np.random.default_rng(seed))
    assert states.shape == (min(n, size), dim) and states.dtype == np.float32
    ids = states[:, 0].astype(int)
    assert len(set(ids.tolist())) == len(ids)  # distinct
    assert set(ids.tolist()) <= set(range(100, 100 + size))  # stored
    np.testing.assert_array_equal(states, ids[:, None] + np.zeros((1, dim)))
    states[:] = -5  # a copy
    assert np.all(buf.s[:size] >= 100)


def test_sample_states_is_random_subset():
    buf = ReplayBuffer(50, 1)
    add_tagged(buf, np.arange(50), 1)
    rng = np.random.default_rng(0)
    picks = np.concatenate([buf.sample_states(5, rng)[:, 0] for _ in range(400)]).astype(int)
    counts = np.bincount(picks, minlength=50)
    assert counts.min() > 10 and counts.max() < 75  # mean 40


def test_reward_range_only_stored_rows():
    buf = ReplayBuffer(6, 1)
    s = np.zeros((4, 1))
    buf.add(s, np.zeros(4, int), [3.0, 5.0, 4.0, 2.5], np.zeros(4), s, s, np.zeros(4, bool))
    assert buf.reward_range() == (2.5, 5.0)  # the empty slots' zeros are not rewards
    buf.add(s, np.zeros(4, int), [-1.0, 7.0, 6.0, 6.0], np.zeros(4), s, s, np.zeros(4, bool))
    # wrapped: 3.0 and 5.0 were overwritten; 4.0, 2.5, -1, 7, 6, 6 remain
    assert buf.reward_range() == (-1.0, 7.0)
    buf.add(s[:3], np.zeros(3, int), [4.5, 4.5, 4.5], np.zeros(3), s[:3], s[:3], np.zeros(3, bool))
    assert buf.reward_range() == (4.5, 7.0)  # -1 was overwritten too; 7, 6, 6 remain


def test_buffer_errors():
    with pytest.raises(ValueError):
        ReplayBuffer(0, 2)
    buf = ReplayBuffer(3, 2)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError):
        buf.sample(4, rng)
    with pytest.raises(ValueError):
        buf.sample_states(2, rng)
    with pytest.raises(ValueError):
        add_tagged(buf, np.arange(4), 2)
    assert len(buf) == 0
    add_tagged(buf, np.arange(3), 2)
    assert len(buf) == 3


# ---- HER relabeling ------------------------------------------------------------------------

def episode(T, dim):
    """States whose first component identifies the time step, and a goal that is none of them."""
    states = np.arange(T + 1, dtype=np.float32)[:, None] + np.zeros((1, dim), np.float32)
    states[:, 1:] += 0.5
    goal = np.full(dim, -3.0, np.float32)
    return states, goal


@settings(deadline=None, max_examples=100)
@given(T=st.integers(1, 60), K=st.integers(1, 20), dim=st.integers(1, 4),
       seed=st.integers(0, 2**32 - 1))
def test_her_goals_window_and_kept_goals(T, K, dim, seed):
    states, goal = episode(T, dim)
    goals, source = her_goals(states, goal, K, np.random.default_rng(seed))
    assert goals.shape == (T, dim) and source.shape == (T,)
    assert goals.dtype == states.dtype
    t = np.arange(T)
    kept = source == -1
    np.testing.assert_array_equal(goals[kept], np.broadcast_to(goal, (kept.sum(), dim)))
    relabeled = ~kept
    tp = source[relabeled]
    assert np.all(tp >= t[relabeled] + 1)
    assert np.all(tp <= np.minimum(t[relabeled] + K, T))
    # the relabeled goal is that state of this same episode
    np.testing.assert_array_equal(goals[relabeled], states[tp])
    # and it is recognisably a state of the episode (its time index), not the episode goal
    np.testing.assert_array_equal(goals[relabeled, 0].astype(int), tp)
    if K == 1:
        np.testing.assert_array_equal(tp, t[relabeled] + 1)


def test_her_goals_keep_fraction_binomial():
    rng = np.random.default_rng(0)
    states, goal = episode(200, 2)
    for p_keep, reps in ((0.5, 100), (0.2, 50)):
        kept = np.concatenate([her_goals(states, goal, 5, rng, p_keep=p_keep)[1] == -1
                               for _ in range(reps)])
        n = kept.size
        assert abs(kept.mean() - p_keep) < 5 * np.sqrt(p_keep * (1 - p_keep) / n), kept.mean()


def test_her_goals_default_keep_fraction_is_half():
    rng = np.random.default_rng(1)
    states, goal = episode(500, 1)
    kept = np.concatenate([her_goals(states, goal, 3, rng)[1] == -1 for _ in range(40)])
    assert abs(kept.mean() - 0.5) < 5 * np.sqrt(0.25 / kept.size)


def test_her_future_index_uniform_over_window():
    """Pool relabeled draws by window size w = min(t+K, T) - t; within each, t' - t is uniform
    on 1..w (chi-square with a loose bound)."""
    T, K = 40, 7
    states, goal = episode(T, 1)
    rng = np.random.default_rng(0)
    t = np.arange(T)
    window = np.minimum(t + K, T) - t
    counts = np.zeros((K + 1, K + 1))
    for _ in range(1500):
        _, source = her_goals(states, goal, K, rng)
        rel = source >= 0
        np.add.at(counts, (window[rel], source[rel] - t[rel]), 1)
    for w in range(1, K + 1):
        row = counts[w, 1:w + 1]
        assert counts[w, w + 1:].sum() == 0 and counts[w, 0] == 0
        if w == 1:
            assert row[0] > 0
            continue
        expected = row.sum() / w
        assert expected > 100
        chi2 = np.sum((row - expected) ** 2 / expected)
        # dof w-1 <= 6; 45 is far in the tail (p < 1e-7)
        assert chi2 < 45, (w, row)
    # the full window t' = t+1..t+K is all used
    assert np.all(counts[K, 1:] > 0)


@pytest.mark.parametrize("T,K", [(0, 3), (5, 0)])
def test_her_goals_errors(T, K):
    states, goal = episode(max(T, 0), 2)
    with pytest.raises(ValueError):
        her_goals(states[:T + 1], goal, K, np.random.default_rng(0))


# ---- store_episode ------------------------------------------------------------------------

@settings(deadline=None, max_examples=100)
@given(T=st.integers(1, 40), K=st.integers(1, 10), dim=st.integers(1, 4),
       seed=st.integers(0, 2**32 - 1), ends=st.sampled_from(["terminated", "truncated"]))
def test_store_episode_labels(T, K, dim, seed, ends):
    rng = np.random.default_rng(seed)
    delta = rng.uniform(0.2, 2.0, size=dim).astype(np.float32)
    states = np.cumsum(rng.normal(size=(T + 1, dim)) * delta, axis=0).astype(np.float32)
    goal = (states[-1] + 0.3 * delta * rng.normal(size=dim)).astype(np.float32)
    actions = rng.integers(0, 3, size=T)
    rewards = rng.normal(size=T)
    terminated = np.zeros(T, bool)
    if ends == "terminated":
        terminated[-1] = True

    buf = ReplayBuffer(100, dim)
    store_episode(buf, states, actions, rewards, terminated, goal, K, rng,
                  lambda s, g: reached(s, g, delta))
    assert len(buf) == T
    np.testing.assert_array_equal(buf.s[:T], states[:-1])
    np.testing.assert_array_equal(buf.s2[:T], states[1:])
    np.testing.assert_array_equal(buf.a[:T], actions)
    np.testing.assert_allclose(buf.r[:T], rewards, rtol=1e-6)
    np.testing.assert_array_equal(buf.terminated[:T], terminated)  # truncation stays False

    g = buf.g[:T]
    # r_g agrees with the ellipsoid reach test on what was stored
    expect = (np.sum(((buf.s2[:T].astype(np.float64) - g) / delta) ** 2, axis=1) <= 1.0)
    assert set(np.unique(buf.r_g[:T]).tolist()) <= {0.0, 1.0}
    np.testing.assert_array_equal(buf.r_g[:T], expect.astype(np.float32))
    # every goal is either the episode goal or a state s_{t'} with t' in [t+1, min(t+K, T)]
    for t in range(T):
        if np.array_equal(g[t], goal):
            continue
        window = states[t + 1:min(t + K, T) + 1]
        assert np.any(np.all(window == g[t], axis=1)), t
        if np.array_equal(g[t], states[t + 1]):
            assert buf.r_g[t] == 1.0  # hindsight goal one step ahead is reached
    if K == 1:
        relabeled = ~np.all(g == goal, axis=1)
        np.testing.assert_array_equal(g[relabeled], states[1:][relabeled])
        assert np.all(buf.r_g[:T][relabeled] == 1.0)
    # reach_steps k: the stored trajectory itself reached g_t k steps after s_t (the
    # hindsight bound's data); 0 only where the real goal was kept and s_T missed it
    k = buf.reach_steps[:T]
    t = np.arange(T)
    hit = k > 0
    assert np.all(t[hit] + k[hit] <= T) and np.all(k[hit] <= np.where(np.all(g == goal, axis=1), T, K)[hit])
    assert np.all(reached(states[t[hit] + k[hit]], g[hit], delta))
    real_hit = bool(reached(states[-1], goal, delta))
    assert np.all(np.all(g[~hit] == goal, axis=1)) and (not real_hit or hit.all())


def test_store_episode_appends_and_reaches_real_goal():
    rng = np.random.default_rng(0)
    dim, T = 2, 30
    delta = np.array([1.0, 0.5], np.float32)
    states = np.stack([np.arange(T + 1) * 3.0, np.zeros(T + 1)], 1).astype(np.float32)
    goal = states[-1] + np.array([0.5, 0.0], np.float32)  # only s_T reaches it
    buf = ReplayBuffer(1000, dim)
    n_keep_last = 0
    for ep in range(20):
        store_episode(buf, states, np.zeros(T, int), np.ones(T), np.zeros(T, bool), goal, 4,
                      rng, lambda s, g: reached(s, g, delta))
        assert len(buf) == (ep + 1) * T
        last = slice(ep * T, (ep + 1) * T)
        g, rg = buf.g[last], buf.r_g[last]
        kept = np.all(g == goal, axis=1)
        # with the real goal only the final transition is rewarded
        np.testing.assert_array_equal(rg[kept], (np.arange(T) == T - 1)[kept])
        # relabeled goals are reached iff t' = t + 1 (states are 3 apart)
        hit = np.all(g == states[1:], axis=1)
        np.testing.assert_array_equal(rg[~kept], hit[~kept].astype(np.float32))
        n_keep_last += kept[-1]
        assert not buf.terminated[last].any()
    assert 0 < n_keep_last < 20


@settings(deadline=None, max_examples=40)
@given(T=st.integers(1, 40), seed=st.integers(0, 2**32 - 1))
def test_her_whole_episode_window_is_the_window_of_length_T(T, seed):
    """K = None relabels over the whole episode: the same draws as K = T, and every future
    state of the episode is a possible goal."""
    states = np.arange(T + 1, dtype=np.float32)[:, None]
    whole, src_whole = her_goals(states, [-1.0], None, np.random.default_rng(seed), p_keep=0.0)
    full, src_full = her_goals(states, [-1.0], T, np.random.default_rng(seed), p_keep=0.0)
    np.testing.assert_array_equal(src_whole, src_full)
    np.testing.assert_array_equal(whole, full)
    t = np.arange(T)
    assert np.all((src_whole > t) & (src_whole <= T))
    if T >= 3:  # t = 0 reaches the far half of the episode (all 200 draws missing it: 2^-200)
        firsts = [her_goals(states, [-1.0], None, np.random.default_rng([seed, i]), 0.0)[1][0]
                  for i in range(200)]
        assert max(firsts) > T // 2


def goal_buffer(rng, capacity, n):
    """A buffer holding n transitions s -> s + 0.1 (s normal), none terminal, goal (9, 9),
    each stored as reaching it 3 steps on."""
    buf = ReplayBuffer(capacity, 2)
    s = rng.normal(size=(n, 2)).astype(np.float32)
    buf.add(s, np.zeros(n, int), np.ones(n), np.zeros(n), s + 0.1, np.full((n, 2), 9.0), np.zeros(n, bool),
            np.full(n, 3))
    return buf, s


@settings(deadline=None, max_examples=30)
@given(p=st.sampled_from([0.0, 0.25, 1.0]), seed=st.integers(0, 2**32 - 1))
def test_random_goals_swap_goals_for_stored_states_and_relabel(p, seed):
    """With probability p a goal becomes a uniformly drawn stored state, with r_g
    recomputed by the reach test; every other field, and every goal not drawn, is kept."""
    rng = np.random.default_rng(seed)
    n = 300
    buf, s = goal_buffer(rng, 500, n)
    batch = buf.sample(256, rng)
    before = {k: v.copy() for k, v in batch.items()}
    delta = np.array([0.5, 0.5], np.float32)
    random_goals(batch, buf, p, rng, lambda s_, g_: reached(s_, g_, delta))
    swapped = np.any(batch["g"] != before["g"], axis=1)
    stored = {tuple(x) for x in buf.s[:n]}
    assert all(tuple(g) in stored for g in batch["g"][swapped])
    np.testing.assert_array_equal(batch["g"][~swapped], before["g"][~swapped])
    np.testing.assert_array_equal(batch["r_g"], reached(batch["s2"], batch["g"], delta))
    for k in ("s", "a", "r", "s2", "terminated"):
        np.testing.assert_array_equal(batch[k], before[k])
    # the stored trajectory's steps to g say nothing of a drawn goal
    np.testing.assert_array_equal(batch["reach_steps"], np.where(swapped, 0, 3))
    if p == 0.0:
        assert not swapped.any()
    if p == 1.0:
        assert swapped.all()  # no stored state equals the original goal (9, 9)


@settings(deadline=None, max_examples=30)
@given(capacity=st.integers(1, 40), sizes=st.lists(st.integers(1, 15), min_size=1, max_size=6),
       seed=st.integers(0, 2**32 - 1))
def test_terminal_states_are_the_stored_terminal_next_states_after_every_add(capacity, sizes, seed):
    """terminal_states() is s' of every stored transition that terminated, in slot order,
    also once the ring overwrites old transitions; asked twice between adds, the same."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity, 2)
    slots, nxt = [None] * capacity, 0  # the ring by hand: (s', terminated) per slot
    for T in (min(T, capacity) for T in sizes):
        s2 = rng.normal(size=(T, 2)).astype(np.float32)
        ends = rng.random(T) < 0.3
        buf.add(s2 - 1, np.zeros(T, int), np.zeros(T), np.zeros(T), s2, s2, ends)
        for x, end in zip(s2, ends):
            slots[nxt], nxt = (x, end), (nxt + 1) % capacity
        expect = np.array([x for slot in slots if slot is not None for x, end in [slot] if end],
                          np.float32).reshape(-1, 2)
        np.testing.assert_array_equal(buf.terminal_states(), expect)
        np.testing.assert_array_equal(buf.terminal_states(), expect)


@settings(deadline=None, max_examples=30)
@given(p=st.sampled_from([0.25, 1.0]), seed=st.integers(0, 2**32 - 1))
def test_terminal_goals_are_stored_terminal_states_reached_at_termination(p, seed):
    """With probability p a goal becomes one of the stored terminal states, with r_g = 1
    exactly where the transition terminated (the one absorbing state, whichever terminal
    state is met); every other field and goal is kept; before any terminal state is
    stored the batch is left as it was."""
    rng = np.random.default_rng(seed)
    n = 200
    buf, s = goal_buffer(rng, 400, n)
    batch = buf.sample(64, rng)
    before = {k: v.copy() for k, v in batch.items()}
    terminal_goals(batch, buf, 1.0, rng)
    for k in before:
        np.testing.assert_array_equal(batch[k], before[k])
    ends = rng.random(n) < 0.2
    buf.add(s, np.zeros(n, int), np.ones(n), np.zeros(n), s + 0.1, np.full((n, 2), 9.0), ends)
    batch = buf.sample(256, rng)
    before = {k: v.copy() for k, v in batch.items()}
    terminal_goals(batch, buf, p, rng)
    swapped = np.any(batch["g"] != before["g"], axis=1)
    terminal = {tuple(x) for x in (s + 0.1)[ends]}
    assert all(tuple(g) in terminal for g in batch["g"][swapped])
    np.testing.assert_array_equal(batch["g"][~swapped], before["g"][~swapped])
    np.testing.assert_array_equal(batch["r_g"][swapped], batch["terminated"][swapped])
    np.testing.assert_array_equal(batch["terminal_goal"], swapped)  # for Eq. 5 on them
    np.testing.assert_array_equal(batch["reach_steps"], np.where(swapped, 0, before["reach_steps"]))
    np.testing.assert_array_equal(batch["r_g"][~swapped], before["r_g"][~swapped])
    for k in ("s", "a", "r", "s2", "terminated"):
        np.testing.assert_array_equal(batch[k], before[k])
    assert swapped.all() if p == 1.0 else 0 < swapped.sum() < len(swapped)
    if p == 1.0:  # some rows terminated (all 256 not: 0.9^256), and they reach their goals
        assert batch["r_g"].any()


def test_trajectory_pairs_are_k_steps_apart_on_one_trajectory_also_across_the_ring():
    """Three trajectories, the buffer wrapped: a pair is always k stored steps apart on
    one trajectory (never across a reset), and every such pair can be drawn."""
    buf = ReplayBuffer(50, 1)
    trajectories = [np.arange(0, 31), np.arange(100, 121), np.arange(200, 226)]  # 30 + 20 + 25 steps
    for t in trajectories:
        s = t.astype(np.float32)[:, None]
        buf.add(s[:-1], np.zeros(len(t) - 1, int), np.zeros(len(t) - 1), np.zeros(len(t) - 1),
                s[1:], s[1:], np.zeros(len(t) - 1, bool))
    assert len(buf) == 50 and buf.next != 0  # the first trajectory was partly overwritten
    for k in (1, 5, 19, 24):
        ij = trajectory_pairs(buf, [k], 1000, np.random.default_rng(k))[k]
        a, b = buf.s[ij[:, 0], 0], buf.s[ij[:, 1], 0]
        assert len(ij) and np.all(b - a == k) and np.all(a // 100 == b // 100)
        # stored: the last 20 steps of trajectory 2 ... every stored start that has k steps after it
        stored = {int(x) for x in buf.s[:50, 0]}
        expected = {x for x in stored if x + k in stored and x // 100 == (x + k) // 100}
        assert {int(x) for x in a} == expected
    assert len(trajectory_pairs(buf, [30], 10, np.random.default_rng(0))[30]) == 0


def test_farthest_points_cover_the_set_and_keep_an_isolated_point():
    """Farthest-point sampling keeps a lone far state that uniform sampling of the same
    size would almost always miss, picks distinct points, and its cover radius is at most
    twice the best possible (the greedy 2-approximation)."""
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(2000, 2))
    points = np.vstack([cloud, [[50.0, 50.0]]])
    chosen = farthest_points(points, 20, np.array([1.0, 1.0]), np.random.default_rng(1))
    assert len({tuple(p) for p in chosen}) == 20
    assert any(np.all(p == [50.0, 50.0]) for p in chosen)
    scale = np.array([2.0, 0.5])
    chosen = farthest_points(cloud, 30, scale, np.random.default_rng(2))
    radius = lambda c: np.max(np.min(np.linalg.norm((cloud[:, None] - c[None]) / scale, axis=2), axis=1))
    best_random = min(radius(cloud[rng.choice(2000, 30, replace=False)]) for _ in range(20))
    assert radius(chosen) <= best_random


# ---- n-step rows (beyond the paper) ----------------------------------------------------------

def walked_row(order, buf, i, g, n, gamma, terminal_goal):
    """One row of `n_step` by a plain walk over the stored transitions in time order
    (`order`: slots, oldest first), from slot i with goal g: (r, s2, r_g, terminated, m)."""
    p = order.index(i)
    r, m = 0.0, 0
    for k in range(n):
        if p + k >= len(order):
            break
        j = order[p + k]
        if k > 0 and not np.array_equal(buf.s[j], buf.s2[order[p + k - 1]]):
            break  # a reset: the trajectory is broken
        r += gamma ** k * float(buf.r[j])
        m = k + 1
        hit = bool(buf.terminated[j]) if terminal_goal else bool(reached(buf.s2[j], g, HALF))
        if hit or buf.terminated[j]:
            break
    j = order[p + m - 1]
    return r, buf.s2[j], float(hit), bool(buf.terminated[j]), m


HALF = np.full(2, 0.5, np.float32)  # on integer states the reach test is equality


@settings(deadline=None, max_examples=60)
@given(capacity=st.integers(4, 30), n=st.integers(1, 6), seed=st.integers(0, 2**32 - 1),
       episodes=st.lists(st.integers(1, 12), min_size=1, max_size=6))
def test_n_step_rows_are_the_walk_along_the_stored_trajectory(capacity, n, seed, episodes):
    """`n_step` against a plain walk: every row carried along its own stored trajectory,
    across the ring's wrap, stopping at g reached (for terminal-goal rows, at termination),
    at termination, at a reset and at the newest stored transition; r the discounted
    external return of the steps taken, s2 the state after them."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity, 2)
    for T in episodes:  # random walks on a 3 x 3 integer grid, one reset per episode
        states = np.cumsum(rng.integers(-1, 2, size=(T + 1, 2)), axis=0).clip(-1, 1)
        states = states.astype(np.float32) + (0 if rng.random() < 0.5 else 0.25)
        terminated = np.zeros(T, bool)
        terminated[-1] = rng.random() < 0.3
        T = min(T, capacity)
        buf.add(states[:T], rng.integers(2, size=T), rng.normal(size=T), np.zeros(T),
                states[1:T + 1], np.zeros((T, 2)), terminated[-T:])
    batch = buf.sample(64, rng)
    batch["g"] = rng.integers(-1, 2, size=(64, 2)).astype(np.float32)
    batch["r_g"] = reached(batch["s2"], batch["g"], HALF).astype(np.float32)
    batch["terminal_goal"] = rng.random(64) < 0.3
    batch["r_g"][batch["terminal_goal"]] = batch["terminated"][batch["terminal_goal"]]
    order = [int(x) for x in (buf.next - buf.size + np.arange(buf.size)) % capacity]
    before = {key: value.copy() for key, value in batch.items()}
    n_step(batch, buf, n, 0.9, lambda s, g: reached(s, g, HALF))
    for row in range(64):
        r, s2, r_g, term, m = walked_row(order, buf, int(before["idx"][row]), before["g"][row],
                                         n, 0.9, before["terminal_goal"][row])
        assert batch["steps"][row] == m
        assert batch["r"][row] == pytest.approx(r, rel=1e-5, abs=1e-5)
        np.testing.assert_array_equal(batch["s2"][row], s2)
        assert (batch["r_g"][row], batch["terminated"][row]) == (r_g, term)
    for key in ("s", "a", "g", "idx", "terminal_goal"):  # the row's start and goal stay
        np.testing.assert_array_equal(batch[key], before[key], err_msg=key)
    if n == 1:
        for key in ("r", "s2", "r_g", "terminated"):
            np.testing.assert_array_equal(batch[key], before[key], err_msg=key)


@settings(deadline=None, max_examples=50)
@given(seed=st.integers(0, 2**32 - 1), max_k=st.integers(1, 12), n=st.integers(1, 300))
def test_reached_rows_are_the_drawn_rows_that_reached_their_goal_within_k(seed, max_k, n):
    """The policy head's rows: of n rows drawn as `sample` draws them, exactly those with
    1 <= reach_steps <= max_k, their s, g and a as stored."""
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(50, 2)
    k = rng.integers(0, 15, size=50)
    buf.add(rng.normal(size=(50, 2)), rng.integers(3, size=50), np.zeros(50), np.zeros(50),
            rng.normal(size=(50, 2)), rng.normal(size=(50, 2)), np.zeros(50, bool), k)
    idx = buf.sample(n, np.random.default_rng(seed))["idx"]
    got = reached_rows(buf, n, max_k, np.random.default_rng(seed))
    keep = idx[(k[idx] >= 1) & (k[idx] <= max_k)]
    assert set(got) == {"s", "g", "a"}
    np.testing.assert_array_equal(got["s"], buf.s[keep])
    np.testing.assert_array_equal(got["g"], buf.g[keep])
    np.testing.assert_array_equal(got["a"], buf.a[keep])
