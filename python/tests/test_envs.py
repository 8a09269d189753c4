"""The Python environments against the golden vectors and against the Rust side's own
observations (`maskrl envs rollout --trace`)."""

import json
import os
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import maskrl_envs
from conftest import vectors_dir

SCALE = np.float64(1.0) / np.float64(255.0)


def ctgraph_pixels(values) -> np.ndarray:
    """u8 pixels as the CT-graph hands them out: f32((1/255) · v)."""
    return (SCALE * np.asarray(values, dtype=np.float64)).astype(np.float32)


def ctgraph_env_files():
    files = sorted(vectors_dir().glob("ctgraph_*.json"))
    assert files, f"no ctgraph_*.json in {vectors_dir()}"
    env_files = [f for f in files if "episodes" in json.loads(f.read_text())]
    assert env_files, "no CT-graph env vector file (with `episodes`)"
    return env_files


@pytest.mark.parametrize("path", ctgraph_env_files(), ids=lambda p: p.name)
def test_ctgraph_golden_episodes_replay_exactly(path):
    golden = json.loads(path.read_text())
    env = maskrl_envs.MaskrlEnv.ctgraph(golden["config"])
    assert env.action_space.n == golden["derived"]["action_dim"]
    checks = 0
    for e, episode in enumerate(golden["episodes"]):
        env.set_task(episode["task_index"])
        obs, info = env.reset()
        assert info["task"] == episode["task_index"]
        source = episode if "reset_obs" in episode else golden
        expected = ctgraph_pixels(source["reset_obs"]).reshape(obs.shape)
        np.testing.assert_array_equal(obs, expected, err_msg=f"episodes[{e}].reset")
        for t, step in enumerate(episode["steps"]):
            obs, reward, terminated, truncated, _ = env.step(step["action"])
            at = f"episodes[{e}].steps[{t}]"
            assert reward == step["reward"], at
            assert terminated == step["done"] and not truncated, at
            expected = ctgraph_pixels(step["obs"]).reshape(obs.shape)
            np.testing.assert_array_equal(obs, expected, err_msg=at)
            checks += 1
    assert checks > 0


def rust_trace(maskrl, tmp_path, name, task, seed, episodes=2):
    trace = tmp_path / "trace.jsonl"
    cmd = [maskrl, "envs", "rollout", name, "--task", str(task), "--episodes", str(episodes),
           "--policy", "random", "--seed", str(seed), "--trace", str(trace)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in trace.read_text().splitlines()]


NAMES = ["ct8", "ct8md", "mg10", "MiniGrid-LavaCrossingS9N2-v0@861", "ctgraph-d2"]
if os.environ.get("MASKRL_PROCGEN_LIB"):
    NAMES.append("procgen:starpilot")


@pytest.mark.parametrize("name", NAMES)
def test_observations_equal_the_rust_environments(maskrl, tmp_path, name):
    env = maskrl_envs.make(name)
    task = min(3, env.num_tasks - 1)
    seed = 7
    trace = rust_trace(maskrl, tmp_path, name, task, seed)
    assert trace[0]["t"] == 0
    for i, row in enumerate(trace):
        expected = np.asarray(row["obs"], dtype=np.float32)
        if row["t"] == 0:
            if i == 0:
                obs, _ = env.reset(seed=seed, options={"task": task})
            else:
                obs, _ = env.reset()
        else:
            obs, reward, terminated, truncated, _ = env.step(row["action"])
            assert np.float32(reward) == np.float32(row["reward"]), f"row {i}"
            assert (terminated or truncated) == row["done"], f"row {i}"
        np.testing.assert_array_equal(obs.reshape(-1), expected, err_msg=f"{name} row {i}")
    assert sum(row["done"] for row in trace) == 2


def test_vector_env_is_the_single_envs_seeded_as_the_actors(tmp_path):
    n, task, seed = 3, 2, 5
    venv = maskrl_envs.make_vec("ct8", n, task=task, seed=seed)
    assert venv.action_space.shape == (n,)
    singles = []
    for i in range(n):
        env = maskrl_envs.make("ct8")
        env.reset(seed=seed + i)  # VecEnv::new: seed + i, then reset
        env.set_task(task)  # set_task: reset on the task
        singles.append(env)
    vobs, _ = venv.reset(seed=seed)
    first = [s.reset()[0] for s in singles]
    np.testing.assert_array_equal(vobs, np.stack(first))
    ends = 0
    for t in range(40):
        actions = np.array([s.expert_action() for s in singles])
        vobs, rewards, terminated, truncated, info = venv.step(actions)
        for i, s in enumerate(singles):
            obs, reward, term, trunc, _ = s.step(actions[i])
            assert rewards[i] == np.float32(reward)
            assert terminated[i] == term and truncated[i] == trunc
            if term or trunc:
                ends += 1
                assert info["_final_obs"][i]
                np.testing.assert_array_equal(info["final_obs"][i], obs)
                assert info["episode"]["l"][i] > 0
                obs, _ = s.reset()
            elif "_final_obs" in info:
                assert not info["_final_obs"][i] and info["final_obs"][i] is None
            np.testing.assert_array_equal(vobs[i], obs, err_msg=f"step {t} env {i}")
    assert ends >= n, "every environment finished an expert episode"


def test_gymnasium_registration_and_spaces():
    env = gym.make("maskrl/mg10-v0")
    obs, info = env.reset(seed=1, options={"task": 4})
    assert env.observation_space.contains(obs)
    assert info["task"] == 4
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert "success" in info
    names = [n for n, _ in maskrl_envs.names()]
    assert "ct8" in names and "mg10" in names


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown environment `nope`"):
        maskrl_envs.make("nope")
    env = maskrl_envs.make("ct8")
    with pytest.raises(IndexError, match="out of range"):
        env.set_task(99)
    env.reset()
    with pytest.raises(ValueError, match="action = 7"):
        env.step(7)
    with pytest.raises(ValueError, match="num_envs = 0"):
        maskrl_envs.make_vec("ct8", 0)


def test_render_modes():
    env = maskrl_envs.make("mg10", render_mode="rgb_array")
    env.reset()
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.max() > 0
    text = maskrl_envs.make("ct8", render_mode="ansi")
    text.reset()
    assert isinstance(text.render(), str) and text.render()
