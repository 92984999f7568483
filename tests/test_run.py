"""Smoke test of run.py: a --quick run writes every promised file with the right content,
saved agents plan again without retraining, a seed is deterministic, and bad input gets
a one-line error with exit code 2."""
import csv
import json
import os
import signal
import subprocess
import sys
from dataclasses import asdict, replace

import gymnasium as gym
import numpy as np
import pytest

import run
from gcplan import Agent
from planner import Planner, plan_episode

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
                for metric in run.METRICS:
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
        default = f"planner:{run.Settings.planner}"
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
    s = replace(run.Settings(), **{**quick_settings(), "steps": 200, "eval_every": 100})
    spec = {"settings": asdict(s), "seed": 3, "out": str(tmp_path)}
    measured = lambda rows: [r for r in rows if r["metric"] != "plan_seconds"]  # wall time
    first, second = measured(run.run_seed(spec)), measured(run.run_seed(spec))
    assert first == second and len(first) > 0


@pytest.mark.parametrize("args, message", [
    (["pendulum"], "unknown environment 'pendulum'; choose from cartpole, mountaincar (or bench, replan)"),
    (["cartpole", "--steps", "0"], "--steps must be positive"),
    (["cartpole", "--seeds", "-1"], "--seeds must be positive"),
    (["cartpole", "--waypoints", "0"], "--waypoints must be positive"),
    (["cartpole", "--steps", "100", "--eval-every", "200"], "--eval-every (200) is larger than --steps (100)"),
    (["cartpole", "--steps", "ten"], "invalid int value"),
    (["cartpole", "--out", "/proc/not-here"], "is not writable"),
])
def test_bad_input_is_a_one_line_error(args, message):
    proc = _run(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("run.py: error: ") and message in lines[0]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_run_keeps_what_it_measured(tmp_path, sig):
    """Stopped (kill, or Ctrl-C, even from a shell that started it ignoring SIGINT) once
    rows exist: the run ends the workers, marks config.json interrupted and still writes
    the summary and figures from the rows measured; exit code 130."""
    import time
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "run.py"), "cartpole", "--quick",
                             "--steps", "100000", "--eval-every", "100", "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    deadline = time.time() + 120
    while time.time() < deadline:
        if (out / "metrics.csv").exists() and len((out / "metrics.csv").read_text().splitlines()) > 1:
            break
        time.sleep(0.2)
    proc.send_signal(sig)
    assert proc.wait(timeout=60) == 130, proc.stderr.read()
    config = json.loads((out / "config.json").read_text())
    assert config["interrupted"] is True
    assert len((out / "metrics.csv").read_text().splitlines()) > 1
    assert "interrupted" in (out / "summary.md").read_text()
    assert (out / "external_return.png").exists()
def test_cartpole_step_is_gymnasiums_and_the_search_finds_the_best_open_loop_return():
    """The vectorized dynamics equal gymnasium's CartPole-v1 step; and on short horizons
    best_gc_return equals the best gamma^T over every action sequence played in the real
    environment (a brute force through env.step)."""
    import itertools
    from gcplan import reached, sample_goal
    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(20):
        state = rng.uniform(-0.2, 0.2, 4)
        for a in (0, 1):
            env.unwrapped.state = state.copy()
            obs, _, terminated, _, _ = env.step(a)
            mine, ended = run.cartpole_step(env, state[None], a)
            np.testing.assert_allclose(mine[0], env.unwrapped.state, rtol=1e-12, atol=1e-15)
            assert bool(ended[0]) == terminated
    delta = np.array([0.01, 0.1, 0.01, 0.15], np.float32)
    horizon, gamma = 6, 0.99
    found = 0
    for goal_seed in range(8):
        best = run.best_gc_return(env, delta, np.random.default_rng(goal_seed), goals=1,
                                  horizon=horizon, gamma=gamma, d_range=(0.5, 3.0))
        g_rng = np.random.default_rng(goal_seed)
        s0, _ = env.reset(seed=int(g_rng.integers(2**31)))
        g = sample_goal(np.asarray(s0, np.float32), delta, g_rng, (0.5, 3.0))
        start = env.unwrapped.state.copy()
        brute = 0.0
        for actions in itertools.product((0, 1), repeat=horizon):
            env.reset(seed=0)
            env.unwrapped.state = start.copy()
            for t, a in enumerate(actions, 1):
                obs, _, terminated, _, _ = env.step(a)
                if reached(obs, g, delta):
                    brute = max(brute, gamma**t)
                    break
                if terminated:
                    break
        assert best == pytest.approx(brute, rel=1e-12)
        found += brute > 0
    assert 0 < found < 8  # some goals reachable within the horizon, some not
