"""Regenerates minigrid_gym_minigrid102_crosscheck.json with the paper's versions.

Same format as VECTORS.md §3 (minigrid_*.json), for sizes, crossing counts and
seeds beyond MG10 (sizes 5..15, N 0..9, 64-bit seeds, a time-out). Only for
regeneration: the Rust tests read the JSON and need no Python.

    python3.11 -m venv /tmp/venv
    /tmp/venv/bin/pip install numpy==1.23.5 gym==0.24.0 gym_minigrid==1.0.2
    /tmp/venv/bin/python gen_minigrid_crosscheck.py minigrid_gym_minigrid102_crosscheck.json

`terminated` is "the agent stands on the goal or lava after a done step" and
`truncated` is "step_count >= max_steps", i.e. the gymnasium flags that
gym_minigrid 1.0.2 folds into `done`.
"""
import json, sys, collections, warnings
warnings.filterwarnings("ignore")
import numpy as np
from gym_minigrid.minigrid import Wall, Lava, Goal
from gym_minigrid.envs.crossing import CrossingEnv

def bfs(env):
    g = env.grid; W = g.width
    start = (1, 1, 0); prev = {start: None}; q = collections.deque([start])
    vec = [(1,0),(0,1),(-1,0),(0,-1)]
    while q:
        s = q.popleft(); x, y, d = s
        for a in range(3):
            if a == 0: n = (x, y, (d+3)%4)
            elif a == 1: n = (x, y, (d+1)%4)
            else:
                nx, ny = x+vec[d][0], y+vec[d][1]; c = g.get(nx, ny)
                if c is not None and c.type in ('wall', 'lava'): continue
                if c is not None and c.type == 'goal':
                    acts = [2]; t = s
                    while prev[t] is not None: t, aa = prev[t]; acts.append(aa)
                    return acts[::-1]
                n = (nx, ny, d)
            if n not in prev: prev[n] = (s, a); q.append(n)
    return None

def cellcode(c):
    return [1,0,0] if c is None else [int(v) for v in c.encode()]

def run(env, seed, actions):
    env.seed(seed); env.reset(); traj = []
    for a in actions:
        obs, r, done, _ = env.step(a)
        c = env.grid.get(*env.agent_pos)
        term = done and c is not None and c.type in ('goal', 'lava')
        traj.append(dict(a=int(a), r=round(float(r), 10), terminated=bool(term),
                         truncated=bool(env.step_count >= env.max_steps),
                         agent_pos=[int(v) for v in env.agent_pos], agent_dir=int(env.agent_dir),
                         obs=obs['image'].tolist()))
        if done: break
    return traj

layouts = []
rs = np.random.RandomState(0)
for kind, S, N, seed in [(k, S, N, seed) for (k, S, N) in [("Simple",5,1),("Lava",7,2),("Simple",11,5),("Lava",11,5),("Lava",13,3),("Simple",15,4),("Lava",9,3),("Simple",9,0),("Lava",5,9)] for seed in ([0, 18446744073709551615, 4294967296] if S == 5 else [0, 18446744073709551615])]:
    env = CrossingEnv(size=S, num_crossings=N, obstacle_type=Wall if kind == "Simple" else Lava)
    env.seed(seed); obs = env.reset()
    g = env.grid
    asc = []
    for y in range(S):
        row = ''
        for x in range(S):
            c = g.get(x, y)
            row += '>' if (x, y) == (1, 1) else '.' if c is None else {'wall':'#','lava':'L','goal':'G'}[c.type]
        asc.append(row)
    cells = lambda t: [[x, y] for x in range(S) for y in range(S) if g.get(x,y) is not None and g.get(x,y).type == t and 0 < x < S-1 and 0 < y < S-1]
    opt = bfs(env)
    p = [0.4, 0.4, 0.2] if S <= 5 else [0.25, 0.25, 0.5]
    rand = [int(a) for a in rs.choice(3, size=(env.max_steps + 5 if S == 5 else 60), p=p)]
    layouts.append(dict(env=f"MiniGrid-{kind}CrossingS{S}N{N}-v0", seed=seed, width=S, height=S, max_steps=env.max_steps,
        agent_view_size=7, see_through_walls=False, agent_start_pos=[1,1], agent_start_dir=0, goal_pos=[S-2,S-2],
        lava_cells=cells('lava'), inner_wall_cells=cells('wall'), ascii=asc,
        grid_encoding=[[cellcode(g.get(x,y)) for y in range(S)] for x in range(S)],
        reset_obs=obs['image'].tolist(), optimal_actions=opt,
        optimal_trajectory=[{k: v for k, v in e.items() if k not in ('agent_pos','agent_dir')} for e in run(env, seed, opt)],
        random_trajectory=run(env, seed, rand)))
    print(layouts[-1]['env'], seed, len(opt), len(layouts[-1]['random_trajectory']), layouts[-1]['random_trajectory'][-1]['truncated'], file=sys.stderr)
json.dump(dict(versions="gym_minigrid 1.0.2, gym 0.24.0", numpy=np.__version__, encoding={}, layouts=layouts), open(sys.argv[1], 'w'), separators=(',', ':'))
