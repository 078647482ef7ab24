"""Does a policy fail where the path detours? Success on the 100 test episodes
(seeds 0-99) split by detour = shortest free path (the planner baseline's) /
straight distance from start to goal.

    .venv/bin/python docs/results/issue6/detour.py models/htaradrq-B-cpu B docs/results/issue6/detour-B.json
"""

import json
import math
import sys

import numpy as np

from navctl.common import checkpoint
from navctl.common.agent import AgentPolicy
from navctl.common.baselines import PlannerPolicy, run_episodes
from navctl.common.env import UAVNavEnv

BINS = ((1.0, 1.1), (1.1, 1.3), (1.3, 1.6), (1.6, 99.0))  # 99: any longer detour

model, scene, out = sys.argv[1], sys.argv[2], sys.argv[3]
agent = checkpoint.load_agent(model, seed=0)
env = UAVNavEnv(scene, height=agent.cfg.height, width=agent.cfg.width)
planner = PlannerPolicy(env)
detours = []
for k in range(100):
    env.reset(seed=k)
    path = planner.plan((env.x, env.y), env.goal)
    detours.append(float(np.sum(np.hypot(*np.diff(path, axis=0).T))) / math.dist((env.x, env.y), env.goal))
outcomes = run_episodes(env, AgentPolicy(agent), 100, seed=0).outcomes
rows = []
for lo, hi in BINS:
    idx = [k for k, d in enumerate(detours) if lo <= d < hi]
    if idx:
        rows.append({"detour": [lo, hi], "episodes": len(idx),
                     "success_rate": sum(outcomes[k] == "arrival" for k in idx) / len(idx)})
        print(f"detour {lo}-{hi}: {len(idx)} episodes, success {rows[-1]['success_rate']:.0%}")
with open(out, "w") as f:
    json.dump({"model": model, "env": scene, "bins": rows, "detours": detours, "outcomes": outcomes}, f, indent=1)
