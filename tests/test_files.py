"""Files that cannot be damaged or mixed up: crash-safe saves, and damaged or mismatched
files give one ValueError naming the file and the fault."""
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import mlp
from gcplan import Agent, Config
from mlp import MLP
from replay import ReplayBuffer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _agent_file(path, hidden=(8,)):
    agent = Agent(4, 2, Config(hidden=hidden), np.random.default_rng(0))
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
    agent = Agent(4, 2, Config(hidden=hidden), np.random.default_rng(0))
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
    expected = {"no config": "no readable Config", "config not JSON": "no readable Config",
                "newer field": "plan_horizon are unknown", "no R_target": "expected",
                "no Q": "expected", "other hidden": "Config.hidden (16,)",
                "Q_target of other sizes": "network Q_target has sizes (8, 9, 2)",
                "one-input Q": "positive integer"}[case]
    assert expected in message


def test_agent_load_round_trip_is_exact(tmp_path):
    agent = _agent_file(tmp_path / "a.npz")
    loaded, arrays = Agent.load(tmp_path / "a.npz", plan_bounds=True)
    assert loaded.cfg == Config(hidden=(8,), plan_bounds=True) and set(arrays) == {"waypoints",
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
