"""A run's checkpoint through `maskrl export` into per-task state dicts: the weights are the
evaluated policy's (a numpy forward pass acts exactly as `maskrl enjoy` does)."""

import re
import subprocess

import numpy as np
import pytest

import maskrl_envs


@pytest.fixture(scope="module")
def ct8_run(maskrl, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cmd = [maskrl, "run", "ct8", "--scale", "0.05", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return out / "ct8-mask-lc-s86"


def greedy_returns(state_dict, task, episodes):
    """The MLP of SPEC §2.1 in numpy: h = relu(L3 relu(L2 relu(L1 x))), argmax of actor(h)."""
    env = maskrl_envs.make("ct8", task=task)
    w = {k: v.astype(np.float32) for k, v in state_dict.items()}
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            h = obs.reshape(-1)
            for layer in ("l1", "l2", "l3"):
                h = np.maximum(w[layer] @ h, 0.0)
            action = int(np.argmax(w["actor"] @ h))
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
    return returns


def test_exported_weights_act_as_the_evaluated_policy(maskrl, ct8_run):
    export = maskrl_envs.load_export(ct8_run, maskrl=maskrl)
    assert export.method == "mask-lc" and export.form == "effective"
    assert export.curriculum == "ct8" and export.global_step > 0
    assert sorted(export.state_dicts) == list(range(8))
    sd = export.state_dicts[0]
    assert list(sd) == ["l1", "l2", "l3", "actor", "critic"]
    # 12x12 pixels and the curriculum's one-hot label of 8 tasks.
    assert sd["l1"].shape == (200, 152) and sd["actor"].shape == (3, 200)
    # Binary masks over a signed-constant backbone: every weight is 0 or ±c of its layer.
    for name, weight in sd.items():
        magnitudes = np.unique(np.abs(weight))
        assert len(magnitudes) == 2 and magnitudes[0] == 0.0, name
    assert any(
        not np.array_equal(export.state_dicts[0]["l1"], export.state_dicts[k]["l1"])
        for k in range(1, 8)
    ), "tasks have their own masks"
    for task in (0, 1):
        done = subprocess.run(
            [maskrl, "enjoy", str(ct8_run), "--task", str(task), "--episodes", "3",
             "--out", str(ct8_run / f"watch-{task}.png")],
            capture_output=True, text=True,
        )
        assert done.returncode == 0, done.stderr
        expected = [float(v) for v in re.findall(r"episode \d+: return (\S+)", done.stdout)]
        assert len(expected) == 3, done.stdout
        assert greedy_returns(export.state_dicts[task], task, 3) == expected, task


def test_an_export_file_loads_and_selects_tasks(maskrl, ct8_run, tmp_path):
    path = tmp_path / "sd.safetensors"
    done = subprocess.run(
        [maskrl, "export", str(ct8_run), "--tasks", "1,3", "--out", str(path)],
        capture_output=True, text=True,
    )
    assert done.returncode == 0, done.stderr
    tensors, meta = maskrl_envs.read_safetensors(path)
    assert meta["format"] == "maskrl.state_dicts" and meta["tasks"] == "[1,3]"
    assert len(tensors) == 2 * 5
    sds = maskrl_envs.load_state_dicts(path, tasks=[3])
    assert list(sds) == [3]
    with pytest.raises(KeyError, match=r"tasks \[0\]"):
        maskrl_envs.load_state_dicts(path, tasks=[0])
    bad = subprocess.run(
        [maskrl, "export", str(ct8_run), "--tasks", "8"], capture_output=True, text=True
    )
    assert bad.returncode != 0 and "--tasks 8" in bad.stderr
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt.safetensors"):
        maskrl_envs.read_safetensors(corrupt)


def test_as_torch_gives_tensors(maskrl, ct8_run):
    torch = pytest.importorskip("torch")
    sds = maskrl_envs.load_state_dicts(ct8_run, tasks=[2], maskrl=maskrl, as_torch=True)
    net = torch.nn.Sequential(*[torch.nn.Linear(a, b, bias=False)
                                for a, b in ((152, 200), (200, 200), (200, 200), (200, 3))])
    net.load_state_dict({f"{i}.weight": sds[2][n] for i, n in enumerate(("l1", "l2", "l3", "actor"))})
