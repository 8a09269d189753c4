#!/usr/bin/env python3
"""One Continual World (CW10) environment, served over stdin/stdout (SPEC §6.4).

The Rust side (`envs::metaworld`) spawns one of these per env instance. Protocol 1, binary,
little-endian:

  start      the worker prints one JSON header line:
             {"protocol":1,"obs_dim":39,"act_dim":4,"dtype":"f64","max_path_length":500,
              "tasks":[...the ten names...]}
  b"T" u8    select task k (takes effect at the next reset)    -> b"A"
  b"R"       reset                                             -> obs 39 x f64
  b"S" 4xf64 step (the client clipped the action to [-1, 1])   -> obs 39 x f64, reward f64,
                                                                  success f64, terminated u8,
                                                                  truncated u8
  b"Q"       exit 0
  on error   b"E", u32 length, UTF-8 message; exit 1

The ten tasks are Meta-World 3.1.1's `-v3` envs of `MT50(seed=1)`, each set to the first of
its MT50 train tasks, so every reset gives the same observation. `MASKRL_CW_SUITE=v2` serves
the paper's stack instead: the `-v2` envs of Meta-World at 18118a28 on mujoco-py 2.1 (their
old 4-tuple API, no truncation of their own: the worker cuts at 500 steps), with the MT50 that
Continual World builds (`np.random.seed(1)`, then `MT50()`). Building MT50 takes minutes
on a loaded 2-core machine, so the ten Task records are cached in `$MASKRL_CW_CACHE` (default
`$MASKRL_CACHE/metaworld-3.1.1/cw10-tasks-mt50-seed1.pkl`, for v2
`$MASKRL_CACHE/metaworld-v2-18118a28/cw10-v2-tasks-mt50-seed1.pkl`, `$MASKRL_CACHE` defaulting
to `~/.cache/maskrl`), written once by whichever worker builds them
(`scripts/setup-metaworld.sh` and `setup-metaworld-v2.sh` do it at set-up).

`MASKRL_CW_FAULT=<kind>:<n>[:<marker file>]` makes the worker misbehave at its n-th request
(kind `die`, `garbage`, `hang`, or `raise`/`raise-long` for an `E` report shorter/longer than
the answer it replaces), so the client's handling can be tested against the real worker; with a marker file, only the first worker to get there does (it creates the file).
"""

import json
import os
import pickle
import struct
import sys
import tempfile
import time

PROTOCOL = 1
MAX_PATH_LENGTH = 500
TASKS = [
    "hammer-v3",
    "push-wall-v3",
    "faucet-close-v3",
    "push-back-v3",
    "stick-pull-v3",
    "handle-press-side-v3",
    "push-v3",
    "shelf-place-v3",
    "window-close-v3",
    "peg-unplug-side-v3",
]
OBS_DIM = 39
ACT_DIM = 4
SUITE = os.environ.get("MASKRL_CW_SUITE", "v3")
if SUITE not in ("v3", "v2"):
    raise SystemExit(f"MASKRL_CW_SUITE={SUITE!r}: expected v3 or v2")
if SUITE == "v2":
    TASKS = [name[:-1] + "2" for name in TASKS]


def cache_path():
    root = os.environ.get("MASKRL_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "maskrl"))
    if SUITE == "v2":
        default = os.path.join(root, "metaworld-v2-18118a28", "cw10-v2-tasks-mt50-seed1.pkl")
    else:
        default = os.path.join(root, "metaworld-3.1.1", "cw10-tasks-mt50-seed1.pkl")
    return os.environ.get("MASKRL_CW_CACHE", default)


def task_records(metaworld):
    """{name: (env class name, first MT50 train task)}, from the cache or built and cached."""
    path = cache_path()
    try:
        with open(path, "rb") as f:
            cached = pickle.load(f)
        if sorted(cached) == sorted(TASKS):
            return cached
    except (OSError, EOFError, pickle.UnpicklingError):
        pass
    if SUITE == "v2":
        import numpy as np

        saved = np.random.get_state()
        np.random.seed(1)
        mt50 = metaworld.MT50()
        np.random.set_state(saved)
    else:
        mt50 = metaworld.MT50(seed=1)
    records = {}
    for name in TASKS:
        first = next(t for t in mt50.train_tasks if t.env_name == name)
        records[name] = first
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path))
    with os.fdopen(fd, "wb") as f:
        pickle.dump(records, f)
    os.replace(tmp, path)
    return records


def build_envs():
    import metaworld

    records = task_records(metaworld)
    envs = []
    if SUITE == "v2":
        from metaworld.envs.mujoco.env_dict import ALL_V2_ENVIRONMENTS

        classes = ALL_V2_ENVIRONMENTS
    else:
        classes = metaworld.ALL_V3_ENVIRONMENTS
    for name in TASKS:
        env = classes[name]()
        env.set_task(records[name])
        env.max_path_length = MAX_PATH_LENGTH
        envs.append(env)
    return envs


class Fault:
    def __init__(self, spec):
        self.kind, self.at, self.marker = None, None, None
        if spec:
            parts = spec.split(":", 2)
            self.kind, self.at = parts[0], int(parts[1])
            self.marker = parts[2] if len(parts) > 2 else None
        self.count = 0

    def tick(self, out):
        self.count += 1
        if self.kind is None or self.count != self.at:
            return
        if self.marker is not None:
            try:
                os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL))
            except FileExistsError:
                return
        if self.kind == "die":
            os._exit(9)
        if self.kind == "garbage":
            out.write(b"Z" * 64)
            out.flush()
        if self.kind == "hang":
            time.sleep(3600)
        if self.kind == "raise":
            raise RuntimeError("injected fault")
        if self.kind == "raise-long":
            raise RuntimeError("injected fault " + "x" * 400)


def read_exact(inp, n):
    data = inp.read(n)
    if len(data) != n:
        raise EOFError(f"stdin closed after {len(data)} of {n} bytes")
    return data


def serve(inp, out, envs):
    fault = Fault(os.environ.get("MASKRL_CW_FAULT"))
    task = 0
    env = envs[task]
    obs_fmt = f"<{OBS_DIM}d"
    while True:
        op = inp.read(1)
        if not op:
            return 0
        fault.tick(out)
        if op == b"T":
            k = read_exact(inp, 1)[0]
            if k >= len(envs):
                raise ValueError(f"task {k} out of range 0..{len(envs)}")
            task = k
            out.write(b"A")
        elif op == b"R":
            env = envs[task]
            obs = env.reset()
            if SUITE == "v3":
                obs = obs[0]
            out.write(struct.pack(obs_fmt, *obs))
        elif op == b"S":
            action = struct.unpack(f"<{ACT_DIM}d", read_exact(inp, 8 * ACT_DIM))
            if SUITE == "v3":
                obs, reward, terminated, truncated, info = env.step(action)
            else:
                obs, reward, terminated, info = env.step(action)
                truncated = env.curr_path_length >= MAX_PATH_LENGTH
            out.write(struct.pack(obs_fmt, *obs))
            out.write(struct.pack("<ddBB", float(reward), float(info["success"]),
                                  int(bool(terminated)), int(bool(truncated))))
        elif op == b"Q":
            return 0
        else:
            raise ValueError(f"unknown request byte {op!r}")
        out.flush()


def main():
    out = sys.stdout.buffer
    inp = sys.stdin.buffer
    # Library warnings go to stderr; stdout carries the protocol only.
    try:
        envs = build_envs()
        header = {
            "protocol": PROTOCOL,
            "obs_dim": OBS_DIM,
            "act_dim": ACT_DIM,
            "dtype": "f64",
            "max_path_length": MAX_PATH_LENGTH,
            "tasks": TASKS,
        }
        out.write((json.dumps(header) + "\n").encode())
        out.flush()
        return serve(inp, out, envs)
    except Exception as e:  # the client names the task and request; the message says why
        msg = f"{type(e).__name__}: {e}".encode()
        out.write(b"E" + struct.pack("<I", len(msg)) + msg)
        out.flush()
        # Exit at once: the client reads the end of stdout as the end of the report, and the
        # interpreter's teardown (mujoco, gymnasium) can take seconds on a busy machine.
        os._exit(1)


if __name__ == "__main__":
    sys.exit(main())
