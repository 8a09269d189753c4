"""maskrl's exact environments as Gymnasium environments, and its checkpoints as state dicts.

The environments are the Rust code maskrl trains on (CT-graph and Minigrid ports exact to the
originals, ProcGen through procgen's own library, Continual World through Meta-World worker
processes), seeded as maskrl seeds them::

    import maskrl_envs
    env = maskrl_envs.make("ct8", task=3)
    obs, info = env.reset(seed=0)
    venv = maskrl_envs.make_vec("mg10", num_envs=4, task=2, seed=86)

`maskrl_envs.names()` lists what `make` accepts (as `maskrl envs list` does);
`load_state_dicts(run_dir)` turns a run's checkpoint into per-task weights.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from . import _core
from .checkpoint import Export, load_export, load_state_dicts, read_safetensors

__all__ = [
    "Export",
    "MaskrlEnv",
    "MaskrlVecEnv",
    "load_export",
    "load_state_dicts",
    "make",
    "make_vec",
    "names",
    "read_safetensors",
]

# The curricula registered with Gymnasium as `maskrl/<name>-v0`.
CURRICULA = ("ct8", "ct12", "ct8md", "mg10", "procgen", "cw10")


def names() -> list[tuple[str, str]]:
    """The environment names `make` accepts, with a description of each."""
    return _core.names()


def _spaces(core) -> tuple[spaces.Box, spaces.Space]:
    low, high = core.obs_bounds
    observation = spaces.Box(low, high, tuple(core.obs_shape), np.float32)
    kind, n, a_low, a_high = core.action
    if kind == "discrete":
        action = spaces.Discrete(n)
    else:
        action = spaces.Box(a_low, a_high, (n,), np.float32)
    return observation, action


class MaskrlEnv(gym.Env):
    """One maskrl environment.

    `reset(seed=s)` reseeds the environment as maskrl's `Env::seed(s)` does (the CT-graph's
    streams, as in the original, do not depend on it); `reset(options={"task": k})` switches to
    task k first. `terminated` is the end of an episode in its environment, `truncated` the end
    by a time limit; `info["success"]` is Meta-World's success flag (False elsewhere).
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}

    def __init__(
        self,
        name: str,
        task: int = 0,
        render_mode: Optional[str] = None,
        _core_env: Any = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode={render_mode!r}: one of {self.metadata['render_modes']}"
            )
        self.name = name
        self._core = _core_env if _core_env is not None else _core.Env(name)
        self.observation_space, self.action_space = _spaces(self._core)
        self._discrete = isinstance(self.action_space, spaces.Discrete)
        self._shape = tuple(self._core.obs_shape)
        self.render_mode = render_mode
        self.set_task(task)

    @classmethod
    def ctgraph(cls, config: dict, task: int = 0, **kwargs) -> "MaskrlEnv":
        """A raw CT-graph from a configuration dict (the original's JSON config files)."""
        import json

        return cls("ctgraph", task, _core_env=_core.Env.ctgraph(json.dumps(config)), **kwargs)

    @property
    def num_tasks(self) -> int:
        return self._core.num_tasks

    @property
    def task(self) -> int:
        """The task of the current (or next) episode."""
        return self._core.task

    def task_name(self, task: int) -> str:
        return self._core.task_name(int(task))

    def set_task(self, task: int) -> None:
        """Switches to `task` from the next `reset` on."""
        self._core.set_task(int(task))

    def expert_action(self) -> Optional[int]:
        """The optimal action where the environment knows one (CT-graph, Minigrid)."""
        return self._core.expert_action()

    def _obs(self, raw: bytes) -> np.ndarray:
        return np.frombuffer(raw, dtype="<f4").reshape(self._shape).copy()

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        if seed is not None:
            self._core.seed(int(seed))
        if options and "task" in options:
            self.set_task(options["task"])
        return self._obs(self._core.reset()), {"task": self._core.task}

    def step(self, action):
        if self._discrete:
            raw, reward, done, truncated, success = self._core.step_discrete(int(action))
        else:
            flat = np.asarray(action, dtype=np.float32).reshape(-1)
            raw, reward, done, truncated, success = self._core.step_continuous(flat.tolist())
        terminated = bool(done and not truncated)
        return self._obs(raw), float(reward), terminated, bool(truncated), {"success": success}

    def render(self):
        if self.render_mode == "ansi":
            return self._core.render_ascii()
        if self.render_mode == "rgb_array":
            height, width, rgb = self._core.render_rgb()
            return np.frombuffer(rgb, dtype=np.uint8).reshape(height, width, 3).copy()
        return None


class MaskrlVecEnv(gym.vector.VectorEnv):
    """N environments of one name, stepped together in Rust, seeded as maskrl's actors seed
    theirs: environment i with `seed + i`, then switched to `task`.

    Episodes reset in the same step that ends them (Gymnasium's `SAME_STEP` autoreset): the
    returned observation starts the next episode, `info["final_obs"][i]` (where
    `info["_final_obs"][i]`) is the one that ended it, and `info["episode"]` carries the
    finished episodes' return `r`, length `l` and success `s` (mask `info["_episode"]`).
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, name: str, num_envs: int, task: int = 0, seed: int = 0):
        self.name = name
        self.num_envs = int(num_envs)
        self._task = int(task)
        self._core = _core.VecEnv(name, self.num_envs, int(seed), self._task)
        self.single_observation_space, self.single_action_space = _spaces(self._core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._discrete = isinstance(self.single_action_space, spaces.Discrete)
        self._shape = (self.num_envs, *self.single_observation_space.shape)

    @property
    def num_tasks(self) -> int:
        return self._core.num_tasks

    @property
    def task(self) -> int:
        return self._task

    def _obs(self, raw: bytes) -> np.ndarray:
        return np.frombuffer(raw, dtype="<f4").reshape(self._shape).copy()

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """New episodes everywhere: with `seed`, fresh environments seeded as at construction;
        `options={"task": k}` switches to task k."""
        if isinstance(seed, (list, tuple)):
            raise ValueError("seed: one integer (environment i gets seed + i), not a list")
        if options and "task" in options:
            self._task = int(options["task"])
        if seed is not None:
            self._core = _core.VecEnv(self.name, self.num_envs, int(seed), self._task)
        else:
            self._core.set_task(self._task)
        return self._obs(self._core.obs()), {}

    def step(self, actions):
        if self._discrete:
            flat = [int(a) for a in np.asarray(actions).reshape(-1)]
            out = self._core.step_discrete(flat)
        else:
            flat = np.asarray(actions, dtype=np.float32).reshape(-1)
            out = self._core.step_continuous(flat.tolist())
        raw, rewards, dones, truncs, final_raw, returns, lengths, successes = out
        dones = np.asarray(dones, dtype=bool)
        truncated = np.asarray(truncs, dtype=bool)
        terminated = dones & ~truncated
        info: dict = {}
        if dones.any():
            final = self._obs(final_raw)
            final_obs = np.empty(self.num_envs, dtype=object)
            for i in range(self.num_envs):
                final_obs[i] = final[i] if dones[i] else None
            info["final_obs"] = final_obs
            info["_final_obs"] = dones.copy()
            info["episode"] = {
                "r": np.array([r if r is not None else 0.0 for r in returns], np.float32),
                "l": np.array([n if n is not None else 0 for n in lengths], np.int64),
                "s": np.array([bool(s) for s in successes], bool),
            }
            info["_episode"] = dones.copy()
        return (
            self._obs(raw),
            np.asarray(rewards, dtype=np.float32),
            terminated,
            truncated,
            info,
        )


def make(name: str, task: int = 0, render_mode: Optional[str] = None) -> MaskrlEnv:
    """The environment `name` (see `names()`), on `task` from its first reset."""
    return MaskrlEnv(name, task=task, render_mode=render_mode)


def make_vec(name: str, num_envs: int, task: int = 0, seed: int = 0) -> MaskrlVecEnv:
    """`num_envs` environments `name` on `task`, seeded `seed + i` as maskrl's actors."""
    return MaskrlVecEnv(name, num_envs, task=task, seed=seed)


for _name in CURRICULA:
    _id = f"maskrl/{_name}-v0"
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="maskrl_envs:MaskrlEnv", kwargs={"name": _name})
