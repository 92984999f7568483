"""Reproduce the experiments of Sec. 4 (Figure 1 a-f) on CartPole-v1 and MountainCar-v0.

    python run.py cartpole                 # the default experiment (README: wall time)
    python run.py cartpole --paper         # the paper's setting alone
    python run.py mountaincar --bias       # with the maximisation-bias study of Sec. 4.3
    python run.py cartpole --ablation      # every planner variant on the same agents
    python run.py cartpole --quick         # a tiny run of the same code path

Per seed, method `planner` trains the agent of Algorithm 1 and plans with Algorithm 2
(--planner); `dqn` is the baseline of Sec. 4.2; --bias adds `planner_noclip` (Eq. 5 and
Eq. 3 instead of Eq. 6 and Eq. 7). Where `planner` trains beyond the paper (BEYOND), the
paper's setting is trained beside it as `planner_paper`. One (seed, method) is one job,
`run_method(spec) -> rows`, on local processes or a Dask cluster (--scheduler).
"""
import argparse
import ctypes
import csv
import glob
import io
import itertools
import json
import multiprocessing
import os
import platform
import re
import signal
import sys
import tempfile
import threading
import time
import tracemalloc
import traceback
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager, suppress
from dataclasses import asdict, dataclass, fields, replace
from importlib.metadata import version
from importlib.util import find_spec
from multiprocessing import get_context

import gymnasium as gym
import numpy as np

from gcplan import (CALIBRATION_K, Agent, AgentConfig, distance_calibration, dqn_episode,
                    dqn_evaluate, gc_evaluate, goal_episode, goal_scale)
from exact import best_gc_return, cartpole_plan_check, decomposition
from mlp import atomic_write
from planner import PlanConfig, make_planner, pair_values, plan_episode
from replay import ReplayBuffer, farthest_points


class _Envs(dict):
    def __missing__(self, name):  # any other gymnasium id runs under its own name
        return name


ENVS = _Envs(cartpole="CartPole-v1", mountaincar="MountainCar-v0")


@dataclass
class Experiment:
    """One experiment: what is trained, for how long, and how it is evaluated."""
    env: str = "cartpole"
    steps: int = 50_000          # environment steps (= updates) per method and seed
    eval_every: int = 5_000      # evaluate after every this many steps
    seeds: tuple = (0, 1, 2)     # the seed numbers (the paper: 5 seeds)
    jobs: int = 0                # parallel processes; 0 = number of cores
    waypoints: int = 1000        # N, waypoints sampled from the replay buffer (Sec. 4.2)
    plan_episodes: int = 10      # planner and baseline episodes per evaluation
    gc_episodes: int = 500       # goal episodes per evaluation of pi_g (Fig. 1a/1b); with 100
                                 # one evaluation's std over goal sets is half its mean (RESULTS.md)
    bias: bool = False           # also train planner_noclip (Sec. 4.3)
    hidden: tuple = (400, 300)   # hidden layer widths (Sec. 4.1)
    planner: str = "bounds+cutoff+pessimistic"  # the variant of method `planner` (PLANNERS)
    ablation: bool = False       # also evaluate every planner of PLANNERS on the same agent
    goals: str = "local"         # goal selection: "local" (the paper), "frontier", "mixed"
    chain: bool = False          # goal chaining without reset (beyond the paper)
    her_window: int = 10         # HER's K for `planner`; 0: the whole goal episode
    random_goals: float = 0.0    # share of `planner`'s minibatch goals drawn from the buffer
    terminal_goals: float = 0.0  # share of `planner`'s minibatch goals from the buffer's terminal s'
    unclipped_terminal_goals: bool = False  # their targets by Eq. 5 (AgentConfig)
    unclipped_r: bool = False    # `planner`'s y_R from R' alone, no min (AgentConfig.unclipped_r)
    terminal_waypoints: int = 0  # `planner`'s W plus up to this many of them, absorbing
    reward_from_values: bool = False  # `planner`'s R = r (1 - V) / (1 - gamma) (PlanConfig)
    spread: int = 0              # `planner`'s W by farthest-point sampling from this many states
    critics: int = 1             # `planner`'s ensemble of independent (Q, R) pairs (SoRB: 3)
    batch_size: int = 32         # `planner`'s minibatch per TD update (the paper: 32)
    distance_bins: int = 0       # `planner`'s Q as a distribution over T, H bins (SoRB; 0: scalar)
    clip_target: bool = False    # `planner`'s y_Q clipped to [0, gamma] (AgentConfig.clip_target)
    act_on_target: bool = False  # `planner`'s pi_g and V_g read from Q' (AgentConfig.act_on_target)
    n_step: int = 1              # `planner`'s targets over up to n stored steps (AgentConfig.n_step)
    next_state_model: int = 0    # `planner`'s pi_g read k steps ahead (AgentConfig.next_state_model)
    average_rate: float = 0.0    # `planner` evaluated with its weights' Polyak average
                                 # (AgentConfig.average_rate; CartPole's preset: 0.001)
    policy_head: int = 0         # `planner`'s pi_g a classifier beside Q imitating the stored actions
                                 # that reached g within K steps (AgentConfig.policy_head; 0: argmax Q)
    relative_goals: bool = False  # every UVFA reads (s, g - s): input handling, so both settings
    hindsight_bound: bool = False  # every y_Q >= gamma^k of its stored trajectory: a learner fix
                                   # the paper is silent on, so both settings (AgentConfig)
    oracle_goals: int = 100      # CartPole: goals of the best-possible gc return (0: not measured)
    exact: bool = False          # the planner against exact values: MountainCar's decomposition,
                                 # CartPole's segments by pi_g on the exact dynamics
    keep_agents: bool = False    # keep every evaluation's agent, not only the last (replan --step)

    def __post_init__(self):
        """Refuse settings that would silently mean something else (named as the flags)."""
        for name in ("steps", "eval_every", "waypoints", "plan_episodes", "gc_episodes", "critics",
                     "batch_size", "n_step"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if (min(self.her_window, self.spread, self.jobs, self.terminal_waypoints) < 0
                or not 0 <= self.random_goals <= 1 or not 0 <= self.terminal_goals <= 1):
            raise ValueError("--her-window, --spread, --terminal-waypoints and --jobs must not be "
                             "negative, --random-goals and --terminal-goals must lie in [0, 1]")
        if not 0 <= self.average_rate <= 1:
            raise ValueError(f"--average-rate must lie in [0, 1], got {self.average_rate}")
        if self.policy_head < 0:
            raise ValueError(f"--policy-head must be 0 (off) or a window K >= 1, got {self.policy_head}")
        if self.next_state_model < 0:
            raise ValueError(f"--next-state-model must be 0 (off) or k >= 1 steps ahead, got "
                             f"{self.next_state_model}")
        if self.policy_head and self.next_state_model:
            raise ValueError("--policy-head and --next-state-model are two rules for pi_g: choose one")
        if self.policy_head and self.distance_bins:
            raise ValueError("--policy-head evaluates its policy without Eq. 6's min: not with "
                             "--distance-bins, whose target takes it by distributions")
        if self.distance_bins == 1 or self.distance_bins < 0:
            raise ValueError(f"--distance-bins must be 0 or at least 2, got {self.distance_bins}")
        if self.reward_from_values and not self.terminal_waypoints:
            raise ValueError("--reward-from-values needs --terminal-waypoints M > 0: without a "
                             "terminal waypoint every plan is worth r / (1 - gamma) alike")
        if self.exact and self.terminal_waypoints:
            raise ValueError("--exact adds the flag to W where a variant says; with "
                             "--terminal-waypoints W holds it already for every variant")
        if self.unclipped_terminal_goals and (not self.terminal_goals or self.distance_bins):
            raise ValueError("--unclipped-terminal-goals needs --terminal-goals P > 0 and the "
                             "scalar Q (no --distance-bins)")
        if self.distance_bins and self.n_step > 1:
            raise ValueError("--n-step > 1 shifts a scalar target by m steps: not with --distance-bins")
        if self.distance_bins and self.hindsight_bound:
            raise ValueError("--hindsight-bound raises a scalar y_Q: not with --distance-bins")
        if self.distance_bins and self.clip_target:
            raise ValueError("--clip-target clips a scalar y_Q: with --distance-bins y_Q is a "
                             "distribution, whose value lies in [0, gamma] already")
        if self.eval_every > self.steps:
            raise ValueError(f"--eval-every ({self.eval_every}) is larger than --steps ({self.steps})")
        if self.exact and ENVS[self.env] not in ("MountainCar-v0", "CartPole-v1"):
            raise ValueError(f"--exact needs MountainCar or CartPole (their exact references), "
                             f"not {ENVS[self.env]}")

# `planner` beyond the paper, measured best on CartPole (RESULTS.md): half of the goals
# frontier goals, goal chaining, a quarter of the minibatch goals drawn from the buffer, and
# evaluation on a Polyak average of its weights (chosen on fresh seeds 130-139, two kernels).
BEYOND = dict(goals="mixed", chain=True, her_window=10, random_goals=0.25, average_rate=0.001)

# The paper's setting (Sec. 4): its goals, HER window, waypoints and planner (--paper);
# --relative-goals (input handling) and --hindsight-bound (the learner's target) are fixes
# the paper is silent on and hold for both settings, so they are not among them.
PAPER = dict(goals="local", chain=False, her_window=10, random_goals=0.0, terminal_goals=0.0,
             unclipped_terminal_goals=False, unclipped_r=False, terminal_waypoints=0, reward_from_values=False,
             spread=0, critics=1,
             batch_size=32, distance_bins=0, clip_target=False, act_on_target=False, n_step=1,
             next_state_model=0, average_rate=0.0, policy_head=0, planner="paper")

PRESETS = {
    "cartpole": dict(steps=50_000, eval_every=10_000, seeds=3, **BEYOND),
    # frontier goals and chaining, the setting of the decomposition (RESULTS.md), Fig. 1d's 200k
    "mountaincar": dict(steps=200_000, eval_every=25_000, seeds=5, goals="frontier", chain=True),
}

QUICK = dict(steps=600, eval_every=300, seeds=2, waypoints=40, plan_episodes=2,
             gc_episodes=10, hidden=(32, 32), oracle_goals=0)

PLANNERS = {  # the planner variants of --planner, --ablation and `replan`
    "paper": PlanConfig(),                                 # Eq. 7, iterated, as in the paper
    "bounds": PlanConfig(bounds=True),                     # + R projected onto its bounds
    "bounds+cutoff": PlanConfig(bounds=True, max_segment=20),          # + pairs with V >= gamma^20 only
    "bounds+cutoff+policy": PlanConfig(bounds=True, max_segment=20,
                                       solver="policy"),   # + Eq. 7 by policy iteration
    "bounds+cutoff+pessimistic": PlanConfig(bounds=True, max_segment=20,
                                            pessimistic=True),  # + the min selects, too
    "bounds+cutoff+pessimistic+min2": PlanConfig(bounds=True, max_segment=20, pessimistic=True,
                                                 min_segment=2),  # + no pair predicted
    # within one step (V > gamma^2): no waypoint its own next, no chain of one-step hops
    "bounds+cutoff+pessimistic+near": PlanConfig(bounds=True, max_segment=20, pessimistic=True,
                                                 near_fallback=True),  # + a row without a pair within
    # k_max keeps those within k_max of its nearest, not every far waypoint
    "bounds+cutoff+pessimistic+deadends": PlanConfig(bounds=True, max_segment=20, pessimistic=True,
                                                     dead_ends=True),  # + a waypoint with no
    # usable pair valued at the lowest return, not by its far pairs
    "bounds+cutoff+pessimistic+knn": PlanConfig(bounds=True, max_segment=20, pessimistic=True,
                                                k_nearest=10),  # + 10 nearest edges (SGM)
    "bounds+cutoff+pessimistic+cleanup": PlanConfig(bounds=True, max_segment=20, pessimistic=True,
                                                    deadline_factor=2.0),  # + failed edges dropped (SGM)
    "bounds+cutoff+pessimistic+cleanup+commit": PlanConfig(
        bounds=True, max_segment=20, pessimistic=True, deadline_factor=2.0,
        commit=True),  # + a waypoint followed until reached or failed, as SGM executes a plan
}


# ---- Algorithm 1's loop and the evaluation of Sec. 4 ---------------------------------

def train_method(method, exp, seed, delta, out):
    """Algorithm 1's loop for one method: exp.steps environment steps (one update each),
    with the evaluation of Sec. 4 every exp.eval_every; returns the metric rows, which each
    evaluation also appends to the job's CSV (`job_csv`) in the run folder `out`."""
    env, eval_env = gym.make(ENVS[exp.env]), gym.make(ENVS[exp.env])
    cfg = make_config(exp, method)
    # Both goal-conditioned variants start from the same networks and random stream.
    rng = np.random.default_rng([seed, 2 if method == "dqn" else 1])
    state_dim = env.observation_space.shape[0]
    agent = Agent(state_dim, env.action_space.n, cfg, rng, goal_conditioned=method != "dqn")
    buffer = ReplayBuffer(min(cfg.buffer_size, exp.steps), state_dim)
    best = oracle(method, exp, eval_env, delta, seed, cfg)
    rows, step, next_eval, start = [], 0, exp.eval_every, None
    while step < exp.steps and not stop_requested(out):
        budget = min(next_eval, exp.steps) - step
        if method == "dqn":
            n, _ = dqn_episode(env, agent, buffer, rng, max_steps=budget)
        else:  # start: where a goal chain goes on (cfg.chain), None for a reset
            n, _, start = goal_episode(env, agent, buffer, delta, rng, max_steps=budget,
                                       start=start)
        step += n
        if step >= next_eval or step == exp.steps:
            # Common random numbers: planner and planner_noclip see the same goals,
            # waypoints are drawn alike, and plan episodes start from the same states.
            with agent.averaged():  # the weights it is evaluated with (--average-rate)
                results, plan = evaluate(method, agent, buffer, eval_env, delta, exp,
                                         np.random.default_rng([seed, 3, step]))
                results[method].update(best)
                rows += record(results, out, seed, method, step)
                if plan is not None:  # the agent, to plan again (`python run.py replan`)
                    arrays = dict(**plan, delta=delta, reward_range=buffer.reward_range())
                    agent.save(os.path.join(out, f"seed{seed}_{method}.npz"), **arrays)
                    if exp.keep_agents:  # and this evaluation's, kept (`replan --step`)
                        agent.save(os.path.join(out, f"seed{seed}_{method}_step{step}.npz"), **arrays)
            next_eval += exp.eval_every
    return rows


def oracle(method, exp, env, delta, seed, cfg):
    """CartPole's best possible gc return on the paper's goals, a property of the task:
    its bounds from `exact.best_gc_return` as {"gc_return_best": lower,
    "gc_return_best_upper": upper} for `planner`; else {}."""
    if method != "planner" or exp.env != "cartpole" or not exp.oracle_goals:
        return {}
    lower, upper = best_gc_return(env, delta, np.random.default_rng([seed, 4]), exp.oracle_goals,
                                  gamma=cfg.gamma, d_range=cfg.goal_d)
    return {"gc_return_best": lower, "gc_return_best_upper": upper}


def record(results, out, seed, method, step):
    """One evaluation's {method: metrics} as metric rows, appended to the job's CSV."""
    rows = [dict(seed=seed, method=name, step=step, metric=m, value=v)
            for name, metrics in results.items() for m, v in metrics.items()]
    append_rows(job_csv(out, seed, method), rows)
    return rows


def evaluate(method, agent, buffer, env, delta, exp, rng):
    """The evaluation of Sec. 4: returns ({method: metrics}, the plan's arrays to save with
    the agent: the waypoints W, which of them are terminal and whether R is read from V;
    None for DQN); with --ablation also a `planner:<variant>` entry for every planner of
    PLANNERS."""

    # Exploration (Sec. 5): how many training episodes ended in a terminal state
    # (MountainCar's flag, CartPole's fallen pole); the buffer holds min(buffer_size,
    # steps) transitions, every one of them unless buffer_size is set below the steps.
    terminations = float(buffer.terminated[:len(buffer)].sum())
    if method == "dqn":
        return {method: {"external_return": dqn_evaluate(env, agent, rng, exp.plan_episodes),
                         "train_terminations": terminations}}, None
    gc_true, gc_est = gc_evaluate(env, agent, delta, rng, exp.gc_episodes)
    spread = 0 if method == "planner_paper" else exp.spread
    if spread:  # beyond the paper: W spread out over the visited states
        pool = buffer.sample_states(max(spread, exp.waypoints), rng)
        waypoints = farthest_points(pool, exp.waypoints, delta, rng)
    else:
        waypoints = buffer.sample_states(exp.waypoints, rng)
    seeds = [int(x) for x in rng.integers(2**31, size=exp.plan_episodes)]
    ends = buffer.terminal_states() if method != "planner_paper" and exp.terminal_waypoints else []
    if len(ends):  # beyond the paper: terminal waypoints, e.g. the flag (Planner's `terminal`)
        ends = ends[rng.choice(len(ends), min(exp.terminal_waypoints, len(ends)), replace=False)]
        waypoints = np.concatenate([waypoints, ends])
    terminal = np.arange(len(waypoints)) >= len(waypoints) - len(ends)
    variants = {method: plan_config(exp, method)}
    if method == "planner":  # every variant with --ablation; else the paper's planner, unless
        # the run shows it already, on the paper's agents (planner_paper)
        names = PLANNERS if exp.ablation else ([] if beyond_paper(exp) else ["paper"])
        variants.update({f"planner:{k}": replace(PLANNERS[k], reward_from_values=exp.reward_from_values)
                         for k in names})
    # One pre-plan for all variants; if they share one cut-off k_max, R, V' and R' only on
    # the pairs that can be selected (pair_values' cutoff), as each variant's own would be.
    cutoffs = {plan.cutoff(agent.cfg.gamma) for plan in variants.values()}
    t = time.perf_counter()
    preplanned = pair_values(agent, waypoints, waypoints, targets=agent.cfg.clipped,
                             cutoff=cutoffs.pop() if len(cutoffs) == 1 else None)
    preplan_s = time.perf_counter() - t
    results = {}
    for name, plan in variants.items():
        same = [k for k in results if variants[k] == plan]  # e.g. the default in --ablation
        if same:
            results[name] = dict(results[same[0]])
            continue
        results[name] = plan_evaluate(agent, plan, waypoints, buffer.reward_range(), preplanned,
                                      env, seeds, delta, terminal)
        results[name]["plan_seconds"] += preplan_s
    results[method].update(gc_return=gc_true, gc_value_true=gc_true, gc_value_est=gc_est,
                           train_terminations=terminations,
                           **distance_calibration(agent, buffer, np.random.default_rng(rng.integers(2**63))))
    if exp.exact and ENVS[exp.env] == "CartPole-v1":  # beyond the paper: where V(s0) goes wrong
        results[method].update(cartpole_plan_check(agent, variants[method], waypoints,
                                                   buffer.reward_range(), preplanned, env, seeds, delta))
    elif exp.exact:  # beyond the paper: which part of Algorithm 2 fails, against exact values
        results[method].update(decomposition(agent, variants[method], waypoints, buffer.reward_range(),
                                             preplanned, env, seeds, delta,
                                             np.random.default_rng(rng.integers(2**63))))
    rv = np.array(variants[method].reward_from_values)
    return results, {"waypoints": waypoints, "terminal": terminal, "reward_from_values": rv}


def plan_evaluate(agent, plan, waypoints, reward_range, preplanned, env, seeds, delta,
                  terminal=None):
    """Waypoint planning (Algorithm 2) with the planner variant `plan`: one episode per
    seed, re-planning at every step (Sec. 4.2). Mean return, the discounted return and
    the planner's estimate V(s_0) of it (Sec. 4.3), whether the DP converged, and the
    seconds of the DP and the episodes."""

    t = time.perf_counter()
    planner, runs, _ = plan_episodes(agent, plan, waypoints, reward_range, env, seeds, delta,
                                     preplanned, terminal)
    cleanups = {} if plan.deadline_factor is None else {"plan_cleanups": float(planner.cleanups)}
    return {"external_return": float(runs[:, 0].mean()), "ext_value_true": float(runs[:, 1].mean()),
            "ext_value_est": float(runs[:, 2].mean()),
            "plan_converged": float(planner.info["converged"]),
            "plan_iterations": float(planner.info["iterations"]),
            "plan_seconds": time.perf_counter() - t, **cleanups}


def plan_episodes(agent, plan, waypoints, reward_range, env, seeds, delta, preplanned=None,
                  terminal=None):
    """Algorithm 2 with the planner variant `plan`: the pre-plan over the waypoints (those
    marked `terminal` absorbing), then one episode per seed, re-planning at every step
    (`plan_episode`). Returns the planner, the episodes' (return, discounted return,
    V(s0)) and the seconds of the pre-plan."""
    t = time.perf_counter()
    planner = make_planner(agent, waypoints, reward_range, plan, preplanned=preplanned,
                           delta=delta, terminal=terminal, warn=False)  # reported as plan_converged
    preplan = time.perf_counter() - t
    runs = np.array([plan_episode(env, planner, seed) for seed in seeds])
    return planner, runs, preplan


# ---- what each method trains and plans with ------------------------------------------

def beyond_paper(exp):
    """Whether `planner` trains or plans differently from the paper in the experiment exp:
    any setting of PAPER but the planner variant (which `planner_paper` does not share)."""
    return any(getattr(exp, name) != value for name, value in PAPER.items() if name != "planner")


def methods_of(exp):
    """The methods trained in the experiment exp (Sec. 4.2, and Sec. 4.3 with --bias); with
    options beyond the paper also `planner_paper`, the paper's exact setting."""
    beyond = beyond_paper(exp)
    return (["planner", "dqn"] + (["planner_noclip"] if exp.bias else [])
            + (["planner_paper"] if beyond else []))


def make_config(exp, method):
    """The AgentConfig of `method` in the experiment exp: how it trains (Algorithm 1).
    `planner_paper` trains as in the paper (its goals and HER window), `dqn` its one Q;
    --relative-goals and --hindsight-bound, fixes the paper is silent on, hold for both agents."""
    if method == "dqn":  # no goals: none of the goal-conditioned options applies
        return AgentConfig(hidden=tuple(exp.hidden))
    both = dict(hidden=tuple(exp.hidden), relative_goals=exp.relative_goals,
                hindsight_bound=exp.hindsight_bound)  # what the two settings share
    if method == "planner_paper":
        return AgentConfig(**both)
    return AgentConfig(**both, clipped=method != "planner_noclip", goals=exp.goals, chain=exp.chain,
                       her_window=exp.her_window or None, random_goals=exp.random_goals,
                       terminal_goals=exp.terminal_goals,
                       unclipped_terminal_goals=exp.unclipped_terminal_goals,
                       unclipped_r=exp.unclipped_r and method != "planner_noclip",
                       critics=exp.critics, batch_size=exp.batch_size,
                       distance_bins=exp.distance_bins, clip_target=exp.clip_target,
                       act_on_target=exp.act_on_target, n_step=exp.n_step,
                       next_state_model=exp.next_state_model, average_rate=exp.average_rate,
                       policy_head=exp.policy_head)


def plan_config(exp, method):
    """How `method`'s agent plans (Algorithm 2) in the experiment exp: the variant
    exp.planner, with R from V if exp.reward_from_values, the paper's planner for
    `planner_paper`; without target networks (`planner_noclip`) the pessimistic backup
    has no second member and is left out."""
    if method == "planner_paper":
        return PLANNERS["paper"]
    plan = replace(PLANNERS[exp.planner], reward_from_values=exp.reward_from_values)
    return replace(plan, pessimistic=False) if method == "planner_noclip" else plan


# ---- the experiment: every (seed, method) as a job -----------------------------------

def run_experiment(exp, out, scheduler=None):
    """Run every (seed, method) job on an executor (make_executor: at most exp.jobs local
    processes, or the Dask cluster at `scheduler`; the goal-conditioned agents, which take
    longest, first); each job appends its rows to its CSV, merged into metrics.csv as they
    come. Figures and summary.md are
    drawn from whatever was measured, also after an interruption or failed jobs. Returns
    the exit code: 128 + the signal if interrupted, 1 if a job failed, else 0."""
    methods = methods_of(exp)
    order = [(seed, m) for m in sorted(methods, key=lambda m: m == "dqn") for seed in exp.seeds]
    jobs = min(exp.jobs or os.cpu_count() or 1, len(order))
    # BLAS threads per job: the cores shared among the local jobs; 1 on a cluster, whose
    # worker runs several jobs at once. The job sets them itself (`run_job`).
    threads = 1 if scheduler else max(1, (os.cpu_count() or 1) // jobs)
    tasks = [{"settings": asdict(exp), "seed": seed, "method": m, "out": out,
              "blas_threads": threads} for seed, m in order]
    stopped = []  # the signals received: the run ends as an interruption, keeping its rows
    signals = [signal.SIGINT, signal.SIGTERM] + (  # SIGINT also where a shell had it ignored
        [signal.SIGHUP] if signal.getsignal(signal.SIGHUP) != signal.SIG_IGN else [])  # nohup
    handlers = {sig: signal.signal(sig, lambda signum, frame: stopped.append(signum))
                for sig in signals}
    try:
        with make_executor(jobs, scheduler, threads) as pool:
            config = {"settings": asdict(exp), "seeds": list(exp.seeds), "scheduler": scheduler,
                      "jobs": None if scheduler else jobs,
                      "blas_threads": threads,
                      "gcplan.AgentConfig": {m: asdict(make_config(exp, m)) for m in methods},
                      "planner.PlanConfig": {m: asdict(plan_config(exp, m)) for m in methods
                                             if m != "dqn"},
                      "versions": _versions(), "command": sys.argv, "started": time.strftime("%c")}
            atomic_write(os.path.join(out, "config.json"), json.dumps(config, indent=2))
            t0 = time.time()
            failed = _run_jobs(tasks, out, pool, stopped)
        config.update(wall_seconds=round(time.time() - t0, 1), interrupted=bool(stopped))
        return _write_results(exp, out, config, failed, stopped)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def run_method(spec):
    """Train and evaluate one method for one seed, saving a goal-conditioned agent;
    returns the metric rows {seed, method, step, metric, value}. Deterministic in the
    seed: spec = {"settings": asdict(Experiment), "seed": int, "method": str, "out": folder}."""
    exp, seed = Experiment(**spec["settings"]), spec["seed"]
    delta = goal_scale(gym.make(ENVS[exp.env]), np.random.default_rng([seed, 0]),
                       AgentConfig().delta_steps)
    return train_method(spec["method"], exp, seed, delta, spec["out"])


def run_seed(spec):
    """Every method of one seed, one after the other: spec as for `run_method`, without
    "method". The experiment runs the (seed, method) pairs in parallel instead."""
    return [row for method in methods_of(Experiment(**spec["settings"]))
            for row in run_method({**spec, "method": method})]


def _write_results(exp, out, config, failed, stopped):
    """config.json, errors.log, the figures and summary.md from metrics.csv; the exit code."""
    failures = [f"seed {seed} {method}: {error.strip().splitlines()[-1]}"
                for seed, method, error in failed]
    if failed:
        with open(os.path.join(out, "errors.log"), "w") as log:
            log.writelines(f"seed {seed} {method} failed:\n{error}\n" for seed, method, error in failed)
    config["failed"] = failures
    atomic_write(os.path.join(out, "config.json"), json.dumps(config, indent=2))
    try:
        text, figures = write_report(out, config)
        print("\n" + text)
        print(f"results in {out}: metrics.csv, config.json, summary.md, {', '.join(figures)}")
    except ValueError:  # nothing was measured
        print(f"\nnothing was measured; see {out}")
    for line in failures:
        print(f"run.py: error: {line} (traceback in {os.path.join(out, 'errors.log')})",
              file=sys.stderr)
    return 128 + stopped[0] if stopped else 1 if failed else 0


# ---- results: figures and summary ----------------------------------------------------

def read_metrics(path):
    """metrics.csv as a dict (method, metric) -> {seed: (steps, values)}, steps ascending.

    A last line without its line end, a write cut short by a kill, is left out; a later
    row for the same (seed, method, step, metric) replaces an earlier one. Any other
    unreadable row raises a ValueError naming the file and the line."""
    with open(path, newline="") as f:
        text = f.read()
    reader = csv.DictReader(io.StringIO(text[:text.rfind("\n") + 1]))
    values = {}
    for row in reader:
        try:
            key = (row["method"], row["metric"], int(row["seed"]), int(row["step"]))
            values[key] = float(row["value"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}, line {reader.line_num}: not a row of seed, method, step, "
                             f"metric, value: {row}") from None
    table = {}
    for (method, metric, seed, step), value in sorted(values.items()):
        steps, vals = table.setdefault((method, metric), {}).setdefault(seed, ([], []))
        steps.append(step)
        vals.append(value)
    return table


def _curve(per_seed):
    """At the steps that every seed has reached: the mean over seeds and a band of +-1 std
    around it, cut to the seeds' min and max, so that it never leaves the values the
    metric can take (0-500 on CartPole, say)."""
    common = sorted(set.intersection(*(set(st) for st, _ in per_seed.values())))
    values = np.array([[dict(zip(st, v))[x] for x in common] for st, v in per_seed.values()])
    mean, std = values.mean(0), values.std(0)
    return (np.array(common), mean, np.maximum(mean - std, values.min(0)),
            np.minimum(mean + std, values.max(0)))


def bootstrap_ci(values, level=0.95, resamples=10_000, seed=0):
    """The percentile bootstrap interval of the mean of `values` (one per seed): the
    (1 - level)/2 and (1 + level)/2 quantiles of the means of `resamples` resamples of the
    values with replacement, drawn by a Generator seeded with `seed`."""
    x = np.asarray(values, np.float64)
    means = x[np.random.default_rng(seed).integers(len(x), size=(resamples, len(x)))].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


LABELS = {"planner": "Waypoint-based planning", "dqn": "Standard RL",
          "planner_noclip": "Waypoint-based planning, no TD3 correction",
          "planner_paper": "Waypoint-based planning, the paper's setting"}


FIGURES = [  # file, title, y label, [(method, metric, label)]
    ("gc_return.png", "Goal-conditioned RL (Fig. 1a/1b)", "discounted goal-conditioned return",
     [("planner", "gc_return", "UVFA with TD3 correction"),
      ("planner_noclip", "gc_return", "UVFA without"),
      ("planner_paper", "gc_return", "UVFA, the paper's setting"),
      ("planner", "gc_return_best", "best possible, lower bound (search over the whole episode)")]),
    ("external_return.png", "Waypoint-based planning (Fig. 1c/1d)",
     "undiscounted external return",
     [("dqn", "external_return", LABELS["dqn"]),
      ("planner", "external_return", LABELS["planner"]),
      ("planner:paper", "external_return", "the paper's planner (Eq. 7), same agent"),
      ("planner_noclip", "external_return", LABELS["planner_noclip"]),
      ("planner_paper", "external_return", LABELS["planner_paper"])]),
    ("bias_gc.png", "Maximisation bias, goal-conditioned value (Fig. 1e)",
     "discounted goal-conditioned return",
     [("planner", "gc_value_true", "with TD3: true"), ("planner", "gc_value_est", "with TD3: estimated"),
      ("planner_noclip", "gc_value_true", "without: true"),
      ("planner_noclip", "gc_value_est", "without: estimated")]),
    ("bias_external.png", "Maximisation bias, planned external value (Fig. 1f)",
     "discounted external return",
     [("planner", "ext_value_true", "with TD3: true"), ("planner", "ext_value_est", "with TD3: estimated"),
      ("planner_noclip", "ext_value_true", "without: true"),
      ("planner_noclip", "ext_value_est", "without: estimated")]),
    ("calibration_rank.png", "Distance calibration over training (beyond the paper)",
     "rank correlation of log_gamma V with the true steps",
     [(m, "calib_rank", LABELS[m]) for m in LABELS]),
    ("exploration.png", "Exploration (Sec. 5): terminal states met in training",
     "training episodes ended in a terminal state",
     [(m, "train_terminations", LABELS[m]) for m in LABELS]),
    ("decomposition.png", "Which part of the planner fails (--exact)", "undiscounted external return",
     [(m, f"dec_{v}_return", f"({v}) {label}") for m in ("planner", "planner_paper") for v, label in (
         ("a", "learned values, learned pi_g"), ("a_flag", "learned values + flag, learned pi_g"),
         ("a_flag_rv", "learned V + flag, R from V, learned pi_g"),
         ("b", "exact values + flag, learned pi_g"),
         ("b_commit", "exact values + flag, learned pi_g, committed"),
         ("b_ball", "exact values ball to ball + flag, learned pi_g"),
         ("c", "learned values, exact controller"),
         ("c_flag", "learned values + flag, exact controller"),
         ("d", "exact values + flag, exact controller"),
         ("d_commit", "exact values + flag, exact controller, committed"),
         ("d_ball", "exact values ball to ball + flag, exact controller"),
         ("d_noflag", "exact, exact, no flag in W"))]
     + [("planner", "exact_optimal_return", "optimal (grid)")]),
    ("plan_check.png", "Planned V(s0) and its plan's exact value (--exact)",
     "discounted external return",
     [("planner", "ext_value_est", "planned V(s0)"),
      ("planner", "exact_plan_value", "its plan, each segment run by pi_g on the exact dynamics"),
      ("planner", "ext_value_true", "realised, re-planning at every step")]),
    ("ablation_return.png", "Planner variants on the same agents (--ablation)",
     "undiscounted external return",
     [("dqn", "external_return", LABELS["dqn"])]
     + [(f"planner:{v}", "external_return", "same agent") for v in PLANNERS]),
    ("ablation_value.png", "Planner variants: planned V(s0) and true value (--ablation)",
     "discounted external return",
     [(f"planner:{v}", metric, label) for v in PLANNERS
      for metric, label in (("ext_value_true", "true"), ("ext_value_est", "estimated"))]),
]


BAND = "mean over seeds; band: +-1 std, cut to the seeds' min-max"

# Fig. 1a/1b as the paper's text gives them (Sec. 4.1): "the return increases steadily,
# from about 0.04 to 0.12 for CartPole-v1 and about 0.2 to 0.6 in MountainCar-v0" (drawn
# beside ours)
PAPER_GC_RETURN = {"CartPole-v1": (0.04, 0.12), "MountainCar-v0": (0.2, 0.6)}


def _pyplot():
    """matplotlib.pyplot, imported only to draw: it takes 0.5 s to import, which every
    worker process would pay."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, ax, path, title, xlabel, ylabel, legend):
    """Label, grid and write one figure, then close it; `legend`: ax.legend's options."""
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.legend(**legend)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    _pyplot().close(fig)


def draw_calibration(table, out, env_name):
    """Predicted against true distance (`gcplan.distance_calibration`) at the last
    evaluation: the median log_gamma V of stored-state pairs k steps apart on one
    trajectory, per method, mean +- std over seeds; the diagonal is a perfect Q."""
    methods = sorted({m for m, k in table if k.startswith("calib_d_k")})
    if not methods:
        return []
    fig, ax = _pyplot().subplots(figsize=(6, 4))
    for method in methods:
        ks, means, stds, n = [], [], [], 0
        for k in CALIBRATION_K:
            per_seed = table.get((method, f"calib_d_k{k}"))
            if per_seed:
                last = np.array([v[-1] for _, v in per_seed.values()])
                ks.append(k), means.append(last.mean()), stds.append(last.std())
                n = max(n, len(last))
        ax.errorbar(ks, means, yerr=stds, marker="o", capsize=3,
                    label=f"{LABELS.get(method, method)} ({n} seeds)")
    ax.plot([1, CALIBRATION_K[-1]], [1, CALIBRATION_K[-1]], "k:", label="perfect: d = k")
    ax.set_xscale("log")
    ax.set_yscale("log")
    _save(fig, ax, os.path.join(out, "calibration.png"),
          f"{ENVS[env_name]}: distances log_gamma V at the last evaluation",
          "true steps k between the states (same trajectory)", "predicted steps log V / log gamma",
          dict(fontsize=8))
    return ["calibration.png"]


def draw_figures(table, out, env_name, settings=None):
    """The paper's panels, x = training steps: per method the mean over seeds and a band
    of +-1 std within the seeds' range (`_curve`); each line names its method and seeds.
    `planner`'s lines of its UVFA name its pi_g where the run's settings (a dict of
    Experiment) make it other than argmax_a Q: --next-state-model K, or --policy-head K,
    whose update takes no TD3 min (`Agent.update`)."""
    head, ahead = (settings or {}).get("policy_head", 0), (settings or {}).get("next_state_model", 0)
    written = []
    ablation = any(m.startswith("planner:") and m != "planner:paper" for m, _ in table)
    for name, title, ylabel, lines in FIGURES:
        present = [(m, k, label) for m, k, label in lines if (m, k) in table]
        if not present or (name.startswith("ablation_") and not ablation):
            continue
        fig, ax = _pyplot().subplots(figsize=(6, 4))
        span = []  # the steps drawn, for the paper's line beside them
        if len(present) > 10:  # beyond the default cycle's 10 colours, none repeats
            ax.set_prop_cycle(color=_pyplot().cm.tab20.colors)
        for method, metric, label in present:
            if method == "planner" and "TD3" in label and (head or ahead):
                if head:  # its targets take no min
                    label = label.replace(" with TD3 correction", "").replace("with TD3", "UVFA")
                label += (f", pi_g a policy head (K = {head})" if head
                          else f", pi_g read {int(ahead)} step{'s' if ahead > 1 else ''} ahead")
            x, mean, lo, hi = _curve(table[(method, metric)])
            span += [x[0], x[-1]]
            line, = ax.plot(x, mean, "--" if metric.endswith("_est") else "-",
                            label=f"{method}, {label} ({len(table[(method, metric)])} seeds)")
            ax.fill_between(x, lo, hi, alpha=0.25, color=line.get_color())
        if name == "gc_return.png" and ENVS[env_name] in PAPER_GC_RETURN:
            first, last = PAPER_GC_RETURN[ENVS[env_name]]
            ax.plot([min(span), max(span)], [first, last], "k:",
                    label=f"the paper (Sec. 4.1's text): about {first} -> {last} over training")
        _save(fig, ax, os.path.join(out, name), f"{ENVS[env_name]}: {title}", "training steps",
              ylabel, dict(fontsize=7, title=BAND, title_fontsize=7))
        written.append(name)
    return written + draw_calibration(table, out, env_name)


def summarize(table):
    """A markdown table: per method and metric, the last evaluation of every seed as
    mean +- std over seeds and the 95% bootstrap interval of the mean (`bootstrap_ci`)."""
    lines = ["| method | metric | step | mean +- std | 95% CI | seeds |",
             "|---|---|---|---|---|---|"]
    for (method, metric), per_seed in sorted(table.items()):
        last = [(st[-1], v[-1]) for st, v in per_seed.values()]
        steps = sorted({st for st, _ in last})
        values = np.array([v for _, v in last])
        step = str(steps[0]) if len(steps) == 1 else f"{steps[0]}-{steps[-1]}"
        ci = "[{:.4g}, {:.4g}]".format(*bootstrap_ci(values)) if len(values) > 1 else "-"
        lines.append(f"| {method} | {metric} | {step} | {values.mean():.4g} +- {values.std():.3g} "
                     f"| {ci} | {len(values)} |")
    return "\n".join(lines) + (
        "\n\nstd over seeds (ddof 0); 95% CI: percentile bootstrap of the mean over seeds "
        "(10000 resamples), narrower than the truth with few seeds.\n")


def write_report(out, config):
    """The figures and summary.md of the run in the folder `out`, from its metrics.csv and
    its config (the dict of config.json); returns (summary text, figure files)."""
    table = read_metrics(os.path.join(out, "metrics.csv"))
    if not table:
        raise ValueError(f"{os.path.join(out, 'metrics.csv')}: nothing was measured")
    settings, failed = config["settings"], config.get("failed") or []
    seeds = len({seed for per_seed in table.values() for seed in per_seed})
    if "wall_seconds" not in config:  # config.json is completed only when a run ends
        status = "did not finish"
    else:
        status = (("interrupted, " if config.get("interrupted") else "")
                  + (f"{len(failed)} failed, " if failed else "") + f"{config['wall_seconds'] / 60:.1f} min")
    figures = draw_figures(table, out, settings["env"], settings)
    text = (f"# {ENVS[settings['env']]}: {seeds} seeds x {settings['steps']} steps ({status})\n\n"
            + summarize(table))
    if failed:
        text += "\nFailed jobs (tracebacks in errors.log):\n\n" + "".join(f"- {x}\n" for x in failed)
    atomic_write(os.path.join(out, "summary.md"), text)
    return text, figures


def report(run_dir):
    """python run.py report RUN: redraw the figures and summary.md of a run folder from
    its jobs' rows (merged into metrics.csv again) and config.json, e.g. after a run that
    was killed before drawing them."""
    try:
        merge_rows(run_dir)
        text, figures = write_report(run_dir, _run_config(run_dir))
    except (OSError, ValueError) as e:
        raise SystemExit(_fail(f"cannot report on {run_dir!r}: {e}"))
    print(text)
    print(f"in {run_dir}: summary.md, {', '.join(figures)}")
    return 0


def _run_config(run_dir):
    """The config.json of a run folder, with the settings its readers need, or a
    ValueError (OSError if missing) naming the file."""
    path = os.path.join(run_dir, "config.json")
    with open(path) as f:
        try:
            config = json.load(f)
        except ValueError as e:
            raise ValueError(f"{path}: not JSON ({e})") from None
    settings = config.get("settings") if isinstance(config, dict) else None
    if not isinstance(settings, dict) or not {"env", "steps"} <= set(settings):
        raise ValueError(f"{path}: no settings with env and steps: not a run's config.json")
    return config


# ---- command line --------------------------------------------------------------------

def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] in (["replan"], ["bench"], ["report"]):
        return run_command(argv)
    exp, out, scheduler = parse_settings(argv)
    return run_experiment(exp, out, scheduler)


def run_command(argv):
    """The subcommands replan, bench and report, with their own --help."""
    p = _Parser(prog="run.py", description="The subcommands besides running an experiment.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("replan", help="every planner variant on a run's saved agents",
                       description=replan.__doc__.split("\n\n")[0])
    r.add_argument("run_dir", metavar="RUN_FOLDER")
    r.add_argument("--episodes", type=int, default=20, help="episodes per agent and variant")
    r.add_argument("--jobs", type=int, default=0, help="parallel processes (default: cores)")
    r.add_argument("--step", type=int, help="the agents kept at this step (--keep-agents) "
                   "instead of the last")
    b = sub.add_parser("bench", help="the hot paths and the training loop",
                       description=bench.__doc__)
    b.add_argument("--quick", action="store_true", help="a few seconds, with a tiny network")
    b.add_argument("--out", default="bench.json", help="the JSON file (default: bench.json)")
    rep = sub.add_parser("report", help="redraw a run's figures and summary.md",
                         description=report.__doc__.split("\n\n")[0])
    rep.add_argument("run_dir", metavar="RUN_FOLDER")
    a = p.parse_args(argv)
    if a.command == "replan":
        if a.episodes < 1 or a.jobs < 0:
            raise SystemExit(_fail("replan needs --episodes >= 1 and --jobs >= 0"))
        return replan(a.run_dir, a.episodes, a.jobs, a.step)
    if a.command == "bench":
        return bench(a.quick, a.out)
    return report(a.run_dir)


def parse_settings(argv):
    """The Experiment from the command line: the environment's preset, then --quick, then flags;
    the run folder (created, empty) and the Dask scheduler's address or None."""
    p = _Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="cartpole | mountaincar | a gymnasium id, e.g. Acrobot-v1")
    p.add_argument("--steps", type=int, help="environment steps per method and seed")
    p.add_argument("--eval-every", type=int, help="steps between evaluations")
    p.add_argument("--seeds", type=_seeds, help="5 (seeds 0-4), 5-9 or 3,7 (paper: 5 seeds)")
    p.add_argument("--jobs", type=int, help="parallel processes (default: cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the jobs on the Dask cluster at ADDRESS (pip install distributed)")
    p.add_argument("--waypoints", type=int, help="N, waypoints per plan (paper: 1000)")
    p.add_argument("--plan-episodes", type=int, help="planner/baseline episodes per evaluation")
    p.add_argument("--gc-episodes", type=int, help="goal episodes per evaluation")
    p.add_argument("--bias", action="store_true", default=None, help="add the Sec. 4.3 study")
    p.add_argument("--planner", choices=tuple(PLANNERS),
                   help=f"the planner variant (default: {Experiment.planner})")
    p.add_argument("--ablation", action="store_true", default=None,
                   help="also evaluate every planner variant on the same agents")
    p.add_argument("--goals", choices=("local", "frontier", "mixed"),
                   help="goal selection of `planner` (the paper's: local)")
    p.add_argument("--chain", action=argparse.BooleanOptionalAction, default=None,
                   help="after reaching a goal, go on from there instead of resetting")
    p.add_argument("--her-window", type=int, help="HER's K for `planner` (paper's setting: 10); "
                   "0: the whole goal episode")
    p.add_argument("--random-goals", type=float,
                   help="share of `planner`'s minibatch goals drawn uniformly from the buffer")
    p.add_argument("--terminal-goals", type=float, help="share of `planner`'s minibatch goals "
                   "drawn from the buffer's terminal states (the paper: 0)")
    p.add_argument("--unclipped-terminal-goals", action="store_true", default=None,
                   help="the terminal goals' targets by Eq. 5, without Eq. 6's min")
    p.add_argument("--unclipped-r", action="store_true", default=None,
                   help="`planner`'s y_R from R' alone at Eq. 6's a', without the min (the paper: off)")
    p.add_argument("--terminal-waypoints", type=int, help="`planner`'s W plus up to this many of "
                   "the buffer's terminal states, valued 0 (the paper: 0)")
    p.add_argument("--reward-from-values", action="store_true", default=None,
                   help="`planner`'s R = r (1 - V) / (1 - gamma) from its V, not the R-network "
                        "(one reward per step, e.g. MountainCar's -1; the paper: off)")
    p.add_argument("--spread", type=int, help="`planner`'s waypoints by farthest-point sampling "
                   "from this many buffer states (0: uniform, the paper)")
    p.add_argument("--critics", type=int, help="`planner`'s ensemble size: independent (Q, R) "
                   "pairs, read by their lowest value (the paper: 1)")
    p.add_argument("--batch-size", type=int, help="`planner`'s minibatch per TD update "
                   "(the paper: 32)")
    p.add_argument("--distance-bins", type=int, help="`planner`'s Q as a distribution over the "
                   "steps to g in H bins, the last 'H or more' (SoRB; 0: the paper's scalar Q)")
    p.add_argument("--clip-target", action="store_true", default=None,
                   help="`planner`'s y_Q clipped to V_g's range [0, gamma] (beyond the paper)")
    p.add_argument("--act-on-target", action="store_true", default=None,
                   help="`planner`'s pi_g and V_g read from the target networks Q' (beyond the paper)")
    p.add_argument("--next-state-model", type=int, nargs="?", const=1, metavar="K",
                   help="`planner`'s pi_g reads V_g K steps ahead (alone: 1) through f_a, a linear "
                   "model of the next state fit on the buffer: K = 1 argmax_a V_g(f_a(s)) "
                   "(beyond the paper; 0: off)")
    p.add_argument("--average-rate", type=float, help="`planner` evaluated, planned and saved "
                   "with a Polyak average of its weights at this rate (beyond the paper; CartPole's "
                   "default 0.001; 0: off)")
    p.add_argument("--n-step", type=int, help="`planner`'s targets over up to n stored steps "
                   "(beyond the paper; 1: the paper's one-step TD)")
    p.add_argument("--policy-head", type=int, metavar="K",
                   help="`planner`'s pi_g a classifier beside Q, imitating the stored actions that "
                        "reached their goal within K steps (beyond the paper; 0: argmax Q)")
    p.add_argument("--relative-goals", action="store_true", default=None,
                   help="the UVFAs read (s, g - s) instead of (s, g), in the paper's setting too")
    p.add_argument("--hindsight-bound", action="store_true", default=None,
                   help="Q's target at least gamma^k where the row's own stored trajectory reached "
                        "its goal k steps on, in the paper's setting too (beyond the paper)")
    p.add_argument("--exact", action="store_true", default=None,
                   help="at every evaluation, the planner against exact references (exact.py): "
                        "MountainCar's decomposition (about a minute per evaluation), CartPole's "
                        "chosen segments run by pi_g on the exact dynamics")
    p.add_argument("--keep-agents", action="store_true", default=None,
                   help="keep every evaluation's planner agents, to plan again on any of them "
                        "(replan --step)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's setting alone: its goals, HER window and planner")
    p.add_argument("--quick", action="store_true", help="a tiny run of the same code path")
    p.add_argument("--out", help="a new or empty output folder (default runs/<env>/<time>)")
    a = p.parse_args(argv)
    if a.env not in ENVS and (error := _env_error(a.env)):
        raise SystemExit(_fail(error))
    preset = PRESETS.get(a.env, dict(steps=50_000, eval_every=10_000, seeds=3))  # the paper's
    settings = {**preset, **(QUICK if a.quick else {}), **(PAPER if a.paper else {}),
                **{f.name: getattr(a, f.name) for f in fields(Experiment)
                   if getattr(a, f.name, None) is not None and f.name != "env"}}
    if isinstance(settings["seeds"], int):  # a preset's count
        settings["seeds"] = tuple(range(settings["seeds"]))
    if a.eval_every is None:  # a preset's interval never exceeds the steps asked for
        settings["eval_every"] = min(settings["eval_every"], settings.get("steps", Experiment.steps))
    try:
        exp = Experiment(env=a.env, **settings)
    except ValueError as e:
        raise SystemExit(_fail(str(e)))
    if a.scheduler is not None and find_spec("distributed") is None:
        raise SystemExit(_fail("--scheduler needs Dask: pip install distributed"))
    if a.out == "":
        raise SystemExit(_fail("--out must name a folder"))
    out = a.out or os.path.join("runs", a.env.replace("/", "_"))
    try:
        out = out if a.out else _new_folder(out)
        os.makedirs(out, exist_ok=True)
        if os.listdir(out):
            raise SystemExit(_fail(f"output folder {out!r} is not empty: give a new one with --out"))
        probe = os.path.join(out, ".write-test")
        open(probe, "w").close()
        os.remove(probe)
    except OSError as e:
        raise SystemExit(_fail(f"output folder {out!r} is not writable: {e.strerror or e}"))
    return exp, out, a.scheduler


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SystemExit(_fail(message))


def _fail(message):
    print(f"run.py: error: {message}", file=sys.stderr)
    return 2


def _seeds(text):
    """--seeds: a count (5: seeds 0-4), a range (5-9) or a list (3,7) of seed numbers."""
    if re.fullmatch(r"\d+", text) and int(text) > 0:
        return tuple(range(int(text)))
    if m := re.fullmatch(r"(\d+)-(\d+)", text):
        if int(m[1]) <= int(m[2]):
            return tuple(range(int(m[1]), int(m[2]) + 1))
    elif re.fullmatch(r"\d+(,\d+)+", text):
        seeds = tuple(int(x) for x in text.split(","))
        if len(set(seeds)) == len(seeds):
            return seeds
    raise argparse.ArgumentTypeError(f"give a count (5), a range (5-9) or a list (3,7) of "
                                     f"distinct seeds, got {text!r}")


def _env_error(name):
    """Why the gymnasium id `name` cannot run here, or None: the agent needs a flat Box
    observation and Discrete actions 0..n-1."""
    if name not in gym.registry:
        # Which ids fit is known only by making each env: the cheap classic-control ones.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. that CartPole-v0 is out of date
            fit = [k for k, spec in gym.registry.items()
                   if "classic_control" in str(spec.entry_point) and _env_error(k) is None]
        return (f"unknown environment {name!r}; choose from {', '.join(ENVS)} or a registered "
                f"gymnasium id with a Box observation and Discrete actions (e.g. "
                f"{', '.join(fit)}) (or bench, replan)")
    try:
        env = gym.make(name)
    except Exception as e:  # e.g. a missing optional dependency of gymnasium
        return f"cannot make {name}: {str(e).splitlines()[0] if str(e) else repr(e)}"
    obs, act = env.observation_space, env.action_space
    if not (isinstance(obs, gym.spaces.Box) and len(obs.shape) == 1):
        return f"{name} has the observation space {obs}; run.py needs a flat Box"
    if not (isinstance(act, gym.spaces.Discrete) and act.start == 0):
        return f"{name} has the action space {act}; run.py needs Discrete actions"
    return None


def _new_folder(parent):
    """A new folder in parent named by the time, with -2, -3, ... if other runs took it."""
    os.makedirs(parent, exist_ok=True)
    stamp = os.path.join(parent, time.strftime("%Y%m%d-%H%M%S"))
    for path in itertools.chain([stamp], (f"{stamp}-{n}" for n in itertools.count(2))):
        try:
            os.mkdir(path)  # atomic: of two runs in the same second, one gets the next name
            return path
        except FileExistsError:
            pass


# ======================================================================================
# Beyond the paper: tools (replan, bench, the executor's internals). Nothing above needs them
# to be read, except that run_experiment submits its jobs through them.
# ======================================================================================


# ---- python run.py replan RUN: the planner variants on the saved agents --------------

REPLAN_FIELDS = ("path", "variant", "return", "worst", "true", "estimate", "converged", "preplan_s",
                 "cleanups")


def replan_one(task):
    """Evaluate one planner variant on one saved agent: mean return, the worst episode,
    the discounted return and the planner's estimate of it, and the time to pre-plan."""

    path, env_id, variant, episodes = task
    agent, arrays = Agent.load(path)
    plan = replace(PLANNERS[variant], reward_from_values=bool(arrays.get("reward_from_values", False)))
    planner, runs, preplan = plan_episodes(
        agent, plan, arrays["waypoints"], tuple(arrays["reward_range"]),
        gym.make(env_id), [10_000 + i for i in range(episodes)], arrays["delta"],
        terminal=arrays.get("terminal"))
    return {"path": path, "variant": variant, "return": runs[:, 0].mean(),
            "worst": runs[:, 0].min(), "true": runs[:, 1].mean(), "estimate": runs[:, 2].mean(),
            "converged": bool(planner.info["converged"]), "preplan_s": preplan,
            "cleanups": planner.cleanups if plan.deadline_factor is not None else 0}


def _check_agent(path, env):
    """A ValueError naming `path` unless it holds a goal-conditioned agent with waypoints,
    a reward range and delta for the states and actions of `env`."""

    agent, arrays = Agent.load(path)
    dims = (env.observation_space.shape[0], env.action_space.n)
    if agent.R is None:
        raise ValueError(f"{path}: a standard-RL agent (no R-network): nothing to plan with")
    if (agent.state_dim, agent.n_actions) != dims:
        raise ValueError(f"{path}: an agent for {agent.state_dim}-dimensional states and "
                         f"{agent.n_actions} actions, but the run's environment {env.spec.id} "
                         f"has {dims[0]} and {dims[1]}")
    waypoints, reward_range = arrays.get("waypoints"), arrays.get("reward_range")
    if waypoints is None or waypoints.ndim != 2 or waypoints.shape[1:] != dims[:1] \
            or len(waypoints) == 0:
        raise ValueError(f"{path}: no waypoints of {dims[0]}-dimensional states saved with "
                         "the agent")
    if reward_range is None or reward_range.shape != (2,) \
            or not np.all(np.isfinite(reward_range)):
        raise ValueError(f"{path}: no finite reward range (lo, hi) saved with the agent")
    delta = arrays.get("delta")
    if delta is None or delta.shape != dims[:1] or not np.all(delta > 0):
        raise ValueError(f"{path}: no positive delta (the reach test's scale) saved with the agent")
    terminal = arrays.get("terminal")
    if terminal is not None and (terminal.dtype != bool or terminal.shape != (len(waypoints),)):
        raise ValueError(f"{path}: the saved terminal mask must mark each of the "
                         f"{len(waypoints)} waypoints, got {terminal.dtype} {terminal.shape}")


def replan(run_dir, episodes=20, jobs=0, step=None):
    """python run.py replan RUN: every planner variant on the final planner agents of a
    run (the same agents and waypoints for each variant), as replan.md and replan.csv;
    with --step N on the agents kept at step N (--keep-agents), as replan_stepN.md/.csv.
    A file that cannot be replanned is listed and left out; exit code 2 if there is one."""

    suffix = "" if step is None else f"_step{step}"
    pattern = f"seed*_planner{suffix}.npz"
    paths = sorted(glob.glob(os.path.join(run_dir, pattern)))
    if not paths:
        kept = "" if step is None else " (agents are kept at every evaluation with --keep-agents)"
        raise SystemExit(_fail(f"no {pattern} in {run_dir!r}: give a run's folder{kept}"))
    try:
        env_name = _run_config(run_dir)["settings"]["env"]
        env = gym.make(ENVS[env_name])
    except (OSError, ValueError, gym.error.Error) as e:
        raise SystemExit(_fail(f"cannot read the run's config.json in {run_dir!r}: {e}"))
    bad = {}
    for path in paths:
        try:
            _check_agent(path, env)
        except (OSError, ValueError) as e:
            bad[path] = str(e)
    good = [p for p in paths if p not in bad]
    if not good:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise SystemExit(_fail(f"no agent in {run_dir!r} can be replanned: {bad[paths[0]]}{more}"))
    tasks = [(p, env.spec.id, v, episodes) for v in PLANNERS for p in good]
    _blas_threads_of_new_processes(1)
    results = []
    with ProcessPoolExecutor(jobs or os.cpu_count(), mp_context=get_context("spawn")) as pool:
        for task, future in [(t, pool.submit(replan_one, t)) for t in tasks]:
            try:
                results.append(future.result())
            except ValueError as e:  # e.g. a diverged agent's non-finite values
                bad.setdefault(task[0], f"{task[0]}: planner {task[2]}: {e}")
    results = [r for r in results if r["path"] not in bad]  # every variant on the same agents
    at = "" if step is None else f" at step {step}"
    lines = [f"# {env.spec.id}: planner variants on the agents of {run_dir}{at}",
             f"({len(paths) - len(bad)} seeds, {episodes} episodes each; mean +- std over "
             "seeds)", "",
             "| variant | return | worst episode | discounted return | estimate V(s0) | "
             "converged | pre-plan s | edges cleaned up |", "|---|---|---|---|---|---|---|---|"]
    for v in PLANNERS:
        rs = [r for r in results if r["variant"] == v]
        col = lambda k: np.array([r[k] for r in rs], float)
        if rs:
            lines.append(f"| {v} | {col('return').mean():.1f} +- {col('return').std():.1f} | "
                         f"{col('worst').mean():.0f} | "
                         f"{col('true').mean():.1f} +- {col('true').std():.1f} | "
                         f"{col('estimate').mean():.1f} +- {col('estimate').std():.1f} | "
                         f"{int(col('converged').sum())}/{len(rs)} | "
                         f"{col('preplan_s').mean():.1f} | {col('cleanups').mean():.1f} |")
    if bad:
        lines += ["", "Not replanned:"] + [f"- {message}" for message in bad.values()]
    text = "\n".join(lines) + "\n"
    table = io.StringIO()
    writer = csv.DictWriter(table, REPLAN_FIELDS)
    writer.writeheader()
    writer.writerows(results)
    atomic_write(os.path.join(run_dir, f"replan{suffix}.csv"), table.getvalue())
    atomic_write(os.path.join(run_dir, f"replan{suffix}.md"), text)
    print(text)
    for message in bad.values():
        _fail(message)
    return 2 if bad else 0


# ---- python run.py bench: the two hot paths and the training loop --------------------

def _timed(fn, repeats):
    """(median, min, max) seconds of `repeats` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), min(times), max(times)


def _bench_agent(quick, seed=0):
    """CartPole, a fresh agent with the paper's network (with --quick QUICK's tiny one),
    an empty buffer, delta and the random stream."""

    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    cfg = AgentConfig(hidden=QUICK["hidden"]) if quick else AgentConfig()
    agent = Agent(4, 2, cfg, rng)
    return env, agent, ReplayBuffer(100_000, 4), goal_scale(env, rng, cfg.delta_steps), rng


def _train_steps(env, agent, buffer, delta, rng, steps):
    done = 0
    while done < steps:
        done += goal_episode(env, agent, buffer, delta, rng, max_steps=steps - done)[0]


def bench_training(quick, agent_path=None):
    """Updates/s of Agent.update and steps/s of the whole loop of Algorithm 1 (CartPole,
    the paper's network, with --quick a tiny one), in this process's BLAS threads."""
    env, agent, buffer, delta, rng = _bench_agent(quick)
    steps = 300 if quick else 3000  # --quick: enough waypoints for bench_planning's N=200
    _train_steps(env, agent, buffer, delta, rng, steps)  # fills the buffer, trains a little
    batches = [buffer.sample(agent.cfg.batch_size, rng) for _ in range(steps)]
    upd = _timed(lambda: [agent.update(b) for b in batches], 2 if quick else 5)
    loop = _timed(lambda: _train_steps(env, agent, buffer, delta, rng, steps), 2 if quick else 3)
    if agent_path:
        agent.save(agent_path, waypoints=buffer.sample_states(2000, rng))
    ensemble = Agent(4, 2, replace(agent.cfg, critics=3), rng)  # --critics 3, the same batches
    some = batches[:steps // 6]
    upd3 = _timed(lambda: [ensemble.update(b) for b in some], 2 if quick else 3)
    out = {"network": "-".join(map(str, agent.cfg.hidden)),
           "updates_per_s": steps / upd[0], "updates_per_s_min": steps / upd[2],
           "updates_per_s_max": steps / upd[1], "steps_per_s": steps / loop[0],
           "steps_per_s_min": steps / loop[2], "steps_per_s_max": steps / loop[1],
           "updates_per_s_critics3": len(some) / upd3[0]}
    b = np.ones((400, 300), np.float32)
    for rows in (32, 4096):  # the update's widest layer, and the pre-plan's, on 1 thread
        a, repeat = np.ones((rows, 400), np.float32), 100 if rows == 32 else 1
        gemm = _timed(lambda: [a @ b for _ in range(repeat)], 5 if quick else 20)
        out[f"sgemm_gflops_1thread_rows{rows}"] = 2 * rows * 400 * 300 * repeat / gemm[0] / 1e9
    return out


def bench_parallel(quick):
    """Steps/s of one training process, for the seeds-in-parallel measurement."""
    env, agent, buffer, delta, rng = _bench_agent(quick)
    steps = 300 if quick else 2000
    t = time.perf_counter()
    _train_steps(env, agent, buffer, delta, rng, steps)
    return steps / (time.perf_counter() - t)


def bench_planning(quick, agent_path):
    """Pre-plan (pairwise evaluation of the four networks), the DP and acting, against the
    sgemm rate of the network's widest layer measured here, in this process's threads.
    The default planner also by policy iteration (`dp_policy_*`, and how many of its actions
    on the last 200 states differ from the iteration's), its own pre-plan on the pairs that
    can be selected (`preplan_default_*`) and its acting with every network on every pair
    (`act_ms_default_all_pairs_*`, the reference)."""

    agent, arrays = Agent.load(agent_path)
    states = arrays["waypoints"]
    chunk = 4096
    a = np.ones((chunk, 400), np.float32)
    b = np.ones((400, 300), np.float32)
    gemm = _timed(lambda: a @ b, 5 if quick else 20)
    out = {"sgemm_gflops": 2 * chunk * 400 * 300 / gemm[0] / 1e9}
    sizes = agent.Q.online.sizes
    flop_per_pair = 4 * sum(2 * m * n for m, n in zip(sizes[:-1], sizes[1:]))
    sizes_n = (100, 200) if quick else (250, 500, 1000, 2000)
    for n in sizes_n:
        W = states[:n]
        med, lo, hi = _timed(lambda: pair_values(agent, W, W), 1 if quick else 3)
        tracemalloc.start()
        pv = pair_values(agent, W, W)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        result_mb = sum(x.nbytes for x in pv.values()) / 2**20
        out.update({f"preplan_s_N{n}": med, f"preplan_s_min_N{n}": lo, f"preplan_s_max_N{n}": hi,
                    f"preplan_gflops_N{n}": n * n * flop_per_pair / med / 1e9,
                    f"preplan_peak_mb_N{n}": peak / 2**20 - result_mb})
    n = sizes_n[-2] if not quick else sizes_n[-1]  # N = 1000 (200 with --quick)
    W = states[:n]
    default = PLANNERS[Experiment.planner]
    cutoff = default.cutoff(agent.cfg.gamma)
    own = _timed(lambda: pair_values(agent, W, W, cutoff=cutoff), 1 if quick else 3)
    usable = pair_values(agent, W, W, cutoff=cutoff)["usable"]
    out.update({f"preplan_default_s_N{n}": own[0], f"preplan_default_usable_N{n}": float(usable.mean())})
    pv = pair_values(agent, W, W)
    planners = {}
    for dp_key, act_key, plan in (("dp", "act_ms_default", default),
                                 ("dp_policy", "act_ms_default_policy", replace(default, solver="policy")),
                                 ("dp_paper", "act_ms", PLANNERS["paper"])):
        t = time.perf_counter()  # the DP, and R's projection onto its bounds if any
        planner = planners[dp_key] = make_planner(agent, W, (1.0, 1.0), plan, preplanned=pv,
                                                  warn=False)  # reported as dp_converged
        dp = time.perf_counter() - t
        info = planner.info
        act = _timed(lambda: planner.act(states[-1]), 5 if quick else 50)
        out.update({f"{dp_key}_ms_per_iter_N{n}": 1e3 * dp / info["iterations"], f"{dp_key}_s_N{n}": dp,
                    f"{dp_key}_iters_N{n}": info["iterations"],
                    f"{dp_key}_converged_N{n}": info["converged"], f"{act_key}_N{n}": 1e3 * act[0]})
    reference = make_planner(agent, W, (1.0, 1.0), replace(default, solver="policy"),
                             preplanned=pv, all_pairs=True)
    out[f"act_ms_default_all_pairs_N{n}"] = 1e3 * _timed(lambda: reference.act(states[-1]),
                                                         5 if quick else 50)[0]
    probe = states[-200:]
    out[f"dp_policy_actions_differ_N{n}"] = sum(planners["dp"].act(s) != planners["dp_policy"].act(s)
                                                for s in probe)
    return out


def _in_process(fn, *args, threads=1, processes=1):
    """Run fn(*args) in `processes` fresh processes at once, each with `threads` BLAS threads."""
    _blas_threads_of_new_processes(threads)
    with ProcessPoolExecutor(processes, mp_context=get_context("spawn")) as pool:
        return [f.result() for f in [pool.submit(fn, *args) for _ in range(processes)]]


def bench(quick, out_path="bench.json"):
    """python run.py bench: print one table and write bench.json (a flat object)."""
    cores = os.cpu_count() or 1

    def measure():
        with tempfile.TemporaryDirectory() as tmp:
            agent_path = os.path.join(tmp, "agent.npz")
            r = _in_process(bench_training, quick, agent_path)[0]
            r.update(_in_process(bench_planning, quick, agent_path, threads=cores)[0])
        one = _in_process(bench_parallel, quick)[0]
        both = _in_process(bench_parallel, quick, processes=2)
        return {**r, "parallel_steps_per_s_1": one, "parallel_steps_per_s_2": sum(both),
                "parallel_speedup": sum(both) / one}

    r, stolen = _steal_during(measure)
    r.update(cores=cores, blas=_blas_name(), quick=quick, cpu_stolen=stolen)
    atomic_write(out_path, json.dumps(r, indent=2))
    rows = [(f"update (batch 32, {r['network']}, Q and R), 1 thread",
             f"{r['updates_per_s']:.0f} updates/s",
             f"[{r['updates_per_s_min']:.0f}, {r['updates_per_s_max']:.0f}]"),
            ("training loop of Algorithm 1, 1 thread", f"{r['steps_per_s']:.0f} steps/s",
             f"{r['steps_per_s'] / r['updates_per_s']:.0%} of update rate"),
            ("update with an ensemble of 3 critics (--critics 3), 1 thread",
             f"{r['updates_per_s_critics3']:.0f} updates/s",
             f"{r['updates_per_s'] / r['updates_per_s_critics3']:.2f}x the time of one critic's"),
            (f"sgemm 4096x400 @ 400x300, {cores} threads", f"{r['sgemm_gflops']:.0f} GFLOP/s", ""),
            ("sgemm 4096x400 @ 400x300, 1 thread", f"{r['sgemm_gflops_1thread_rows4096']:.0f} GFLOP/s",
             f"32x400 @ 400x300 (the update's): {r['sgemm_gflops_1thread_rows32']:.0f} GFLOP/s")]
    for n in sorted(int(k[len("preplan_s_N"):]) for k in r if k.startswith("preplan_s_N")):
        rows.append((f"pre-plan N={n}, 4 networks, {cores} threads", f"{r[f'preplan_s_N{n}']:.2f} s",
                     f"{r[f'preplan_gflops_N{n}']:.0f} GFLOP/s = "
                     f"{r[f'preplan_gflops_N{n}'] / r['sgemm_gflops']:.0%} of sgemm, "
                     f"peak +{r[f'preplan_peak_mb_N{n}']:.0f} MB"))
    n = 200 if quick else 1000
    rows += [(f"waypoint DP N={n}, default planner ({Experiment.planner})",
              f"{r[f'dp_ms_per_iter_N{n}']:.2f} ms/iteration",
              f"{r[f'dp_iters_N{n}']} iterations, converged {r[f'dp_converged_N{n}']}"),
             (f"waypoint DP N={n}, paper's planner (Eq. 7, iterate)",
              f"{r[f'dp_paper_ms_per_iter_N{n}']:.2f} ms/iteration",
              f"{r[f'dp_paper_iters_N{n}']} iterations, converged {r[f'dp_paper_converged_N{n}']}"),
             (f"acting N={n} (Algorithm 2 step), paper's planner", f"{r[f'act_ms_N{n}']:.1f} ms/step",
              "Q and R online"),
             (f"acting N={n}, default planner ({Experiment.planner})",
              f"{r[f'act_ms_default_N{n}']:.1f} ms/step",
              f"R, Q', R' on the selectable pairs only; on every pair: "
              f"{r[f'act_ms_default_all_pairs_N{n}']:.1f} ms"),
             (f"pre-plan N={n}, default planner", f"{r[f'preplan_default_s_N{n}']:.2f} s",
              f"R, Q', R' on the {r[f'preplan_default_usable_N{n}']:.0%} of pairs that can be "
              f"selected"),
             (f"waypoint DP N={n}, default planner by policy iteration",
              f"{r[f'dp_policy_s_N{n}']:.2f} s",
              f"{r[f'dp_policy_iters_N{n}']} policy steps; value iteration: "
              f"{r[f'dp_s_N{n}']:.2f} s; actions that differ on 200 states: "
              f"{r[f'dp_policy_actions_differ_N{n}']}"),
             ("two seeds in parallel vs one", f"{r['parallel_speedup']:.2f}x",
              f"{r['parallel_steps_per_s_2']:.0f} vs {r['parallel_steps_per_s_1']:.0f} steps/s")]
    print(f"| measurement | value | notes |\n|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    stolen = "unknown" if r["cpu_stolen"] is None else f"{r['cpu_stolen']:.0%}"
    print(f"\nBLAS: {r['blas']}; median of repeats after a warm-up, [min, max]; CPU time taken "
          f"by other virtual machines during the benchmark (steal): {stolen}; written to {out_path}")
    return 0


def _steal_during(fn, stat="/proc/stat"):
    """fn() and the share of all CPU time that a hypervisor gave to other machines while it
    ran (Linux's steal column; None where `stat` cannot be read): on a shared host, the
    timings it overlaps are slower than the hardware allows."""
    def jiffies():  # (steal, total) of user nice system idle iowait irq softirq steal
        try:
            with open(stat) as f:
                j = [int(x) for x in f.readline().split()[1:9]]
            return j[7], sum(j)
        except (OSError, ValueError, IndexError):
            return None

    before, result, after = jiffies(), fn(), jiffies()
    if before is None or after is None or after[1] <= before[1]:
        return result, None
    return result, (after[0] - before[0]) / (after[1] - before[1])


def _blas_name():
    try:
        cfg = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{cfg.get('name')} {cfg.get('version')}"
    except Exception:  # the build information is optional in NumPy
        return "unknown"


# ---- where the jobs run: local processes or a Dask cluster, reporting through files ----

def _run_jobs(tasks, out, pool, stopped):
    """Submit every task to the executor `pool` and wait for the jobs, merging their rows
    into metrics.csv and showing each new evaluation, until all have ended or a signal
    came (`stopped`); then the jobs not started are cancelled and the running ones ended.
    Returns the failed jobs as (seed, method, traceback)."""
    os.makedirs(os.path.join(out, JOBS))
    futures = {pool.submit(run_job, spec): (spec["seed"], spec["method"]) for spec in tasks}
    pending, failed, local = set(futures), [], isinstance(pool, ProcessPoolExecutor)
    sizes, shown, t0 = {}, set(), time.time()

    def merge():  # metrics.csv again if a job has written rows; their new evaluations shown
        now = {path: os.path.getsize(path) for path in glob.glob(job_csv(out, "*", "*"))}
        if now != sizes:
            sizes.update(now)
            for path, rows in merge_rows(out).items():
                for step, evaluation in itertools.groupby(rows, key=lambda r: r["step"]):
                    if (path, step) not in shown:
                        shown.add((path, step))
                        print(progress_line(list(evaluation), (time.time() - t0) / 60), flush=True)
    try:
        while pending and not stopped:  # the timeout: a signal is acted on within 0.5 s
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                error = None if stopped else _error(future)  # a worker ended by the signal
                if error:
                    failed.append((*futures[future], error))
            merge()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # a second Ctrl-C
            signal.signal(sig, signal.SIG_IGN)  # must not cut writing what was measured
        if pending:
            open(_stop_file(out), "w").close()  # a job on a cluster ends at its next episode
            if local:  # local jobs end at once; the pool then fails their futures itself
                for p in multiprocessing.active_children():  # (a cancelled one would race it)
                    p.terminate()
            else:
                for future in pending:
                    future.cancel()
        merge_rows(out)
    if local or not pending:  # jobs still running on a cluster must see the stop file
        with suppress(FileNotFoundError):
            os.remove(_stop_file(out))
    return failed


def _error(future):
    """None for a job that ended well, else the traceback of what ended it: an exception
    in the job (with the worker's traceback), the worker's death, or the cluster's."""
    e = future.exception()
    return None if e is None else "".join(traceback.format_exception(e))


@contextmanager
def make_executor(jobs, scheduler=None, threads=1):
    """A concurrent.futures.Executor for independent jobs: `jobs` fresh local processes
    with `threads` BLAS threads each, or the Dask cluster at the address `scheduler`
    (whose workers need this folder on their path and the run folder on a shared disk)."""
    if scheduler:
        import distributed  # optional (not in requirements.txt): only a cluster run needs it
        try:
            client = distributed.Client(scheduler, timeout=10)
        except (OSError, ValueError) as e:
            raise SystemExit(_fail(f"cannot reach the Dask scheduler {scheduler!r}: {e}"))
        with client:
            yield client.get_executor()
        return
    _blas_threads_of_new_processes(threads)
    with ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=_worker_init,
                             initargs=(os.getpid(),)) as pool:
        yield pool


def _worker_init(parent):
    """A local worker process: Ctrl-C and a closed terminal are the main process's to
    handle, and the worker ends when the main process is gone (SIGKILL, a crash), for it
    would go on training and rewriting the run's agents after metrics.csv has stopped."""
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


JOBS = "jobs"  # the run folder's subfolder of the jobs' rows, one CSV per (seed, method)
FIELDS = ("seed", "method", "step", "metric", "value")


def run_job(spec):
    """One (seed, method) job, wherever it runs: `run_method` with the BLAS threads that
    its executor gives it. Its rows are in its CSV (`job_csv`)."""
    set_blas_threads(spec.get("blas_threads", 1))
    run_method(spec)


def job_csv(out, seed, method):
    return os.path.join(out, JOBS, f"seed{seed}_{method}.csv")


def append_rows(path, rows):
    """Append metric rows to the CSV at `path`, its header first if it is new."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def merge_rows(out):
    """metrics.csv of the run folder `out`: the rows of every job's CSV, one job after
    another, leaving out a last line cut short by a kill; returns {job CSV: its rows}.
    A folder without the jobs' CSVs (a run from before them) keeps its metrics.csv."""
    if not os.path.isdir(os.path.join(out, JOBS)):
        return {}
    jobs = {}
    for path in sorted(glob.glob(job_csv(out, "*", "*"))):
        with open(path, newline="") as f:
            text = f.read()
        jobs[path] = list(csv.DictReader(io.StringIO(text[:text.rfind("\n") + 1])))
    merged = io.StringIO()
    writer = csv.DictWriter(merged, FIELDS)
    writer.writeheader()
    for rows in jobs.values():
        writer.writerows(rows)
    atomic_write(os.path.join(out, "metrics.csv"), merged.getvalue())
    return jobs


def _stop_file(out):
    return os.path.join(out, JOBS, "stop")


def stop_requested(out):
    """Whether the run in the folder `out` was interrupted (`_run_jobs`)."""
    return os.path.exists(_stop_file(out))


def progress_line(rows, minutes):
    """One evaluation's line of progress: the job, its step, the returns of each method or
    planner variant it evaluated, and the minutes since the run started."""
    by_method = {}
    for r in rows:
        if r["metric"] in ("external_return", "gc_return"):
            by_method.setdefault(r["method"], []).append(f"{r['metric']} {float(r['value']):.4g}")
    returns = "; ".join(f"{method} {' '.join(values)}" for method, values in by_method.items())
    return (f"seed {rows[0]['seed']}  {rows[0]['method']:<14} step {rows[0]['step']:>7}  "
            f"{returns}  ({minutes:.1f} min)")


# ---- the machine a result comes from -------------------------------------------------

def _versions():
    return {"python": platform.python_version(), "numpy": np.__version__,
            "gymnasium": gym.__version__, "matplotlib": version("matplotlib"),
            "platform": platform.platform(), **machine()}


def machine():
    """The CPU and the BLAS kernel that made a result: the same seed gives the same numbers
    only on the same kernel (an FMA kernel rounds a product differently from another)."""
    cpu, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            info = dict((k.strip(), v.strip()) for k, v in
                        (line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines()
                         if ":" in line))
        cpu, flags = info.get("model name", cpu), set(info.get("flags", "").split())
    except (OSError, ValueError):
        pass
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2" if flags else "unknown"
    return {"cpu": f"{cpu} ({isa})", "blas_kernel": blas_kernel()}


def blas_kernel():
    """OpenBLAS's kernel for this CPU (OPENBLAS_CORETYPE picks another), read from the
    library NumPy loaded; "unknown" for another BLAS."""
    corename = _openblas("get_corename")
    if corename is None:
        return "unknown"
    corename.restype = ctypes.c_char_p
    return f"OpenBLAS {corename().decode()}"


def set_blas_threads(n):
    """The BLAS threads of this process from now on (OpenBLAS; others keep theirs), and
    the number it had (None for another BLAS). A job sets its own: a product is summed
    differently with another number of threads."""
    get_threads, set_threads = _openblas("get_num_threads"), _openblas("set_num_threads")
    if set_threads is None:
        return None
    before = get_threads() if get_threads is not None else None
    set_threads(int(n))
    return before


def _openblas(function):
    """The OpenBLAS function of that name in the library NumPy loaded (its builds prefix
    and suffix the names), or None."""
    try:
        with open("/proc/self/maps") as f:
            libs = sorted({line.split()[-1] for line in f if "openblas" in line.lower()})
    except OSError:
        libs = []
    for path in libs:
        for name in (f"scipy_openblas_{function}64_", f"scipy_openblas_{function}",
                     f"openblas_{function}64_", f"openblas_{function}"):
            try:
                return getattr(ctypes.CDLL(path), name)
            except (OSError, AttributeError):
                continue
    return None


def _blas_threads_of_new_processes(n):
    """BLAS threads of the processes spawned from now on (read when they import NumPy)."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


if __name__ == "__main__":
    # As the module `run`: a cluster pickles the jobs by reference to it, not to __main__.
    import run
    sys.exit(run.main())
