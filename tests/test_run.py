"""Smoke test of run.py: a --quick run writes every promised file with the right content,
saved agents plan again without retraining, a seed is deterministic, and bad input gets
a one-line error with exit code 2."""
import argparse
import csv
import json
import os
import pathlib
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, replace

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, strategies as st

import planner
import run
from gcplan import Agent
from planner import Planner, plan_episode
from rounding import same_shape_forward_rows

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args):
    return subprocess.run([sys.executable, os.path.join(ROOT, "run.py"), *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def quick_settings():
    """The settings of `python run.py cartpole --quick`."""
    return {**run.PRESETS["cartpole"], **run.QUICK}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    proc = _run("cartpole", "--quick", "--bias", "--ablation", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_quick_run_writes_metrics_config_figures_summary(quick_run):
    out, proc = quick_run
    s = quick_settings()
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and set(rows[0]) == {"seed", "method", "step", "metric", "value"}
    seen = {(int(r["seed"]), r["method"], int(r["step"]), r["metric"]) for r in rows}
    steps = range(s["eval_every"], s["steps"] + 1, s["eval_every"])
    for seed in range(s["seeds"]):
        for step in steps:
            assert (seed, "dqn", step, "external_return") in seen
            for method in ("planner", "planner_noclip"):
                for metric in ("gc_return", "external_return", "gc_value_true", "gc_value_est",
                               "ext_value_true", "ext_value_est", "calib_rank"):
                    assert (seed, method, step, metric) in seen
    # Terminal states met in training: a count that never decreases and never exceeds the
    # steps taken; CartPole's pole falls within 600 steps of a near-random policy.
    for seed in range(s["seeds"]):
        for method in ("planner", "dqn", "planner_noclip"):
            counts = [float(r["value"]) for r in rows if int(r["seed"]) == seed and
                      r["method"] == method and r["metric"] == "train_terminations"]
            assert len(counts) == len(steps) and counts == sorted(counts) and counts[0] > 0
            assert all(c == int(c) and c <= step for c, step in zip(counts, steps))
    for r in rows:
        assert np.isfinite(float(r["value"]))
        if r["metric"] == "external_return":  # CartPole: +1 per step, at most 500
            assert 1 <= float(r["value"]) <= 500
        if r["metric"] in ("gc_return", "gc_value_true"):
            assert 0 <= float(r["value"]) < 1
    config = json.loads((out / "config.json").read_text())
    assert config["seeds"] == list(range(s["seeds"]))
    assert config["settings"]["steps"] == s["steps"] and config["settings"]["bias"] is True
    assert {"python", "numpy", "gymnasium"} <= set(config["versions"])
    assert config["interrupted"] is False and config["wall_seconds"] > 0
    for name in ("gc_return.png", "external_return.png", "bias_gc.png", "bias_external.png",
                 "exploration.png", "ablation_return.png", "ablation_value.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = (out / "summary.md").read_text()
    for method in ("planner", "dqn", "planner_noclip"):
        assert f"| {method} | external_return | {s['steps']} |" in summary
    assert "| dqn | external_return" in proc.stdout


def test_ablation_evaluates_every_planner_on_the_same_agent_and_episodes(quick_run):
    out, _ = quick_run
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    value = {(r["seed"], r["method"], r["step"], r["metric"]): float(r["value"]) for r in rows}
    keys = [k for k in value if k[1] == "planner" and k[3] == "external_return"]
    assert keys
    for seed, _, step, _ in keys:
        for variant in run.PLANNERS:
            for metric in ("external_return", "ext_value_true", "ext_value_est",
                           "plan_converged", "plan_seconds"):
                assert (seed, f"planner:{variant}", step, metric) in value
        # `planner` is the default variant: the same waypoints and episode seeds give the
        # same numbers.
        default = f"planner:{run.Experiment.planner}"
        for metric in ("external_return", "ext_value_true", "ext_value_est"):
            assert value[(seed, default, step, metric)] == value[(seed, "planner", step, metric)]
        # CartPole's rewards are all 1, so with bounds no plan is worth more than 1/(1-gamma).
        assert value[(seed, "planner:bounds", step, "ext_value_est")] <= 100 + 1e-3



def test_saved_agent_plans_again_without_retraining(quick_run):
    out, _ = quick_run
    agent, arrays = Agent.load(out / "seed0_planner.npz")
    assert agent.cfg.hidden == tuple(run.QUICK["hidden"])
    planner = Planner(agent, arrays["waypoints"], reward_range=(1.0, 1.0))
    assert planner.v.shape == (len(arrays["waypoints"]),)
    total, discounted, estimate = plan_episode(gym.make("CartPole-v1"), planner, 0)
    assert 1 <= total <= 500 and 0 < discounted <= total and np.isfinite(estimate)


def test_run_seed_is_deterministic(tmp_path):
    s = replace(run.Experiment(), **{**quick_settings(), "steps": 200, "eval_every": 100})
    spec = {"settings": asdict(s), "seed": 3, "out": str(tmp_path)}
    measured = lambda rows: [r for r in rows if r["metric"] != "plan_seconds"]  # wall time
    first, second = measured(run.run_seed(spec)), measured(run.run_seed(spec))
    assert first == second and len(first) > 0


def test_with_average_rate_planner_is_evaluated_and_saved_with_its_average(tmp_path, monkeypatch):
    """--average-rate: every evaluation of `planner` reads the Polyak averages of its
    weights, and the agent saved for `replan` holds them; DQN has none."""
    s = replace(run.Experiment(), **{**quick_settings(), "steps": 200, "eval_every": 100,
                                    "average_rate": 0.5})
    seen, evaluate = [], run.evaluate

    def spy(method, agent, *args):
        average = None if agent.average is None else agent.average[0].copy()
        seen.append((method, agent.params.copy(), average))
        return evaluate(method, agent, *args)

    monkeypatch.setattr(run, "evaluate", spy)
    for method in ("planner", "dqn"):
        run.run_method({"settings": asdict(s), "seed": 0, "method": method, "out": str(tmp_path)})
    assert [m for m, _, _ in seen] == ["planner", "planner", "dqn", "dqn"]
    for method, params, average in seen:
        if method == "dqn":
            assert average is None
        else:
            np.testing.assert_array_equal(params, average)
    saved, _ = Agent.load(tmp_path / "seed0_planner.npz")
    np.testing.assert_array_equal(saved.params, seen[1][1])


def test_the_shared_preplan_skips_the_pairs_no_variant_can_select(monkeypatch):
    """The evaluation's one pre-plan runs R, Q', R' only on the pairs that can be selected
    when every variant evaluated has the same cut-off (this project's default: only the
    default planner), on every pair when one has none (the paper's training: the paper's
    planner, too), and either way measures what the all-pairs pre-plan measures. The
    arithmetic is the all-pairs one in both (`same_shape_forward_rows`: the rounding of
    the gathered rows is tests/test_planner.py's), so the metrics must be equal."""
    from gcplan import goal_episode, goal_scale
    from replay import ReplayBuffer

    real, calls = run.pair_values, []
    monkeypatch.setattr(planner, "_forward_rows", same_shape_forward_rows)  # the logic alone

    def evaluate(s, agent, buffer, delta, all_pairs):
        def recorded(*args, cutoff=None, **kw):
            out = real(*args, cutoff=None if all_pairs else cutoff, **kw)
            calls.append((cutoff, out.get("usable")))
            return out
        monkeypatch.setattr(run, "pair_values", recorded)
        results, _ = run.evaluate("planner", agent, buffer, gym.make("CartPole-v1"), delta, s,
                                  np.random.default_rng(1))
        return {name: {m: v for m, v in metrics.items() if m != "plan_seconds"}
                for name, metrics in results.items()}

    default = replace(run.Experiment(), **quick_settings())
    paper_training = replace(default, **{k: v for k, v in run.PAPER.items() if k != "planner"})
    for s, cutoff in ((default, 0.99 ** run.PLANNERS[default.planner].max_segment),
                     (paper_training, None)):
        env, rng = gym.make("CartPole-v1"), np.random.default_rng(0)
        cfg = run.make_config(s, "planner")
        agent, buffer = Agent(4, 2, cfg, rng), ReplayBuffer(10_000, 4)
        delta = goal_scale(env, rng, cfg.delta_steps)
        while len(buffer) < 2000:  # trained enough that some pairs are usable, some not
            goal_episode(env, agent, buffer, delta, rng)
        calls.clear()
        assert evaluate(s, agent, buffer, delta, False) == evaluate(s, agent, buffer, delta, True)
        assert calls[0][0] == cutoff
        if cutoff is not None:
            assert 0.05 < calls[0][1].mean() < 0.95


def test_a_planner_refuses_a_preplan_of_another_cut_off():
    """A pre-plan made with the cut-off k_max = 3 serves a planner with that cut-off; one
    that would read pairs it lacks (no cut-off, or the looser k_max = 20) is refused."""
    from gcplan import AgentConfig
    from planner import PlanConfig, pair_values, usable_pairs

    rng = np.random.default_rng(0)
    agent = Agent(4, 2, AgentConfig(hidden=(16, 16)), rng)
    W = rng.standard_normal((20, 4)).astype(np.float32)
    preplan = pair_values(agent, W, W)
    preplan["V"] = rng.uniform(0.5, 0.99, (20, 20)).astype(np.float32)  # some pairs usable
    preplan["usable"] = usable = usable_pairs(preplan["V"] >= 0.99 ** 3)
    for k in ("R", "V_target", "R_target"):
        preplan[k][~usable] = np.nan
    assert 0 < usable.mean() < 1
    Planner(agent, W, (1.0, 1.0), PlanConfig(bounds=True, max_segment=3), preplanned=preplan)
    for plan in (PlanConfig(), PlanConfig(bounds=True, max_segment=20)):
        with pytest.raises(ValueError, match="another cut-off"):
            Planner(agent, W, (1.0, 1.0), plan, preplanned=preplan)


def test_terminal_waypoints_join_w_absorbing_for_planner_alone(monkeypatch, tmp_path):
    """--terminal-waypoints 5: `planner`'s W is the uniform waypoints it had without the
    option, then 5 distinct terminal states of the buffer, marked terminal for every
    planner it builds, and saved with the agent; the start states are unchanged; the
    paper's setting plans on W alone. --terminal-goals 1: every minibatch goal of
    `planner`'s updates is a stored terminal state, once one is stored.
    --reward-from-values: `planner` plans with R from V, the paper's setting without."""
    from gcplan import goal_episode, goal_scale
    from replay import ReplayBuffer

    s = replace(run.Experiment(), **quick_settings(), terminal_waypoints=5, terminal_goals=1.0,
                reward_from_values=True)
    assert run.beyond_paper(s) and run.make_config(s, "planner_paper").terminal_goals == 0.0
    env, rng = gym.make("CartPole-v1"), np.random.default_rng(0)
    agent, buffer = Agent(4, 2, run.make_config(s, "planner"), rng), ReplayBuffer(10_000, 4)
    delta = goal_scale(env, rng, agent.cfg.delta_steps)
    goals = []
    real_update = agent.update
    monkeypatch.setattr(agent, "update", lambda batch: (goals.append(batch["g"].copy()),
                                                        real_update(batch))[1])
    while len(buffer.terminal_states()) < 8:
        goal_episode(env, agent, buffer, delta, rng)
    ends = {tuple(x) for x in buffer.terminal_states()}
    assert all(tuple(g) in ends for batch in goals[-20:] for g in batch)
    built, starts = [], []
    real_make, real_episode = run.make_planner, run.plan_episode
    monkeypatch.setattr(run, "make_planner", lambda *a, **kw: (built.append((kw["terminal"], a[3])),
                                                               real_make(*a, **kw))[1])
    monkeypatch.setattr(run, "plan_episode", lambda env_, p, seed: (starts.append(seed),
                                                                    real_episode(env_, p, seed))[1])
    plans = {}
    without = replace(s, terminal_waypoints=0, reward_from_values=False)
    for name, exp in (("with", s), ("without", without)):
        for method in ("planner", "planner_paper"):
            built.clear(), starts.clear()
            _, plans[name, method] = run.evaluate(method, agent, buffer, env, delta, exp,
                                                  np.random.default_rng(1))
            plans[name, method].update(built=list(built), starts=list(starts))
    W, terminal = plans["with", "planner"]["waypoints"], plans["with", "planner"]["terminal"]
    plain = plans["without", "planner"]["waypoints"]
    assert terminal.sum() == 5 and np.all(terminal[-5:]) and len(W) == len(plain) + 5
    np.testing.assert_array_equal(W[:-5], plain)
    assert len({tuple(w) for w in W[-5:]}) == 5 and all(tuple(w) in ends for w in W[-5:])
    assert all(np.array_equal(t, terminal) and plan.reward_from_values
               for t, plan in plans["with", "planner"]["built"])
    assert not plans["with", "planner_paper"]["terminal"].any()
    assert not any(plan.reward_from_values for _, plan in plans["with", "planner_paper"]["built"])
    assert plans["with", "planner"]["starts"] == plans["without", "planner"]["starts"]
    # Saved as the run saves it, replan plans as the run did; an agent saved before these
    # options (no mask, no flag) plans on W alone with the R-network.
    arrays = dict(delta=delta, reward_range=buffer.reward_range())
    saved = {k: plans["with", "planner"][k] for k in ("waypoints", "terminal", "reward_from_values")}
    agent.save(tmp_path / "new.npz", **saved, **arrays)
    agent.save(tmp_path / "old.npz", waypoints=W, **arrays)
    for name, want_terminal, want_rv in (("new", terminal, True), ("old", None, False)):
        built.clear()
        run._check_agent(str(tmp_path / f"{name}.npz"), env)
        run.replan_one((str(tmp_path / f"{name}.npz"), "CartPole-v1", run.Experiment.planner, 1))
        (got_terminal, plan), = built
        assert plan.reward_from_values == want_rv
        assert (got_terminal is None) if want_terminal is None else np.array_equal(got_terminal, terminal)
    agent.save(tmp_path / "bad.npz", waypoints=W, terminal=terminal[:-1], **arrays)
    with pytest.raises(ValueError, match="the saved terminal mask must mark each of the"):
        run._check_agent(str(tmp_path / "bad.npz"), env)


def test_an_ensemble_is_beyond_the_paper_and_leaves_the_baselines_alone():
    """--critics 3: `planner` trains three members; the paper's setting and DQN keep one."""
    s = replace(run.Experiment(), critics=3)
    assert run.beyond_paper(s) and "planner_paper" in run.methods_of(s)
    assert [run.make_config(s, m).critics for m in ("planner", "planner_paper", "dqn")] == [3, 1, 1]


@pytest.mark.parametrize("flags, field, value, paper", [
    (["--clip-target"], "clip_target", True, False),
    (["--act-on-target"], "act_on_target", True, False),
    (["--batch-size", "128"], "batch_size", 128, 32),
    (["--distance-bins", "40"], "distance_bins", 40, 0),
    (["--terminal-goals", "0.25"], "terminal_goals", 0.25, 0.0),
    (["--terminal-goals", "0.25", "--unclipped-terminal-goals"], "unclipped_terminal_goals", True,
     False),
    (["--unclipped-r"], "unclipped_r", True, False),
    (["--next-state-model"], "next_state_model", 1, 0),  # alone: one step ahead
    (["--next-state-model", "4"], "next_state_model", 4, 0),
    (["--average-rate", "0.01"], "average_rate", 0.01, 0.0),
    (["--policy-head", "3"], "policy_head", 3, 0)])
def test_learner_options_reach_planner_alone(tmp_path, flags, field, value, paper):
    """--clip-target, --act-on-target, --batch-size, --distance-bins, --terminal-goals,
    --unclipped-r, --next-state-model, --average-rate and --policy-head:
    beyond the paper, so the paper's
    setting is trained beside; only `planner`'s AgentConfig has them, the paper's and
    DQN's keep the paper's value."""
    s, _, _ = run.parse_settings(["cartpole", *flags, "--out", str(tmp_path / "run")])
    assert getattr(s, field) == value and run.beyond_paper(s) and "planner_paper" in run.methods_of(s)
    assert [getattr(run.make_config(s, m), field) for m in ("planner", "planner_paper", "dqn")] \
        == [value, paper, paper]


@pytest.mark.parametrize("args, planner_rate", [
    (["cartpole"], 0.001), (["cartpole", "--average-rate", "0"], 0.0),
    (["cartpole", "--paper"], 0.0), (["mountaincar"], 0.0)])
def test_cartpole_evaluates_planner_on_its_weights_average_by_default(tmp_path, args, planner_rate):
    """CartPole's default `planner` is evaluated on the Polyak average of its weights at
    rate 0.001 (RESULTS.md); `--average-rate 0`, the paper's setting and MountainCar's
    preset evaluate the trained weights, and the paper's agent and DQN never average."""
    s, _, _ = run.parse_settings([*args, "--out", str(tmp_path / "run")])
    rates = [run.make_config(s, m).average_rate for m in ("planner", "planner_paper", "dqn")]
    assert rates == [planner_rate, 0.0, 0.0]


@pytest.mark.parametrize("flag", ["--relative-goals", "--hindsight-bound"])
def test_learner_fixes_hold_for_both_goal_conditioned_settings(tmp_path, flag):
    """--relative-goals (input handling) and --hindsight-bound (the learner's target) are
    not settings of the paper's: the paper's agent gets them too, so either alone trains
    no planner_paper; DQN has no goal to read or reach."""
    exp, _, _ = run.parse_settings(["cartpole", "--paper", flag, "--out", str(tmp_path)])
    assert not run.beyond_paper(exp) and run.methods_of(exp) == ["planner", "dqn"]
    both = replace(exp, goals="frontier")
    name = flag[2:].replace("-", "_")
    assert [getattr(run.make_config(both, m), name) for m in ("planner", "planner_paper", "dqn")] \
        == [True, True, False]


@pytest.mark.parametrize("args, message", [
    (["pendulum"], "unknown environment 'pendulum'; choose from cartpole, mountaincar or a "
                   "registered gymnasium id with a Box observation and Discrete actions (e.g. "
                   "CartPole-v0, CartPole-v1, MountainCar-v0, Acrobot-v1) (or bench, replan)"),
    (["Pendulum-v1"], "Pendulum-v1 has the action space Box(-2.0, 2.0, (1,), float32); "
                      "run.py needs Discrete actions"),
    (["cartpole", "--steps", "0"], "--steps must be positive"),
    (["cartpole", "--seeds", "-1"], "give a count (5), a range (5-9) or a list (3,7) of distinct seeds, got '-1'"),
    (["cartpole", "--seeds", "0"], "got '0'"),
    (["cartpole", "--seeds", "9-5"], "got '9-5'"),
    (["cartpole", "--seeds", "3,3"], "got '3,3'"),
    (["cartpole", "--out", ""], "--out must name a folder"),
    (["cartpole", "--waypoints", "0"], "--waypoints must be positive"),
    (["cartpole", "--average-rate", "1.5"], "--average-rate must lie in [0, 1], got 1.5"),
    (["cartpole", "--steps", "100", "--eval-every", "200"], "--eval-every (200) is larger than --steps (100)"),
    (["cartpole", "--steps", "ten"], "invalid int value"),
    (["cartpole", "--critics", "0"], "--critics must be positive, got 0"),
    (["cartpole", "--batch-size", "0"], "--batch-size must be positive, got 0"),
    (["cartpole", "--distance-bins", "1"], "--distance-bins must be 0 or at least 2, got 1"),
    (["cartpole", "--terminal-goals", "1.5"], "--terminal-goals must lie in [0, 1]"),
    (["cartpole", "--unclipped-terminal-goals"], "--unclipped-terminal-goals needs --terminal-goals P > 0"),
    (["cartpole", "--reward-from-values"], "--reward-from-values needs --terminal-waypoints M > 0"),
    (["mountaincar", "--exact", "--terminal-waypoints", "5"], "with --terminal-waypoints W holds it already"),
    (["Acrobot-v1", "--exact"], "--exact needs MountainCar or CartPole (their exact references)"),
    (["cartpole", "--terminal-waypoints", "-1"], "--terminal-waypoints and --jobs must not be negative"),
    (["cartpole", "--distance-bins", "40", "--clip-target"], "--clip-target clips a scalar y_Q"),
    (["cartpole", "--distance-bins", "40", "--hindsight-bound"], "--hindsight-bound raises a scalar y_Q"),
    (["cartpole", "--policy-head", "-1"], "--policy-head must be 0 (off) or a window K >= 1"),
    (["cartpole", "--policy-head", "3", "--next-state-model"], "two rules for pi_g"),
    (["cartpole", "--next-state-model", "-1"], "--next-state-model must be 0 (off) or k >= 1"),
    (["cartpole", "--policy-head", "3", "--distance-bins", "40"], "not with --distance-bins"),
    (["cartpole", "--out", "/proc/not-here"], "is not writable"),
])
def test_bad_input_is_a_one_line_error(args, message):
    proc = _run(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("run.py: error: ") and message in lines[0]


def test_scheduler_without_dask_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed
    with pytest.raises(SystemExit) as e:
        run.parse_settings(["cartpole", "--scheduler", "tcp://host:8786", "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and not (tmp_path / "x").exists()
    assert capsys.readouterr().err == "run.py: error: --scheduler needs Dask: pip install distributed\n"


def test_a_used_run_folder_is_refused(quick_run):
    """A second run into a finished run's folder would overwrite part of it and leave the
    rest: it is refused, and nothing in the folder changes."""
    out, _ = quick_run
    files = lambda: {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    before = files()
    proc = _run("cartpole", "--quick", "--seeds", "1", "--out", str(out))
    assert proc.returncode == 2
    assert proc.stderr == f"run.py: error: output folder {str(out)!r} is not empty: give a new one with --out\n"
    assert files() == before


def test_default_run_folders_never_collide(tmp_path, monkeypatch):
    """Runs started in the same second get folders of their own; an empty folder given
    with --out is used."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(run.time, "strftime", lambda fmt, *t: "20260101-000000")
    outs = [run.parse_settings(["cartpole"])[1] for _ in range(3)]
    assert outs == [os.path.join("runs", "cartpole", "20260101-000000" + x) for x in ("", "-2", "-3")]
    assert all(os.path.isdir(o) and not os.listdir(o) for o in outs)
    (tmp_path / "empty").mkdir()
    assert run.parse_settings(["cartpole", "--out", "empty"])[1] == "empty"


@given(st.integers(1, 10_000), st.integers(0, 10_000), st.integers(0, 300),
       st.lists(st.integers(0, 10_000), min_size=2, max_size=8, unique=True))
def test_seeds_are_a_count_a_range_or_a_list(count, first, extra, listed):
    assert run._seeds(str(count)) == tuple(range(count))
    assert run._seeds(f"{first}-{first + extra}") == tuple(range(first, first + extra + 1))
    assert run._seeds(",".join(map(str, listed))) == tuple(listed)
    for bad in (f"{first + extra + 1}-{first}", f"{listed[0]},{listed[0]}", f"-{count}", "0",
                f"{count}.5", f"{first},"):
        with pytest.raises(argparse.ArgumentTypeError):
            run._seeds(bad)


def test_another_gymnasium_env_runs_with_the_seeds_given(tmp_path):
    """Acrobot-v1 (Box observation, 3 discrete actions, rewards -1 and 0) runs with the
    paper's defaults; metrics.csv and config.json hold the seed numbers asked for."""
    out = tmp_path / "acrobot"
    proc = _run("Acrobot-v1", "--quick", "--seeds", "3,7", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {(int(r["seed"]), r["method"]) for r in rows} == {
        (seed, m) for seed in (3, 7) for m in ("planner", "planner:paper", "dqn")}
    returns = [float(r["value"]) for r in rows if r["metric"] == "external_return"]
    assert returns and all(-500 <= x <= 0 for x in returns)
    config = json.loads((out / "config.json").read_text())
    assert config["seeds"] == [3, 7] and config["settings"]["env"] == "Acrobot-v1"
    agent, _ = Agent.load(out / "seed7_planner.npz")
    assert agent.Q.online.sizes[-1] == 3
    assert "Acrobot-v1: 2 seeds" in (out / "summary.md").read_text()


def test_progress_names_the_method_of_every_number():
    rows = [dict(seed=4, method=m, step=300, metric=k, value=v) for m, k, v in (
        ("planner", "external_return", 16.5), ("planner", "gc_return", 0.0098),
        ("planner", "plan_seconds", 2.0), ("planner:paper", "external_return", 40.0))]
    assert run.progress_line(rows, minutes=2.04) == (
        "seed 4  planner        step     300  planner external_return 16.5 gc_return 0.0098; "
        "planner:paper external_return 40  (2.0 min)")


def test_the_jobs_rows_merge_into_metrics_csv_leaving_out_a_cut_line(tmp_path):
    """Each job appends its rows to its own CSV; metrics.csv is their merge, without a
    last line that a kill cut short, and grows as jobs append more."""
    rows = lambda seed, step: [dict(seed=seed, method="dqn", step=step, metric="external_return",
                                    value=step / 10)]
    run.append_rows(run.job_csv(tmp_path, 0, "dqn"), rows(0, 100))
    run.append_rows(run.job_csv(tmp_path, 1, "dqn"), rows(1, 100))
    with open(run.job_csv(tmp_path, 1, "dqn"), "a") as f:
        f.write("1,dqn,200,external_ret")  # a kill in the middle of a write
    run.merge_rows(tmp_path)
    assert run.read_metrics(tmp_path / "metrics.csv") == {
        ("dqn", "external_return"): {0: ([100], [10.0]), 1: ([100], [10.0])}}
    run.append_rows(run.job_csv(tmp_path, 0, "dqn"), rows(0, 200))
    run.merge_rows(tmp_path)
    assert run.read_metrics(tmp_path / "metrics.csv")[("dqn", "external_return")][0] == (
        [100, 200], [10.0, 20.0])


_STARTED = []  # the long runs a test started, killed with their workers if it failed


@pytest.fixture(autouse=True)
def _end_started_runs():
    """A failed test (e.g. a timeout) leaves no long run behind training on the cores."""
    yield
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is not None:  # ended (its workers end with it): its pid may be reused
            continue
        for pid in _descendants(proc.pid) + [proc.pid]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait()


def _as_a_shell_starts_it():
    """A background job of an interactive shell: SIGINT ignored, SIGHUP as by default
    (even when the tests themselves run under nohup, which a run then rightly obeys)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


def _start(out, *args):
    """A long run in a real process, started as a shell would start it in the background
    (ignoring SIGINT), which Ctrl-C must still interrupt."""
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "run.py"), "cartpole", "--quick",
                             "--steps", "100000", "--out", str(out), *args],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_a_shell_starts_it)
    _STARTED.append(proc)
    return proc


def _wait_for(path, lines=1):
    """Until path has `lines` lines: an event, with a deadline generous enough for a busy
    machine (the run's first evaluation takes seconds on a quiet one)."""
    deadline = time.time() + 300
    while not (path.exists() and len(path.read_text().splitlines()) >= lines):
        assert time.time() < deadline, f"no {path} with {lines} lines"
        time.sleep(0.1)


def _wait_for_rows(out):
    """Until the first evaluation of seed 0's `planner` job is in its CSV."""
    _wait_for(pathlib.Path(run.job_csv(out, 0, "planner")), 2)


def _descendants(pid):
    """The processes below pid, from Linux's /proc."""
    children = {}
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            ppid = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d))
    found, todo = [], [pid]
    while todo:
        found += children.get(todo[-1], [])
        todo = todo[:-1] + children.get(todo[-1], [])
    return found


def _alive(pid):
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _all_end_within(pids, seconds):
    deadline = time.time() + seconds
    while any(map(_alive, pids)) and time.time() < deadline:
        time.sleep(0.1)
    return not any(map(_alive, pids))


WORKERS_END = 60  # seconds for the workers to end: they check their parent every 0.5 s,
# and a worker left running would train for minutes more

needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads Linux's /proc")


@needs_proc
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_an_interrupted_run_keeps_what_it_measured(tmp_path, sig):
    """Stopped (kill, Ctrl-C even from a shell that started it ignoring SIGINT, a closed
    terminal) once rows exist: the run ends its workers, marks config.json interrupted and
    still writes the summary and figures from the rows measured; exit code 128 + signal."""
    out = tmp_path / "run"
    proc = _start(out, "--eval-every", "100", "--jobs", "2")
    _wait_for_rows(out)
    workers = _descendants(proc.pid)
    proc.send_signal(sig)
    assert proc.wait(timeout=60) == 128 + sig, proc.stderr.read()
    assert workers and _all_end_within(workers, WORKERS_END)
    assert "Traceback" not in proc.stderr.read()
    config = json.loads((out / "config.json").read_text())
    assert config["interrupted"] is True and config["failed"] == []
    assert len((out / "metrics.csv").read_text().splitlines()) > 1
    assert "interrupted" in (out / "summary.md").read_text()
    assert (out / "external_return.png").exists()


def test_a_second_ctrl_c_still_writes_what_was_measured(tmp_path):
    out = tmp_path / "run"
    proc = _start(out, "--eval-every", "100")
    _wait_for_rows(out)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.4)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert "Traceback" not in proc.stderr.read()
    assert json.loads((out / "config.json").read_text())["interrupted"] is True
    assert "interrupted" in (out / "summary.md").read_text()
    assert (out / "external_return.png").exists() and not (out / run.JOBS / "stop").exists()


def test_ctrl_c_before_the_first_evaluation_exits_130(tmp_path):
    out = tmp_path / "run"
    proc = _start(out, "--eval-every", "100000")
    _wait_for(out / "config.json")  # written as the jobs are submitted
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert "Traceback" not in proc.stderr.read()
    assert json.loads((out / "config.json").read_text())["interrupted"] is True


@needs_proc
def test_killing_the_main_process_ends_its_workers(tmp_path):
    """kill -9 (or a crash) of `python run.py`: no worker goes on training and rewriting
    the run's agents; every process of the run is soon gone (each checks its parent every 0.5 s)."""
    out = tmp_path / "run"
    proc = _start(out, "--eval-every", "100", "--jobs", "2")
    _wait_for_rows(out)
    workers = _descendants(proc.pid)
    proc.kill()
    proc.wait(timeout=10)
    assert len(workers) >= 2 and _all_end_within(workers, WORKERS_END)


def test_a_failed_job_fails_alone_with_its_traceback_logged(tmp_path, monkeypatch, capsys):
    """An exception in one (seed, method) job (here a non-finite loss) ends that job only:
    the others go on; errors.log holds its traceback, summary.md and config.json name it,
    and the exit code is 1. (In threads, so that the job can be poisoned in this process.)"""
    train = run.train_method

    def poisoned(method, s, seed, delta, out):
        if (seed, method) == (1, "planner"):
            raise FloatingPointError("non-finite loss at step 7")
        return train(method, s, seed, delta, out)
    monkeypatch.setattr(run, "train_method", poisoned)
    monkeypatch.setattr(run, "make_executor", lambda jobs, scheduler, threads: ThreadPoolExecutor(2))
    s = replace(run.Experiment(), **{**quick_settings(), "seeds": (0, 1), "steps": 300})
    assert run.run_experiment(s, str(tmp_path)) == 1
    with open(tmp_path / "metrics.csv", newline="") as f:
        measured = {(int(r["seed"]), r["method"]) for r in csv.DictReader(f)}
    assert measured == {(0, "planner"), (0, "planner_paper"), (1, "planner_paper"), (0, "dqn"),
                        (1, "dqn")}
    line = "seed 1 planner: FloatingPointError: non-finite loss at step 7"
    log = (tmp_path / "errors.log").read_text()
    assert log.startswith("seed 1 planner failed:\nTraceback") and "in poisoned" in log
    assert json.loads((tmp_path / "config.json").read_text())["failed"] == [line]
    assert f"- {line}\n" in (tmp_path / "summary.md").read_text()
    assert f"run.py: error: {line} (traceback in " in capsys.readouterr().err


# The paper's DP need not converge; plan_episodes reports it as plan_converged and builds its
# planners with warn=False. A warning from a worker thread would fail its job, and this test.
@pytest.mark.filterwarnings("error:waypoint DP .* did not converge:RuntimeWarning")
def test_a_run_on_a_dask_cluster_measures_what_a_local_run_does(quick_run):
    distributed = pytest.importorskip("distributed")
    local, _ = quick_run
    out = local.parent / "dask"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", dashboard_address=None) as cluster:
        proc = _run("cartpole", "--quick", "--bias", "--ablation", "--scheduler",
                    cluster.scheduler_address, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "seed 1  planner_noclip step     600  planner_noclip external_return" in proc.stdout

    def measured(folder):  # all but the wall times
        with open(folder / "metrics.csv", newline="") as f:
            return sorted(tuple(r.values()) for r in csv.DictReader(f) if r["metric"] != "plan_seconds")
    assert measured(out) == measured(local) and len(measured(out)) > 100
    assert json.loads((out / "config.json").read_text())["scheduler"] == cluster.scheduler_address
