"""Files that cannot be damaged or mixed up: crash-safe saves, damaged or mismatched files
give one ValueError (CLI: one line, exit code 2), `replan` replans the saved agents and
`report` redraws a run's results; the statistics of summary.md and the figures' bands."""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict

import gymnasium as gym
import matplotlib.figure
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import mlp
import run
from gcplan import Agent, AgentConfig
from mlp import MLP
from planner import Planner, make_planner, plan_episode
from replay import ReplayBuffer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args):
    return subprocess.run([sys.executable, os.path.join(ROOT, "run.py"), *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def _one_line_error(proc, *fragments):
    """The process ended with exit code 2 and one `run.py: error:` line holding fragments."""
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("run.py: error: "), proc.stderr
    assert all(f in lines[0] for f in fragments), lines[0]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """A `python run.py cartpole --quick` run folder (2 seeds); copy it before damaging it."""
    out = tmp_path_factory.mktemp("files") / "run"
    proc = _run("cartpole", "--quick", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture
def run_copy(quick_run, tmp_path):
    return shutil.copytree(quick_run, tmp_path / "run")


def _agent_file(path, hidden=(8,)):
    agent = Agent(4, 2, AgentConfig(hidden=hidden), np.random.default_rng(0))
    agent.save(path, waypoints=np.zeros((3, 4), np.float32), reward_range=(1.0, 1.0))
    return agent


# ---- crash-safe saves (mlp.save, atomic_write) ------------------------------------------

def _half_a_file(file, *args, **kwargs):
    """np.savez that writes half a file (to a path or a file object), then fails."""
    if isinstance(file, (str, os.PathLike)):
        with open(file, "wb") as f:
            f.write(b"PK\x03\x04 half a file")
    else:
        file.write(b"PK\x03\x04 half a file")
    raise OSError("no space left on device")


def _disk_full(*args):
    raise OSError("no space left on device")


@pytest.mark.parametrize("module, name, broken", [(np, "savez", _half_a_file),
                                                  (os, "fsync", _disk_full)])
def test_a_failed_save_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch, module,
                                                                   name, broken):
    """A save that fails midway (np.savez after writing half a file, or the disk at the
    end) leaves the previous file as it was, and no temporary file."""
    path = tmp_path / "nets.npz"
    old = MLP((4, 8, 2), np.random.default_rng(0))
    mlp.save(path, q=old)
    monkeypatch.setattr(module, name, broken)
    with pytest.raises(OSError, match="no space"):
        mlp.save(path, q=MLP((4, 8, 2), np.random.default_rng(1)))
    monkeypatch.undo()
    np.testing.assert_array_equal(mlp.load(path)["q"].flat, old.flat)
    assert os.listdir(tmp_path) == ["nets.npz"]


def test_a_killed_save_leaves_the_old_or_the_new_file(tmp_path):
    """SIGKILL of a process that saves one file over and over, at 6 moments: the file is
    always one complete save (all zeros or all ones), never a truncated one."""
    path = tmp_path / "big.npz"
    script = ("import sys, numpy as np, mlp\n"
              "a = [np.zeros(2_000_000, np.float32), np.ones(2_000_000, np.float32)]\n"
              "mlp.save(sys.argv[1], x=a[0]); print('saved', flush=True)\n"
              "for i in range(10**6): mlp.save(sys.argv[1], x=a[i % 2])\n")
    for k in range(6):
        proc = subprocess.Popen([sys.executable, "-c", script, str(path)], cwd=ROOT,
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline() == "saved\n"
        time.sleep(0.05 + 0.037 * k)
        proc.kill()
        proc.wait(timeout=30)
        x = mlp.load(path)["x"]
        assert x.shape == (2_000_000,) and (np.all(x == 0) or np.all(x == 1))


def test_atomic_write_replaces_text_and_keeps_the_old_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "summary.md"
    run.atomic_write(path, "old\n")
    run.atomic_write(path, "new\n")
    assert path.read_text() == "new\n"
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("crash")))
    with pytest.raises(OSError):
        run.atomic_write(path, "newer\n")
    assert path.read_text() == "new\n" and os.listdir(tmp_path) == ["summary.md"]


# ---- damaged and mismatched files: one ValueError naming the file ------------------------

@pytest.fixture(scope="module")
def agent_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("agent") / "agent.npz"
    _agent_file(path)
    return path.read_bytes()


def _load_error(path, load=Agent.load):
    with pytest.raises(ValueError) as e:
        load(path)
    message = str(e.value)
    assert str(path) in message and "\n" not in message
    return message


@settings(deadline=None, max_examples=40)
@given(fraction=st.floats(0, 1, exclude_max=True))
def test_a_truncated_file_is_a_value_error_naming_it(tmp_path_factory, agent_bytes, fraction):
    path = tmp_path_factory.mktemp("cut") / "seed0_planner.npz"
    path.write_bytes(agent_bytes[:int(fraction * len(agent_bytes))])
    message = _load_error(path)
    assert "truncated" in message or "not an .npz" in message


@settings(deadline=None, max_examples=60)
@given(data=st.data())
def test_a_damaged_byte_loads_the_same_arrays_or_is_a_value_error(tmp_path_factory, agent_bytes,
                                                                  data):
    """Any one byte changed: zip's checksums catch damage to the data, so the file loads
    what was saved (the byte was in an unchecked header field) or raises the ValueError."""
    pos = data.draw(st.integers(0, len(agent_bytes) - 1))
    flip = data.draw(st.integers(1, 255))
    damaged = bytearray(agent_bytes)
    damaged[pos] ^= flip
    path = tmp_path_factory.mktemp("flip") / "a.npz"
    path.write_bytes(bytes(damaged))
    try:
        items = mlp.load(path)
    except ValueError as e:
        assert str(path) in str(e) and "\n" not in str(e)
        return
    (path := path.with_name("b.npz")).write_bytes(agent_bytes)
    original = mlp.load(path)
    for name, item in items.items():  # a renamed entry is a different name, not other data
        if name in original:
            a, b = (x.flat if isinstance(x, MLP) else x for x in (item, original[name]))
            np.testing.assert_array_equal(a, b)


def test_a_text_file_named_npz_is_not_an_npz_file(tmp_path):
    path = tmp_path / "seed0_planner.npz"
    path.write_text("this is a README, not an agent\n")
    message = _load_error(path)
    assert "not an .npz file" in message and "pickle" not in message


def _saved(tmp_path, name, **arrays):
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("case, arrays, expected", [
    ("params do not fit", {"Q/sizes": np.array([8, 8, 2]), "Q/flat": np.zeros(5, np.float32)},
     "needs 90 parameters, the file has 5"),
    ("float sizes", {"Q/sizes": np.array([8, 2.7, 2]), "Q/flat": np.zeros(5, np.float32)},
     "not a saved network"),
    ("zero width", {"Q/sizes": np.array([8, 0, 2]), "Q/flat": np.zeros(5, np.float32)},
     "positive integer"),
    ("no sizes", {"Q/flat": np.zeros(5, np.float32)}, "belongs to no saved network"),
    ("no params", {"Q/sizes": np.array([8, 2])}, "has sizes but no parameters"),
    ("pickled object", {"x": np.array([{}], dtype=object)}, "damaged"),
])
def test_mlp_load_of_a_file_that_is_no_saved_network(tmp_path, case, arrays, expected):
    assert expected in _load_error(_saved(tmp_path, "nets.npz", **arrays), load=mlp.load)


def _agent_items(hidden=(8,)):
    agent = Agent(4, 2, AgentConfig(hidden=hidden), np.random.default_rng(0))
    return {"Q": agent.Q.online, "Q_target": agent.Q.target, "R": agent.R.online,
            "R_target": agent.R.target}, asdict(agent.cfg)


@pytest.mark.parametrize("case", ["no config", "config not JSON", "newer field", "no R_target",
                                  "no Q", "other hidden", "Q_target of other sizes",
                                  "one-input Q"])
def test_agent_load_of_a_mismatched_file(tmp_path, case):
    nets, cfg = _agent_items()
    items = {**nets, "config": json.dumps(cfg)}
    if case == "no config":
        del items["config"]
    elif case == "config not JSON":
        items["config"] = "{hidden: 8"
    elif case == "newer field":
        items["config"] = json.dumps({**cfg, "plan_horizon": 3})
    elif case in ("no R_target", "no Q"):
        del items[case[3:]]
    elif case == "other hidden":
        items["config"] = json.dumps({**cfg, "hidden": [16]})
    elif case == "Q_target of other sizes":
        items["Q_target"] = MLP((8, 9, 2), np.random.default_rng(0))
    else:
        items["Q"] = MLP((1, 8, 2), np.random.default_rng(0))
    path = tmp_path / "agent.npz"
    mlp.save(path, **items)
    message = _load_error(path)
    expected = {"no config": "no readable AgentConfig", "config not JSON": "no readable AgentConfig",
                "newer field": "plan_horizon are unknown", "no R_target": "expected",
                "no Q": "expected", "other hidden": "AgentConfig.hidden (16,)",
                "Q_target of other sizes": "network Q_target has sizes (8, 9, 2)",
                "one-input Q": "positive integer"}[case]
    assert expected in message


def test_agent_load_of_an_ensemble_round_trip_and_a_missing_member(tmp_path):
    agent = Agent(4, 2, AgentConfig(hidden=(8,), critics=3), np.random.default_rng(0))
    agent.save(tmp_path / "e.npz")
    loaded, _ = Agent.load(tmp_path / "e.npz")
    assert loaded.cfg.critics == 3 and set(loaded._networks()) == set(agent._networks())
    assert {"Q2", "R2_target"} <= set(agent._networks())
    for name, net in agent._networks().items():
        np.testing.assert_array_equal(loaded._networks()[name].flat, net.flat)
    x = np.random.default_rng(1).normal(size=(20, 8)).astype(np.float32)
    for got, want in zip(loaded.policy_values(x), agent.policy_values(x)):
        np.testing.assert_array_equal(got, want)
    items = {k: v for k, v in agent._networks().items() if k != "R2"}
    mlp.save(tmp_path / "m.npz", **items, config=json.dumps(asdict(agent.cfg)))
    assert "critics = 3, policy_head = 0 need the networks R2" in _load_error(tmp_path / "m.npz")


def test_agent_load_round_trip_is_exact(tmp_path):
    agent = _agent_file(tmp_path / "a.npz")
    loaded, arrays = Agent.load(tmp_path / "a.npz", clipped=False)
    assert loaded.cfg == AgentConfig(hidden=(8,), clipped=False) and set(arrays) == {"waypoints",
                                                                              "reward_range"}
    for name, net in agent._networks().items():
        np.testing.assert_array_equal(loaded._networks()[name].flat, net.flat)


@pytest.mark.parametrize("sizes", [[4, 2.7, 2], [4, 2.0, 2], [4, True, 2], 5, ["4", 2]])
def test_mlp_sizes_must_be_integers_not_truncated(sizes):
    with pytest.raises(ValueError, match="integer layer widths"):
        MLP(sizes, np.random.default_rng(0))
    assert MLP([4, np.int64(3), 2], np.random.default_rng(0)).sizes == (4, 3, 2)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_reward_range_with_a_non_finite_reward_is_an_error(bad):
    """reward_range refuses (rather than add: it is not in the per-step hot path); the
    range is finite again once the bad reward is overwritten."""
    buf = ReplayBuffer(3, 1)
    z = np.zeros((1, 1))
    buf.add(z, [0], [1.0], [0], z, z, [False])
    buf.add(z, [0], [bad], [0], z, z, [False])
    with pytest.raises(ValueError, match="1 stored rewards are not finite"):
        buf.reward_range()
    buf.add(np.zeros((3, 1)), [0] * 3, [2.0, -1.0, 5.0], [0] * 3, np.zeros((3, 1)),
            np.zeros((3, 1)), [False] * 3)
    assert buf.reward_range() == (-1.0, 5.0)


# ---- replan: the saved agents, damaged ones listed ---------------------------------------

@pytest.fixture
def one_blas_thread():
    """This process on one BLAS thread, as replan's jobs are (with another number of
    threads a product is summed differently), and on its own number again afterwards."""
    before = run.set_blas_threads(1)
    yield
    if before is not None:
        run.set_blas_threads(before)


# The paper's iteration of Eq. 7 need not converge; replan reports that instead of warning.
@pytest.mark.filterwarnings("error:waypoint DP .* did not converge:RuntimeWarning")
def test_replan_replans_the_saved_agents_with_the_numbers_of_a_direct_planner(run_copy, one_blas_thread):
    """Every variant on every seed's agent; the numbers are those of a Planner built
    directly on the saved agent, waypoints and reward range."""
    assert run.replan(str(run_copy), episodes=2, jobs=1) == 0
    with open(run_copy / "replan.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    paths = sorted(str(p) for p in run_copy.glob("seed*_planner.npz"))
    assert sorted((r["path"], r["variant"]) for r in rows) == sorted(
        (p, v) for p in paths for v in run.PLANNERS)
    env = gym.make("CartPole-v1")
    for path in paths:
        for variant in ("paper", run.Experiment.planner, "bounds+cutoff+pessimistic+cleanup"):
            agent, arrays = Agent.load(path)
            planner = make_planner(agent, arrays["waypoints"], tuple(arrays["reward_range"]),
                                   run.PLANNERS[variant], delta=arrays["delta"], warn=False)
            runs = np.array([plan_episode(env, planner, 10_000 + i) for i in range(2)])
            row = next(r for r in rows if r["path"] == path and r["variant"] == variant)
            assert float(row["return"]) == runs[:, 0].mean()
            assert float(row["true"]) == runs[:, 1].mean()
            assert float(row["estimate"]) == runs[:, 2].mean()
            assert int(row["cleanups"]) == getattr(planner, "cleanups", 0)
            assert row["converged"] == str(bool(planner.info["converged"]))
    text = (run_copy / "replan.md").read_text()
    assert "(2 seeds, 2 episodes each" in text and "Not replanned" not in text
    for variant in run.PLANNERS:
        assert f"| {variant} |" in text


@pytest.mark.parametrize("damage", ["truncated", "text", "diverged", "other sizes", "no delta"])
def test_replan_lists_a_damaged_seed_and_replans_the_others(run_copy, damage):
    bad = run_copy / "seed1_planner.npz"
    if damage == "truncated":
        bad.write_bytes(bad.read_bytes()[:1000])
    elif damage == "text":
        bad.write_text("not an agent\n")
    elif damage == "diverged":  # NaN weights: the planner refuses them
        agent, arrays = Agent.load(bad)
        agent.R.online.flat[:] = np.nan
        agent.save(bad, **arrays)
    elif damage == "no delta":  # saved without the reach test's scale
        agent, arrays = Agent.load(bad)
        agent.save(bad, waypoints=arrays["waypoints"], reward_range=arrays["reward_range"])
    else:  # an agent for 3-dimensional states
        agent = Agent(3, 2, AgentConfig(hidden=(8,)), np.random.default_rng(0))
        agent.save(bad, waypoints=np.zeros((5, 3)), reward_range=(1.0, 1.0))
    proc = _run("replan", str(run_copy), "--episodes", "1", "--jobs", "1")
    _one_line_error(proc, "seed1_planner.npz")
    text = (run_copy / "replan.md").read_text()
    assert "(1 seeds, 1 episodes each" in text and "Not replanned:\n- " in text
    assert "seed1_planner.npz" in text.split("Not replanned:")[1]
    with open(run_copy / "replan.csv", newline="") as f:
        assert {r["path"] for r in csv.DictReader(f)} == {str(run_copy / "seed0_planner.npz")}


def test_kept_agents_are_each_evaluations_and_replan_at_a_step(tmp_path):
    """--keep-agents keeps every evaluation's planner agent (seedS_planner_stepN.npz), the
    last one equal to the final agent's file, and does not change what is measured;
    replan --step N replans the agents kept at step N, and a step without them is a
    one-line error."""
    settings = {**run.PRESETS["cartpole"], **run.QUICK, "seeds": (0,), "steps": 200,
                "eval_every": 100}
    rows = {}
    for keep in (False, True):
        out = tmp_path / f"keep{keep}"
        out.mkdir()
        exp = run.Experiment(**settings, keep_agents=keep)
        rows[keep] = [r for r in run.run_method({"settings": asdict(exp), "seed": 0,
                                                 "method": "planner", "out": str(out)})
                      if r["metric"] != "plan_seconds"]
    assert rows[True] == rows[False]
    out = tmp_path / "keepTrue"
    assert sorted(p.name for p in out.glob("seed0_planner*.npz")) == [
        "seed0_planner.npz", "seed0_planner_step100.npz", "seed0_planner_step200.npz"]
    assert not list((tmp_path / "keepFalse").glob("*_step*.npz"))
    final, kept = (np.load(out / name) for name in ("seed0_planner.npz", "seed0_planner_step200.npz"))
    assert final.files == kept.files and all(np.array_equal(final[k], kept[k]) for k in final.files)
    first, _ = Agent.load(out / "seed0_planner_step100.npz")
    last, _ = Agent.load(out / "seed0_planner_step200.npz")
    assert not np.array_equal(first.Q.online.flat, last.Q.online.flat)  # trained in between
    (out / "config.json").write_text(json.dumps({"settings": asdict(exp)}))
    assert run.replan(str(out), episodes=1, jobs=1, step=100) == 0
    with open(out / "replan_step100.csv", newline="") as f:
        assert {r["path"] for r in csv.DictReader(f)} == {str(out / "seed0_planner_step100.npz")}
    assert "at step 100" in (out / "replan_step100.md").read_text()
    _one_line_error(_run("replan", str(out), "--step", "150"), "seed*_planner_step150.npz",
                    "--keep-agents")


def test_replan_with_a_config_for_the_other_environment(run_copy):
    config = json.loads((run_copy / "config.json").read_text())
    config["settings"]["env"] = "mountaincar"
    (run_copy / "config.json").write_text(json.dumps(config))
    proc = _run("replan", str(run_copy), "--episodes", "1", "--jobs", "1")
    _one_line_error(proc, "MountainCar-v0 has 2 and 3", "(and 1 more)")
    assert not (run_copy / "replan.md").exists()


@pytest.mark.parametrize("config", ["", "{}", "[1, 2]"])
def test_replan_with_a_damaged_config(run_copy, config):
    (run_copy / "config.json").write_text(config)
    _one_line_error(_run("replan", str(run_copy)), "config.json")


@pytest.mark.parametrize("command", ["replan", "bench", "report"])
def test_subcommands_print_help(command):
    proc = _run(command, "--help")
    assert proc.returncode == 0 and proc.stdout.startswith(f"usage: run.py {command}")


@pytest.mark.parametrize("args, message", [
    (["replan"], "the following arguments are required: RUN_FOLDER"),
    (["replan", "a", "b"], "unrecognized arguments: b"),
    (["replan", "x", "--episodes", "0"], "--episodes >= 1"),
    (["bench", "--fast"], "unrecognized arguments: --fast"),
    (["report"], "the following arguments are required: RUN_FOLDER"),
])
def test_subcommands_bad_input_is_a_one_line_error(args, message):
    _one_line_error(_run(*args), message)


# ---- report: the figures and summary.md again from metrics.csv ----------------------------

FIGURES = ("gc_return.png", "external_return.png", "bias_gc.png", "bias_external.png",
           "exploration.png")


def test_report_redraws_figures_and_summary_of_a_run(run_copy):
    table_part = lambda text: text.split("\n", 1)[1]  # the header line says how the run ended
    original = (run_copy / "summary.md").read_text()
    for name in ("summary.md",) + FIGURES:
        (run_copy / name).unlink()
    proc = _run("report", str(run_copy))
    assert proc.returncode == 0, proc.stderr
    assert table_part((run_copy / "summary.md").read_text()) == table_part(original)
    for name in FIGURES:
        assert (run_copy / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_after_a_kill_midway(run_copy):
    """A run killed before it completed config.json, with its last row cut short: the
    report leaves the cut row out and says that the run did not finish."""
    config = json.loads((run_copy / "config.json").read_text())
    for key in ("wall_seconds", "interrupted", "failed"):
        config.pop(key)
    (run_copy / "config.json").write_text(json.dumps(config))
    (run_copy / "metrics.csv").unlink()  # the main process was killed before merging
    with open(run.job_csv(run_copy, 1, "planner"), "a") as f:
        f.write("1,planner,900,external_return,49")
    assert run.report(str(run_copy)) == 0
    summary = (run_copy / "summary.md").read_text()
    assert "did not finish" in summary.splitlines()[0]
    assert "| planner | external_return | 600 |" in summary and "| 900 |" not in summary


def test_report_of_a_folder_without_a_run(tmp_path):
    _one_line_error(_run("report", str(tmp_path)), "config.json")
    (tmp_path / "config.json").write_text(json.dumps({"settings": {"env": "cartpole",
                                                                   "steps": 10}}))
    (tmp_path / "metrics.csv").write_text("seed,method,step,metric,value\n")
    _one_line_error(_run("report", str(tmp_path)), "nothing was measured")


def test_read_metrics_names_the_line_of_a_damaged_row(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("seed,method,step,metric,value\n0,dqn,100,external_return,9\n"
                    "0,dqn,zwei,external_return,9\n0,dqn,300,external_return,9\n")
    with pytest.raises(ValueError, match="metrics.csv, line 3: not a row"):
        run.read_metrics(path)
    path.write_text("seed,method,step,metric,value\n0,dqn,200,external_return,9\n"
                    "0,dqn,100,external_return,8\n0,dqn,200,external_return,10\n")
    assert run.read_metrics(path) == {("dqn", "external_return"): {0: ([100, 200], [8.0, 10.0])}}


# ---- statistics: bootstrap interval, bands within the possible range ---------------------

def test_bootstrap_of_equal_seeds_is_a_zero_width_interval():
    lo, hi = run.bootstrap_ci([487.5] * 5)
    assert lo == hi == 487.5


def test_bootstrap_of_two_seeds_is_hand_computable():
    """Two seeds 0 and 1: the resample means are 0, 1/2, 1 with probability 1/4, 1/2, 1/4,
    so the 2.5% and 97.5% quantiles are 0 and 1."""
    assert run.bootstrap_ci([0.0, 1.0]) == (0.0, 1.0)
    assert run.bootstrap_ci([0.0, 1.0], level=0.4) == (0.5, 0.5)


@settings(deadline=None, max_examples=50)
@given(values=st.lists(st.floats(-500, 500), min_size=1, max_size=8),
       shift=st.floats(-100, 100))
def test_bootstrap_interval_lies_within_the_seeds_and_moves_with_them(values, shift):
    lo, hi = run.bootstrap_ci(values)
    eps = 1e-12 * (1 + max(map(abs, values)))  # a mean of equal floats may round by an ulp
    assert min(values) - eps <= lo <= hi <= max(values) + eps
    moved = run.bootstrap_ci(np.array(values) + shift)
    np.testing.assert_allclose(moved, (lo + shift, hi + shift), atol=1e-9 * (1 + abs(shift)))
    assert run.bootstrap_ci(values) == (lo, hi)  # seeded: the same interval every time


def test_bootstrap_interval_covers_the_true_mean_about_95_percent():
    """300 synthetic studies of 10 normal seeds: the interval holds the true mean in
    roughly 95% of them (the percentile bootstrap runs a little short with 10 seeds)."""
    rng = np.random.default_rng(0)
    covered = [lo <= 3.0 <= hi for lo, hi in
               (run.bootstrap_ci(rng.normal(3.0, 2.0, 10), resamples=2000) for _ in range(300))]
    assert 0.85 <= np.mean(covered) <= 0.99


@settings(deadline=None, max_examples=50)
@given(data=st.data())
def test_curve_band_stays_within_the_seeds(data):
    seeds = data.draw(st.integers(1, 5))
    steps = [100, 200, 300]
    table = {s: (steps, data.draw(st.lists(st.floats(0, 500), min_size=3, max_size=3)))
             for s in range(seeds)}
    x, mean, lo, hi = run._curve(table)
    values = np.array([v for _, v in table.values()])
    assert list(x) == steps
    assert np.all(values.min(0) <= lo) and np.all(lo <= mean + 1e-9)
    assert np.all(mean - 1e-9 <= hi) and np.all(hi <= values.max(0))


def test_figures_label_every_line_by_method_and_seeds_and_bands_stay_in_0_500(tmp_path,
                                                                            monkeypatch):
    """CartPole returns 500, 500, 86 (mean 362, std 195): mean + std would be 557, the band
    stops at 500."""
    drawn = {}

    def record(fig, path, **kwargs):
        ax = fig.axes[0]
        drawn[os.path.basename(path)] = (
            [t.get_text() for t in ax.get_legend().get_texts()],
            [c.get_paths()[0].vertices[:, 1] for c in ax.collections])
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    table = {("planner", "external_return"): {s: ([100, 200], [r / 2, r])
                                              for s, r in enumerate((500, 500, 86))},
             ("dqn", "external_return"): {s: ([100, 200], [9.0, 10.0 + s]) for s in range(3)}}
    assert run.draw_figures(table, str(tmp_path), "cartpole") == ["external_return.png"]
    labels, bands = drawn["external_return.png"]
    assert labels == ["dqn, Standard RL (3 seeds)", "planner, Waypoint-based planning (3 seeds)"]
    assert max(bands[1]) == 500 and min(bands[1]) >= 43
    assert all(0 <= b.min() and b.max() <= 500 for b in bands)


def test_figures_name_planner_s_pi_g_where_it_is_not_argmax_q(tmp_path, monkeypatch):
    """--policy-head 3: `planner`'s targets take no min (Agent.update), so its lines that say
    "TD3" name the head instead; --next-state-model 4: they name the lookahead. The paper's
    setting and the bound keep their labels."""
    drawn = {}
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, path, **kw: drawn.update(
        {os.path.basename(path): [t.get_text() for t in fig.axes[0].get_legend().get_texts()]}))
    curve = {0: ([100, 200], [0.01, 0.02])}
    table = {(m, k): curve for m, k in [("planner", "gc_return"), ("planner_paper", "gc_return"),
                                        ("planner", "gc_return_best"), ("planner", "gc_value_est")]}
    for settings, expected, td3 in [
            (None, "planner, UVFA with TD3 correction (1 seeds)", True),
            (dict(policy_head=3), "planner, UVFA, pi_g a policy head (K = 3) (1 seeds)", False),
            (dict(next_state_model=4),
             "planner, UVFA with TD3 correction, pi_g read 4 steps ahead (1 seeds)", True),
            (dict(next_state_model=True),
             "planner, UVFA with TD3 correction, pi_g read 1 step ahead (1 seeds)", True)]:
        run.draw_figures(table, str(tmp_path), "cartpole", settings)
        assert drawn["gc_return.png"][0] == expected
        assert drawn["gc_return.png"][1:3] == [
            "planner_paper, UVFA, the paper's setting (1 seeds)",
            "planner, best possible, lower bound (search over the whole episode) (1 seeds)"]
        assert ("TD3" in drawn["bias_gc.png"][0]) == td3


# ---- bench -------------------------------------------------------------------------------

def test_bench_quick_measures_consistently(tmp_path):
    """`python run.py bench --quick` writes one flat bench.json with the keys the
    Performance section reads, and the relations between them hold (no timing is
    asserted: timings belong to the benchmark)."""
    out = tmp_path / "bench.json"
    assert run.bench(quick=True, out_path=str(out)) == 0
    r = json.loads(out.read_text())
    keys = ["updates_per_s", "steps_per_s", "updates_per_s_critics3", "sgemm_gflops",
            "sgemm_gflops_1thread_rows32",
            "sgemm_gflops_1thread_rows4096", "dp_ms_per_iter_N200", "dp_iters_N200",
            "dp_paper_ms_per_iter_N200", "act_ms_N200", "act_ms_default_N200",
            "parallel_speedup", "blas", "cpu_stolen"]
    for n in (100, 200):
        keys += [f"preplan_s_N{n}", f"preplan_gflops_N{n}", f"preplan_peak_mb_N{n}"]
    assert set(keys) <= set(r)
    assert r["quick"] is True and r["network"] == "32-32" and r["cores"] == os.cpu_count()
    for rate in ("updates_per_s", "steps_per_s"):  # a rate of the median, the min, the max
        assert 0 < r[f"{rate}_min"] <= r[rate] <= r[f"{rate}_max"]
    for n in (100, 200):
        assert 0 < r[f"preplan_s_min_N{n}"] <= r[f"preplan_s_N{n}"] <= r[f"preplan_s_max_N{n}"]
        flop = n * n * 4 * sum(2 * a * b for a, b in zip((8, 32, 32), (32, 32, 2)))
        assert r[f"preplan_gflops_N{n}"] == pytest.approx(flop / r[f"preplan_s_N{n}"] / 1e9)
    assert r["parallel_speedup"] == pytest.approx(r["parallel_steps_per_s_2"]
                                                  / r["parallel_steps_per_s_1"])
    assert r["dp_iters_N200"] >= 1 and r["dp_paper_iters_N200"] >= 1
    assert r["cpu_stolen"] is None or 0 <= r["cpu_stolen"] <= 1


def test_steal_is_the_share_of_steal_jiffies_while_the_function_ran(tmp_path):
    stat = tmp_path / "stat"
    line = "cpu  {} 0 0 {} 0 0 0 {} 99 99\ncpu0 1 2 3\n"  # guest columns are not counted
    stat.write_text(line.format(100, 880, 20))

    def advance():
        stat.write_text(line.format(300, 1060, 50))
        return "result"
    assert run._steal_during(advance, str(stat)) == ("result", pytest.approx(30 / 410))
    assert run._steal_during(lambda: 7, str(stat)) == (7, None)  # no time has passed
    assert run._steal_during(lambda: 7, str(tmp_path / "absent")) == (7, None)
    stat.write_text("cpu  1 2\n")  # an older kernel without the steal column
    assert run._steal_during(lambda: 7, str(stat)) == (7, None)
