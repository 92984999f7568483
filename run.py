"""Reproduce the experiments of Sec. 4 (Figure 1 a-f) on CartPole-v1 and MountainCar-v0.

    python run.py cartpole                 # the default experiment (README: wall time)
    python run.py mountaincar --bias       # with the maximisation-bias study of Sec. 4.3
    python run.py cartpole --ablation      # every planner variant on the same agents
    python run.py cartpole --quick         # a tiny run of the same code path

Every seed trains the goal-conditioned agent of Algorithm 1, evaluated by waypoint
planning (Algorithm 2) as method `planner` (the variant --planner) and, on the same
agent, waypoints and start states, by the paper's planner as `planner:paper` (with
--ablation by every variant of PLANNERS as `planner:<name>`); the standard-RL baseline
of Sec. 4.2 as `dqn`; with --bias also the agent without the TD3-style correction
(Eq. 5 and Eq. 3 instead of Eq. 6 and Eq. 7) as `planner_noclip`; with the goal options
of Sec. 5 (--goals, --chain) also the agent with the paper's goals as `planner_paper`.
One method of one seed is one call `run_method(spec) -> rows`; they run in parallel
processes.
"""
import argparse
import csv
import json
import os
import platform
import queue
import signal
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from multiprocessing import get_context

import numpy as np

ENVS = {"cartpole": "CartPole-v1", "mountaincar": "MountainCar-v0"}
METRICS = ("gc_return", "external_return", "gc_value_true", "gc_value_est",
           "ext_value_true", "ext_value_est")


@dataclass
class Settings:
    """One experiment: what is trained, for how long, and how it is evaluated."""
    env: str = "cartpole"
    steps: int = 50_000          # environment steps (= updates) per method and seed
    eval_every: int = 5_000      # evaluate after every this many steps
    seeds: int = 3               # seeds 0 .. seeds-1 (the paper: 5)
    jobs: int = 0                # parallel processes; 0 = number of cores
    waypoints: int = 1000        # N, waypoints sampled from the replay buffer (Sec. 4.2)
    plan_episodes: int = 10      # planner and baseline episodes per evaluation
    gc_episodes: int = 100       # goal episodes per evaluation of pi_g (Fig. 1a/1b)
    bias: bool = False           # also train planner_noclip (Sec. 4.3)
    hidden: tuple = (400, 300)   # hidden layer widths (Sec. 4.1)
    planner: str = "bounds+cutoff+pessimistic"  # the variant of method `planner` (PLANNERS)
    ablation: bool = False       # also evaluate every planner of PLANNERS on the same agent
    goals: str = "local"         # goal selection: "local" (the paper), "frontier", "mixed"
    chain: bool = False          # goal chaining without reset (beyond the paper)


PRESETS = {
    "cartpole": dict(steps=50_000, eval_every=10_000, seeds=3),
    "mountaincar": dict(steps=100_000, eval_every=10_000, seeds=3),
}
QUICK = dict(steps=600, eval_every=300, seeds=2, waypoints=40, plan_episodes=2,
             gc_episodes=10, hidden=(32, 32))

PLANNERS = {  # the planner variants of --planner, --ablation and `replan` (Config fields)
    "paper": {},                                           # Eq. 7, iterated, as in the paper
    "bounds": dict(plan_bounds=True),                      # + R projected onto its bounds
    "bounds+cutoff": dict(plan_bounds=True, plan_max_segment=20),      # + trusted pairs only
    "bounds+cutoff+policy": dict(plan_bounds=True, plan_max_segment=20,
                                 plan_solver="policy"),    # + Eq. 7 by policy iteration
    "bounds+cutoff+pessimistic": dict(plan_bounds=True, plan_max_segment=20,
                                      plan_pessimistic=True),  # + the min selects, too
}

_queue = None  # where a worker sends progress and rows; set in each worker process


def _send(kind, **message):
    if _queue is not None:
        _queue.put((kind, message))


# ---- one seed ------------------------------------------------------------------------

def methods_of(s):
    """The methods trained under the settings s (Sec. 4.2, and Sec. 4.3 with --bias); with
    goal options beyond the paper also `planner_paper`, the agent with the paper's goals."""
    beyond = s.goals != "local" or s.chain
    return (["planner", "dqn"] + (["planner_noclip"] if s.bias else [])
            + (["planner_paper"] if beyond else []))


def run_method(spec):
    """Train and evaluate one method for one seed, saving a goal-conditioned agent;
    returns the metric rows {seed, method, step, metric, value}. Deterministic in the
    seed: spec = {"settings": asdict(Settings), "seed": int, "method": str, "out": folder}."""
    import gymnasium as gym
    from gcplan import goal_scale, Config

    s, seed = Settings(**spec["settings"]), spec["seed"]
    delta = goal_scale(gym.make(ENVS[s.env]), np.random.default_rng([seed, 0]),
                       Config().delta_steps)
    return train_method(spec["method"], s, seed, delta, spec["out"])


def run_seed(spec):
    """Every method of one seed, one after the other: spec as for `run_method`, without
    "method". The experiment runs the (seed, method) pairs in parallel instead."""
    return [row for method in methods_of(Settings(**spec["settings"]))
            for row in run_method({**spec, "method": method})]


def planner_config(cfg, name):
    """cfg with the planner fields (plan_*) of the variant PLANNERS[name], the others at
    their defaults."""
    from gcplan import Config
    default = {f.name: getattr(Config(), f.name) for f in fields(Config) if f.name.startswith("plan_")}
    return replace(cfg, **{**default, **PLANNERS[name]})


def make_config(s, method):
    """The gcplan.Config that `method` trains with under the settings s."""
    from gcplan import Config
    paper_goals, clipped = method == "planner_paper", method != "planner_noclip"
    planner = {**PLANNERS[s.planner], **({} if clipped else {"plan_pessimistic": False})}
    return Config(hidden=tuple(s.hidden), clipped=clipped, **planner,
                  goals="local" if paper_goals else s.goals, goal_chain=s.chain and not paper_goals)


def train_method(method, s, seed, delta, out):
    """Train one method for s.steps environment steps, evaluating every s.eval_every."""
    import gymnasium as gym
    from gcplan import Agent, dqn_episode, goal_episode
    from replay import ReplayBuffer

    env, eval_env = gym.make(ENVS[s.env]), gym.make(ENVS[s.env])
    cfg = make_config(s, method)
    # Both goal-conditioned variants start from the same networks and random stream.
    rng = np.random.default_rng([seed, 2 if method == "dqn" else 1])
    state_dim = env.observation_space.shape[0]
    agent = Agent(state_dim, env.action_space.n, cfg, rng, goal_conditioned=method != "dqn")
    buffer = ReplayBuffer(min(cfg.buffer_size, s.steps), state_dim)
    rows, latest, step, next_eval, start = [], {}, 0, s.eval_every, None
    t0 = last_sent = time.time()
    while step < s.steps:
        budget = min(next_eval, s.steps) - step
        if method == "dqn":
            n, _ = dqn_episode(env, agent, buffer, rng, max_steps=budget)
        else:  # start: where a goal chain goes on (cfg.goal_chain), None for a reset
            n, _, start = goal_episode(env, agent, buffer, delta, rng, max_steps=budget,
                                       start=start)
        step += n
        if step >= next_eval or step == s.steps:
            # Common random numbers: planner and planner_noclip see the same goals,
            # waypoints are drawn alike, and plan episodes start from the same states.
            results, waypoints = evaluate(method, agent, buffer, eval_env, delta, s,
                                          np.random.default_rng([seed, 3, step]))
            new = [dict(seed=seed, method=name, step=step, metric=m, value=v)
                   for name, metrics in results.items() for m, v in metrics.items()]
            if waypoints is not None:
                agent.save(os.path.join(out, f"seed{seed}_{method}.npz"), waypoints=waypoints,
                           delta=delta, reward_range=buffer.reward_range())
            rows += new
            latest = results[method]
            _send("rows", rows=new)
            next_eval += s.eval_every
        now = time.time()
        if now - last_sent > 0.5 or step >= s.steps:
            _send("progress", seed=seed, method=method, step=step, total=s.steps,
                  sps=step / max(now - t0, 1e-9), latest=latest)
            last_sent = now
    return rows


def evaluate(method, agent, buffer, env, delta, s, rng):
    """The evaluation of Sec. 4: returns ({method: metrics}, waypoints or None); with
    --ablation also a `planner:<variant>` entry for every planner of PLANNERS."""
    from gcplan import dqn_evaluate, gc_evaluate
    from planner import pair_values

    # Exploration (Sec. 5): how many training episodes ended in a terminal state
    # (MountainCar's flag, CartPole's fallen pole); the buffer holds min(buffer_size,
    # steps) transitions, every one of them unless buffer_size is set below the steps.
    terminations = float(buffer.terminated[:len(buffer)].sum())
    if method == "dqn":
        return {method: {"external_return": dqn_evaluate(env, agent, rng, s.plan_episodes),
                         "train_terminations": terminations}}, None
    gc_true, gc_est = gc_evaluate(env, agent, delta, rng, s.gc_episodes)
    waypoints = buffer.sample_states(s.waypoints, rng)
    seeds = [int(x) for x in rng.integers(2**31, size=s.plan_episodes)]
    t = time.perf_counter()
    preplanned = pair_values(agent, waypoints, waypoints, targets=agent.cfg.clipped)
    preplan_s = time.perf_counter() - t
    variants = {method: agent.cfg}
    if method == "planner":  # the paper's planner always, every variant with --ablation
        names = PLANNERS if s.ablation else ["paper"]
        variants.update({f"planner:{k}": planner_config(agent.cfg, k) for k in names})
    results = {}
    for name, cfg in variants.items():
        same = [k for k in results if variants[k] == cfg]  # e.g. the default in --ablation
        if same:
            results[name] = dict(results[same[0]])
            continue
        results[name] = plan_evaluate(agent, cfg, waypoints, buffer.reward_range(), preplanned,
                                      env, seeds)
        results[name]["plan_seconds"] += preplan_s
    results[method].update(gc_return=gc_true, gc_value_true=gc_true, gc_value_est=gc_est,
                           train_terminations=terminations)
    return results, waypoints


def plan_evaluate(agent, cfg, waypoints, reward_range, preplanned, env, seeds):
    """Waypoint planning (Algorithm 2) with the planner variant `cfg`: one episode per
    seed, re-planning at every step (Sec. 4.2). Mean return, the discounted return and
    the planner's estimate V(s_0) of it (Sec. 4.3), whether the DP converged, and the
    seconds of the DP and the episodes."""
    from planner import Planner, plan_episode

    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # reported as plan_converged
        planner = Planner(agent, waypoints, reward_range, cfg=cfg, preplanned=preplanned)
    runs = np.array([plan_episode(env, planner, seed) for seed in seeds])
    return {"external_return": float(runs[:, 0].mean()), "ext_value_true": float(runs[:, 1].mean()),
            "ext_value_est": float(runs[:, 2].mean()),
            "plan_converged": float(planner.info["converged"]),
            "plan_iterations": float(planner.info["iterations"]),
            "plan_seconds": time.perf_counter() - t}


# ---- results: figures and summary ------------------------------------------------------

def read_metrics(path):
    """metrics.csv as a dict (method, metric) -> {seed: (steps, values)}."""
    table = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            key = (row["method"], row["metric"])
            steps, values = table.setdefault(key, {}).setdefault(int(row["seed"]), ([], []))
            steps.append(int(row["step"]))
            values.append(float(row["value"]))
    return table


def _curve(per_seed):
    """Mean and std over seeds at the steps that every seed has reached."""
    common = sorted(set.intersection(*(set(st) for st, _ in per_seed.values())))
    values = np.array([[dict(zip(st, v))[x] for x in common] for st, v in per_seed.values()])
    return np.array(common), values.mean(0), values.std(0)


LABELS = {"planner": "Waypoint-based planning", "dqn": "Standard RL",
          "planner_noclip": "Waypoint-based planning, no TD3 correction",
          "planner_paper": "Waypoint-based planning, the paper's goals"}
FIGURES = [  # file, title, y label, [(method, metric, label)]
    ("gc_return.png", "Goal-conditioned RL (Fig. 1a/1b)", "discounted goal-conditioned return",
     [("planner", "gc_return", "UVFA with TD3 correction"),
      ("planner_noclip", "gc_return", "UVFA without"),
      ("planner_paper", "gc_return", "UVFA, the paper's goals")]),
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
    ("exploration.png", "Exploration (Sec. 5): terminal states met in training",
     "training episodes ended in a terminal state",
     [(m, "train_terminations", LABELS[m]) for m in LABELS]),
    ("ablation_return.png", "Planner variants on the same agents (--ablation)",
     "undiscounted external return",
     [("dqn", "external_return", LABELS["dqn"])]
     + [(f"planner:{v}", "external_return", v) for v in PLANNERS]),
    ("ablation_value.png", "Planner variants: planned V(s0) and true value (--ablation)",
     "discounted external return",
     [(f"planner:{v}", metric, f"{v}: {label}") for v in PLANNERS
      for metric, label in (("ext_value_true", "true"), ("ext_value_est", "estimated"))]),
]


def draw_figures(table, out, env_name):
    """The paper's panels: mean over seeds with a +-1 std band, x = training steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    ablation = any(m.startswith("planner:") and m != "planner:paper" for m, _ in table)
    for name, title, ylabel, lines in FIGURES:
        present = [(m, k, label) for m, k, label in lines if (m, k) in table]
        if not present or (name.startswith("ablation_") and not ablation):
            continue
        fig, ax = plt.subplots(figsize=(6, 4))
        for method, metric, label in present:
            x, mean, std = _curve(table[(method, metric)])
            ax.plot(x, mean, "--" if metric.endswith("_est") else "-",
                    label=f"{label} ({len(table[(method, metric)])} seeds)")
            ax.fill_between(x, mean - std, mean + std, alpha=0.25)
        ax.set_title(f"{ENVS[env_name]}: {title}")
        ax.set_xlabel("training steps")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(os.path.join(out, name), dpi=80)
        plt.close(fig)
        written.append(name)
    return written


def summarize(table):
    """A markdown table: per method and metric, the last evaluation of every seed."""
    lines = ["| method | metric | step | mean | std | seeds |", "|---|---|---|---|---|---|"]
    for (method, metric), per_seed in sorted(table.items()):
        last = [(st[-1], v[-1]) for st, v in per_seed.values()]
        steps = sorted({st for st, _ in last})
        values = np.array([v for _, v in last])
        step = str(steps[0]) if len(steps) == 1 else f"{steps[0]}-{steps[-1]}"
        lines.append(f"| {method} | {metric} | {step} | {values.mean():.4g} | "
                     f"{values.std():.3g} | {len(values)} |")
    return "\n".join(lines) + "\n"


# ---- command line ------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise SystemExit(_fail(message))


def _fail(message):
    print(f"run.py: error: {message}", file=sys.stderr)
    return 2


def parse_settings(argv):
    """Settings from the command line: the environment's preset, then --quick, then flags."""
    p = _Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="cartpole | mountaincar")
    p.add_argument("--steps", type=int, help="environment steps per method and seed")
    p.add_argument("--eval-every", type=int, help="steps between evaluations")
    p.add_argument("--seeds", type=int, help="number of seeds (paper: 5)")
    p.add_argument("--jobs", type=int, help="parallel processes (default: cores)")
    p.add_argument("--waypoints", type=int, help="N, waypoints per plan (paper: 1000)")
    p.add_argument("--plan-episodes", type=int, help="planner/baseline episodes per evaluation")
    p.add_argument("--gc-episodes", type=int, help="goal episodes per evaluation")
    p.add_argument("--bias", action="store_true", default=None, help="add the Sec. 4.3 study")
    p.add_argument("--planner", choices=tuple(PLANNERS),
                   help=f"the planner variant (default: {Settings.planner})")
    p.add_argument("--ablation", action="store_true", default=None,
                   help="also evaluate every planner variant on the same agents")
    p.add_argument("--goals", choices=("local", "frontier", "mixed"),
                   help="goal selection (default: local, the paper's)")
    p.add_argument("--chain", action="store_true", default=None,
                   help="after reaching a goal, go on from there instead of resetting")
    p.add_argument("--quick", action="store_true", help="a tiny run of the same code path")
    p.add_argument("--out", help="output folder (default runs/<env>/<timestamp>)")
    a = p.parse_args(argv)
    if a.env not in ENVS:
        raise SystemExit(_fail(f"unknown environment {a.env!r}; choose from "
                               f"{', '.join(ENVS)} (or bench, replan)"))
    s = replace(Settings(env=a.env), **{**PRESETS[a.env], **(QUICK if a.quick else {})})
    given = {f.name: getattr(a, f.name) for f in fields(Settings)
             if getattr(a, f.name, None) is not None and f.name != "env"}
    s = replace(s, **given)
    if a.eval_every is None:  # a preset's interval never exceeds the steps asked for
        s = replace(s, eval_every=min(s.eval_every, s.steps))
    for name in ("steps", "eval_every", "seeds", "waypoints", "plan_episodes", "gc_episodes"):
        if getattr(s, name) < 1:
            raise SystemExit(_fail(f"--{name.replace('_', '-')} must be positive, got {getattr(s, name)}"))
    if s.jobs < 0:
        raise SystemExit(_fail(f"--jobs must not be negative, got {s.jobs}"))
    if s.eval_every > s.steps:
        raise SystemExit(_fail(f"--eval-every ({s.eval_every}) is larger than --steps ({s.steps})"))
    out = a.out or os.path.join("runs", a.env, time.strftime("%Y%m%d-%H%M%S"))
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".write-test")
        open(probe, "w").close()
        os.remove(probe)
    except OSError as e:
        raise SystemExit(_fail(f"output folder {out!r} is not writable: {e.strerror or e}"))
    return s, out


class Progress:
    """One line per (seed, method) started, rewritten in place on a terminal; elsewhere a
    line per finished evaluation."""

    def __init__(self, stream=sys.stdout):
        self.stream, self.lines, self.drawn = stream, {}, 0
        self.tty = stream.isatty()

    def update(self, m):
        eta = (m["total"] - m["step"]) / max(m["sps"], 1e-9)
        latest = "  ".join(f"{k} {v:.3g}" for k, v in m["latest"].items()
                           if k in ("external_return", "gc_return"))
        self.lines[(m["seed"], m["method"])] = (
            f"seed {m['seed']}  {m['method']:<14} {m['step']:>7}/{m['total']}"
            f"  {m['sps']:6.0f} steps/s  ETA {eta / 60:5.1f} min  {latest}")
        if self.tty:
            self.stream.write("\x1b[F" * self.drawn)
            for key in sorted(self.lines):
                self.stream.write("\x1b[2K" + self.lines[key] + "\n")
            self.drawn = len(self.lines)
            self.stream.flush()

    def evaluated(self, rows):
        if not self.tty and rows:
            r = rows[0]
            values = "  ".join(f"{x['metric']} {x['value']:.4g}" for x in rows
                               if x["metric"] in ("external_return", "gc_return"))
            print(f"seed {r['seed']}  {r['method']:<14} step {r['step']:>7}  {values}",
                  file=self.stream, flush=True)


def _versions():
    import gymnasium
    import matplotlib
    return {"python": platform.python_version(), "numpy": np.__version__,
            "gymnasium": gymnasium.__version__, "matplotlib": matplotlib.__version__,
            "platform": platform.platform()}


def _set_blas_threads(n):
    """BLAS threads of the processes spawned from now on (read when they import NumPy)."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def _task_process(spec, q):
    """A worker process: run_method, its rows and progress sent on q, then "done" or
    "failed". Ctrl-C is left to the main process, which ends the workers itself."""
    global _queue
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _queue = q
    key = {"seed": spec["seed"], "method": spec["method"]}
    try:
        run_method(spec)
        q.put(("done", key))
    except Exception as e:  # reported by the main process, which keeps what was measured
        q.put(("failed", {**key, "error": repr(e)}))


def _interrupt(signum, frame):
    """Ctrl-C or `kill`: end the run as an interruption that keeps what was measured."""
    raise KeyboardInterrupt


def run_experiment(s, out):
    """Run every (seed, method) in parallel processes (at most `jobs` at a time, the
    goal-conditioned agents, which take longest, first), writing metrics.csv as
    evaluations finish; figures and summary.md are drawn from whatever was measured,
    also after Ctrl-C or a failed task."""
    methods = methods_of(s)
    tasks = [{"settings": asdict(s), "seed": seed, "method": m, "out": out}
             for m in sorted(methods, key=lambda m: m == "dqn") for seed in range(s.seeds)]
    jobs = min(s.jobs or os.cpu_count() or 1, len(tasks))
    blas_threads = max(1, (os.cpu_count() or 1) // jobs)
    config = {"settings": asdict(s), "seeds": list(range(s.seeds)), "jobs": jobs,
              "blas_threads": blas_threads,
              "gcplan.Config": {m: asdict(make_config(s, m)) for m in methods},
              "versions": _versions(), "command": sys.argv, "started": time.strftime("%c")}
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    metrics_path = os.path.join(out, "metrics.csv")
    _set_blas_threads(blas_threads)
    for sig in (signal.SIGINT, signal.SIGTERM):  # also where a shell started us ignoring SIGINT
        signal.signal(sig, _interrupt)
    ctx = get_context("spawn")
    q = ctx.Queue()
    progress, t0, interrupted, failure = Progress(), time.time(), False, None
    running = {}
    with open(metrics_path, "w", newline="") as f:
        writer = csv.DictWriter(f, ["seed", "method", "step", "metric", "value"])
        writer.writeheader()

        def drain(timeout):
            nonlocal failure
            try:
                while True:
                    kind, m = q.get(timeout=timeout)
                    timeout = 0
                    if kind == "rows":
                        writer.writerows(m["rows"])
                        f.flush()
                        progress.evaluated(m["rows"])
                    elif kind == "progress":
                        progress.update(m)
                    else:
                        running.pop((m["seed"], m["method"])).join()
                        failure = failure or (m["error"] if kind == "failed" else None)
            except queue.Empty:
                pass

        try:
            while tasks or running:
                while tasks and len(running) < jobs:
                    spec = tasks.pop(0)
                    key = (spec["seed"], spec["method"])
                    running[key] = ctx.Process(target=_task_process, args=(spec, q))
                    running[key].start()
                drain(0.2)
                for key, p in list(running.items()):
                    if p.exitcode is not None and p.exitcode != 0:  # died without a word
                        running.pop(key)
                        failure = failure or f"seed {key[0]} {key[1]} exited with code {p.exitcode}"
        except KeyboardInterrupt:
            interrupted = True
            for p in running.values():
                p.terminate()
            drain(0.5)
    wall = time.time() - t0
    table = read_metrics(metrics_path)
    config.update(wall_seconds=round(wall, 1), interrupted=interrupted,
                  failed=failure)
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    if not table:
        print(f"\nnothing was measured; see {out}")
        return 1 if failure or interrupted else 0
    figures = draw_figures(table, out, s.env)
    summary = summarize(table)
    status = "interrupted, " if interrupted else ("failed, " if failure else "")
    header = f"# {ENVS[s.env]}: {s.seeds} seeds x {s.steps} steps ({status}{wall / 60:.1f} min)\n\n"
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(header + summary)
    print("\n" + header + summary)
    print(f"results in {out}: metrics.csv, config.json, summary.md, {', '.join(figures)}")
    if failure:
        print(f"run.py: error: a seed failed: {failure}", file=sys.stderr)
        return 1
    return 130 if interrupted else 0


# ---- python run.py replan RUN: the planner variants on the saved agents ------------------

def replan_one(task):
    """Evaluate one planner variant on one saved agent: mean return, the discounted
    return and the planner's estimate of it, and the time to pre-plan."""
    import gymnasium as gym
    from gcplan import Agent
    from planner import Planner, plan_episode

    path, env_name, variant, episodes = task
    agent, arrays = Agent.load(path)
    agent.cfg = planner_config(agent.cfg, variant)
    env = gym.make(ENVS[env_name])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # reported as plan_converged
        t = time.perf_counter()
        planner = Planner(agent, arrays["waypoints"], tuple(arrays["reward_range"]))
        preplan = time.perf_counter() - t
    runs = np.array([plan_episode(env, planner, 10_000 + i) for i in range(episodes)])
    return {"variant": variant, "path": path, "return": runs[:, 0].mean(),
            "worst": runs[:, 0].min(), "true": runs[:, 1].mean(), "estimate": runs[:, 2].mean(),
            "converged": planner.info["converged"], "preplan_s": preplan}


def replan(run_dir, episodes=20, jobs=0):
    """python run.py replan RUN: every planner variant on the final planner agents of a
    finished run (the same agents and waypoints for each variant), as replan.md."""
    import glob
    paths = sorted(glob.glob(os.path.join(run_dir, "seed*_planner.npz")))
    if not paths:
        raise SystemExit(_fail(f"no seed*_planner.npz in {run_dir!r}: give a run's folder"))
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            env_name = json.load(f)["settings"]["env"]
    except (OSError, KeyError, ValueError) as e:
        raise SystemExit(_fail(f"cannot read the run's config.json in {run_dir!r}: {e}"))
    tasks = [(p, env_name, v, episodes) for v in PLANNERS for p in paths]
    _set_blas_threads(1)
    with ProcessPoolExecutor(jobs or os.cpu_count(), mp_context=get_context("spawn")) as pool:
        results = list(pool.map(replan_one, tasks))
    lines = [f"# {ENVS[env_name]}: planner variants on the agents of {run_dir}",
             f"({len(paths)} seeds, {episodes} episodes each; mean +- std over seeds)", "",
             "| variant | return | worst episode | discounted return | estimate V(s0) | "
             "converged | pre-plan s |", "|---|---|---|---|---|---|---|"]
    for v in PLANNERS:
        rs = [r for r in results if r["variant"] == v]
        col = lambda k: np.array([r[k] for r in rs], float)
        lines.append(f"| {v} | {col('return').mean():.1f} +- {col('return').std():.1f} | "
                     f"{col('worst').mean():.0f} | {col('true').mean():.1f} +- {col('true').std():.1f} | "
                     f"{col('estimate').mean():.1f} +- {col('estimate').std():.1f} | "
                     f"{int(col('converged').sum())}/{len(rs)} | {col('preplan_s').mean():.1f} |")
    text = "\n".join(lines) + "\n"
    with open(os.path.join(run_dir, "replan.md"), "w") as f:
        f.write(text)
    print(text)
    return 0


# ---- python run.py bench: the two hot paths and the training loop -----------------------

def _timed(fn, repeats):
    """(median, min, max) seconds of `repeats` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)), min(times), max(times)


def _bench_agent(seed=0):
    import gymnasium as gym
    from gcplan import Agent, Config, goal_scale
    from replay import ReplayBuffer

    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    agent = Agent(4, 2, Config(), rng)
    return env, agent, ReplayBuffer(100_000, 4), goal_scale(env, rng, Config().delta_steps), rng


def _train_steps(env, agent, buffer, delta, rng, steps):
    from gcplan import goal_episode
    done = 0
    while done < steps:
        done += goal_episode(env, agent, buffer, delta, rng, max_steps=steps - done)[0]


def bench_training(quick, agent_path=None):
    """Updates/s of Agent.update and steps/s of the whole loop of Algorithm 1 (CartPole,
    the paper's network), in this process's BLAS threads."""
    env, agent, buffer, delta, rng = _bench_agent()
    steps = 400 if quick else 3000
    _train_steps(env, agent, buffer, delta, rng, steps)  # fills the buffer, trains a little
    batches = [buffer.sample(agent.cfg.batch_size, rng) for _ in range(steps)]
    upd = _timed(lambda: [agent.update(b) for b in batches], 2 if quick else 5)
    loop = _timed(lambda: _train_steps(env, agent, buffer, delta, rng, steps), 2 if quick else 3)
    if agent_path:
        agent.save(agent_path, waypoints=buffer.sample_states(2000, rng))
    out = {"updates_per_s": steps / upd[0], "updates_per_s_min": steps / upd[2],
           "updates_per_s_max": steps / upd[1], "steps_per_s": steps / loop[0],
           "steps_per_s_min": steps / loop[2], "steps_per_s_max": steps / loop[1]}
    b = np.ones((400, 300), np.float32)
    for rows in (32, 4096):  # the update's widest layer, and the pre-plan's, on 1 thread
        a, repeat = np.ones((rows, 400), np.float32), 100 if rows == 32 else 1
        gemm = _timed(lambda: [a @ b for _ in range(repeat)], 5 if quick else 20)
        out[f"sgemm_gflops_1thread_rows{rows}"] = 2 * rows * 400 * 300 * repeat / gemm[0] / 1e9
    return out


def bench_parallel(quick):
    """Steps/s of one training process, for the seeds-in-parallel measurement."""
    env, agent, buffer, delta, rng = _bench_agent()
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
    import tracemalloc
    from gcplan import Agent
    from planner import Planner, pair_values

    agent, arrays = Agent.load(agent_path)
    states = arrays["waypoints"]
    chunk = 4096
    a = np.ones((chunk, 400), np.float32)
    b = np.ones((400, 300), np.float32)
    gemm = _timed(lambda: a @ b, 5 if quick else 20)
    out = {"sgemm_gflops": 2 * chunk * 400 * 300 / gemm[0] / 1e9}
    sizes = agent.Q.online.sizes
    flop_per_pair = 4 * sum(2 * m * n for m, n in zip(sizes[:-1], sizes[1:]))
    sizes_n = (250, 500) if quick else (250, 500, 1000, 2000)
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
    n = sizes_n[-2] if not quick else sizes_n[-1]  # N = 1000 (500 with --quick)
    W = states[:n]
    default = planner_config(agent.cfg, Settings.planner)
    trust = default.gamma ** default.plan_max_segment
    own = _timed(lambda: pair_values(agent, W, W, trust=trust), 1 if quick else 3)
    usable = pair_values(agent, W, W, trust=trust)["usable"]
    out.update({f"preplan_default_s_N{n}": own[0], f"preplan_default_usable_N{n}": float(usable.mean())})
    pv = pair_values(agent, W, W)
    planners = {}
    for dp_key, act_key, cfg in (("dp", "act_ms_default", default),
                                 ("dp_policy", "act_ms_default_policy", replace(default, plan_solver="policy")),
                                 ("dp_paper", "act_ms", planner_config(agent.cfg, "paper"))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # reported as dp_converged
            t = time.perf_counter()  # the DP, and R's projection onto its bounds if any
            planner = planners[dp_key] = Planner(agent, W, (1.0, 1.0), cfg=cfg, preplanned=pv)
            dp = time.perf_counter() - t
        info = planner.info
        act = _timed(lambda: planner.act(states[-1]), 5 if quick else 50)
        out.update({f"{dp_key}_ms_per_iter_N{n}": 1e3 * dp / info["iterations"], f"{dp_key}_s_N{n}": dp,
                    f"{dp_key}_iters_N{n}": info["iterations"],
                    f"{dp_key}_converged_N{n}": info["converged"], f"{act_key}_N{n}": 1e3 * act[0]})
    reference = Planner(agent, W, (1.0, 1.0), cfg=replace(default, plan_solver="policy"),
                        preplanned=pv, all_pairs=True)
    out[f"act_ms_default_all_pairs_N{n}"] = 1e3 * _timed(lambda: reference.act(states[-1]),
                                                         5 if quick else 50)[0]
    probe = states[-200:]
    out[f"dp_policy_actions_differ_N{n}"] = sum(planners["dp"].act(s) != planners["dp_policy"].act(s)
                                                for s in probe)
    return out


def _in_process(fn, *args, threads=1, processes=1):
    """Run fn(*args) in `processes` fresh processes at once, each with `threads` BLAS threads."""
    _set_blas_threads(threads)
    with ProcessPoolExecutor(processes, mp_context=get_context("spawn")) as pool:
        return [f.result() for f in [pool.submit(fn, *args) for _ in range(processes)]]


def bench(quick, out_path="bench.json"):
    """python run.py bench: print one table and write bench.json (a flat object)."""
    import tempfile
    cores = os.cpu_count() or 1
    stolen_before = _cpu_times()
    with tempfile.TemporaryDirectory() as tmp:
        agent_path = os.path.join(tmp, "agent.npz")
        r = _in_process(bench_training, quick, agent_path)[0]
        r.update(_in_process(bench_planning, quick, agent_path, threads=cores)[0])
    one = _in_process(bench_parallel, quick)[0]
    both = _in_process(bench_parallel, quick, processes=2)
    r.update(parallel_steps_per_s_1=one, parallel_steps_per_s_2=sum(both),
             parallel_speedup=sum(both) / one, cores=cores, blas=_blas_name(), quick=quick,
             cpu_stolen=_stolen(stolen_before, _cpu_times()))
    with open(out_path, "w") as f:
        json.dump(r, f, indent=2)
    rows = [("update (batch 32, 400-300, Q and R), 1 thread", f"{r['updates_per_s']:.0f} updates/s",
             f"[{r['updates_per_s_min']:.0f}, {r['updates_per_s_max']:.0f}]"),
            ("training loop of Algorithm 1, 1 thread", f"{r['steps_per_s']:.0f} steps/s",
             f"{r['steps_per_s'] / r['updates_per_s']:.0%} of update rate"),
            (f"sgemm 4096x400 @ 400x300, {cores} threads", f"{r['sgemm_gflops']:.0f} GFLOP/s", ""),
            ("sgemm 4096x400 @ 400x300, 1 thread", f"{r['sgemm_gflops_1thread_rows4096']:.0f} GFLOP/s",
             f"32x400 @ 400x300 (the update's): {r['sgemm_gflops_1thread_rows32']:.0f} GFLOP/s")]
    for n in sorted(int(k[len("preplan_s_N"):]) for k in r if k.startswith("preplan_s_N")):
        rows.append((f"pre-plan N={n}, 4 networks, {cores} threads", f"{r[f'preplan_s_N{n}']:.2f} s",
                     f"{r[f'preplan_gflops_N{n}']:.0f} GFLOP/s = "
                     f"{r[f'preplan_gflops_N{n}'] / r['sgemm_gflops']:.0%} of sgemm, "
                     f"peak +{r[f'preplan_peak_mb_N{n}']:.0f} MB"))
    n = 500 if quick else 1000
    rows += [(f"waypoint DP N={n}, default planner ({Settings.planner})",
              f"{r[f'dp_ms_per_iter_N{n}']:.2f} ms/iteration",
              f"{r[f'dp_iters_N{n}']} iterations, converged {r[f'dp_converged_N{n}']}"),
             (f"waypoint DP N={n}, paper's planner (Eq. 7, iterate)",
              f"{r[f'dp_paper_ms_per_iter_N{n}']:.2f} ms/iteration",
              f"{r[f'dp_paper_iters_N{n}']} iterations, converged {r[f'dp_paper_converged_N{n}']}"),
             (f"acting N={n} (Algorithm 2 step), paper's planner", f"{r[f'act_ms_N{n}']:.1f} ms/step",
              "Q and R online"),
             (f"acting N={n}, default planner ({Settings.planner})",
              f"{r[f'act_ms_default_N{n}']:.1f} ms/step", "all four networks"),
             ("two seeds in parallel vs one", f"{r['parallel_speedup']:.2f}x",
              f"{r['parallel_steps_per_s_2']:.0f} vs {r['parallel_steps_per_s_1']:.0f} steps/s")]
    print(f"| measurement | value | notes |\n|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    stolen = "unknown" if r["cpu_stolen"] is None else f"{r['cpu_stolen']:.0%}"
    print(f"\nBLAS: {r['blas']}; median of repeats after a warm-up, [min, max]; CPU time taken "
          f"by other virtual machines during the benchmark (steal): {stolen}; written to {out_path}")
    return 0


def _cpu_times():
    """(steal, total) jiffies of all CPUs from Linux's /proc/stat, or None elsewhere."""
    try:
        with open("/proc/stat") as f:
            jiffies = [int(x) for x in f.readline().split()[1:]]
        return jiffies[7], sum(jiffies[:8])  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError, IndexError):
        return None


def _stolen(before, after):
    """The fraction of CPU time a hypervisor gave to other machines between two readings:
    on a shared host, the timings it overlaps are slower than the hardware allows."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def _blas_name():
    try:
        cfg = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{cfg.get('name')} {cfg.get('version')}"
    except Exception:  # the build information is optional in NumPy
        return "unknown"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["replan"]:
        if len(argv) != 2:
            raise SystemExit(_fail("usage: run.py replan RUN_FOLDER"))
        return replan(argv[1])
    if argv[:1] == ["bench"]:
        extra = [x for x in argv[1:] if x != "--quick"]
        if extra:
            raise SystemExit(_fail(f"bench takes only --quick, got {' '.join(extra)}"))
        return bench("--quick" in argv)
    s, out = parse_settings(argv)
    return run_experiment(s, out)


if __name__ == "__main__":
    sys.exit(main())
