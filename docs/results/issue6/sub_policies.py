"""How HTARADrQ's master shares the flying among its sub-policies: on the 100
test episodes (seeds 0-99) of a shipped policy (`models/`), the share of steps each sub-policy
flew, overall and in the last 5 steps of crash episodes, and its success
with each sub-policy alone (the master overruled); and, given run
folders, how many env steps each sub-policy's replay was given in training
(each sub-policy learns only from the transitions it flew).

    .venv/bin/python docs/results/issue6/sub_policies.py OUT.json models/htaradrq-B-cpu ... [--runs runs/paper/X ...]
"""

import json
import sys
from pathlib import Path

import numpy as np

from navctl.common import checkpoint
from navctl.common.agent import AgentPolicy
from navctl.common.baselines import run_episodes
from navctl.common.env import UAVNavEnv
from navctl.experiment import VALIDATION_SEED   # the episodes `experiment ship` selects on

EPISODES, LAST = 100, 5


def test_usage(model: str) -> dict:
    agent = checkpoint.load_agent(model, seed=0)
    scene = json.loads((Path(model) / "EVAL.json").read_text())["env"]   # a shipped model's scene
    env = UAVNavEnv(scene, height=agent.cfg.height, width=agent.cfg.width)
    policy = AgentPolicy(agent)
    steps, before_crash, outcomes = np.zeros(agent.cfg.n_sub_policies, int), np.zeros(agent.cfg.n_sub_policies, int), []
    for k in range(EPISODES):
        obs, _ = env.reset(seed=k)
        policy.reset()
        flown, done, info = [], False, {}
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            flown.append(policy.last.sub_policy)
            done = terminated or truncated
        np.add.at(steps, flown, 1)
        if info["outcome"] == "crash":
            np.add.at(before_crash, flown[-LAST:], 1)
        outcomes.append(info["outcome"])
    env.close()
    share = lambda c: [round(float(x), 3) for x in c / max(1, c.sum())]
    return {"model": model, "env": scene, "episodes": EPISODES,
            "success_rate": outcomes.count("arrival") / EPISODES,
            "step_share": share(steps), f"share_in_last_{LAST}_steps_of_crashes": share(before_crash)}


def forced(model: str) -> dict:
    """Success with the master replaced by "always sub-policy k" (how good
    each sub-policy is alone) beside the master's, on the 100 validation
    episodes `experiment ship` selects on (seed 5,000,000) and on the test's
    (seed 0): a sub-policy picked on the first is fairly scored on the second."""
    agent = checkpoint.load_agent(model, seed=0)
    scene = json.loads((Path(model) / "EVAL.json").read_text())["env"]
    env = UAVNavEnv(scene, height=agent.cfg.height, width=agent.cfg.width)
    out = {"model": model, "env": scene}
    for name, seed in (("validation", VALIDATION_SEED), ("test", 0)):
        master = run_episodes(env, AgentPolicy(agent), EPISODES, seed=seed).success_rate
        alone = []
        for k in range(agent.cfg.n_sub_policies):
            agent.choose = lambda k=k: k
            alone.append(run_episodes(env, AgentPolicy(agent), EPISODES, seed=seed).success_rate)
        del agent.choose   # the master again
        out[name] = {"seed": seed, "master": master, "sub_policy_alone": alone}
    env.close()
    return out


def replay_split(run: str) -> dict:
    """Env steps each sub-policy flew over the whole run: its ring's `added`
    count in the newest checkpoint's replay."""
    with np.load(checkpoint.resolve(Path(run)) / "replay.npz") as z:
        added = [int(z[f"sub{k}.added"]) for k in range(len(z.files)) if f"sub{k}.added" in z.files]
    return {"run": run, "sub_added": added, "share": [round(a / sum(added), 3) for a in added]}


if __name__ == "__main__":
    out, args = sys.argv[1], sys.argv[2:]
    runs = args[args.index("--runs") + 1:] if "--runs" in args else []
    models = args[: args.index("--runs")] if "--runs" in args else args
    doc = {"test": [test_usage(m) for m in models], "alone": [forced(m) for m in models],
           "training": [replay_split(r) for r in runs]}
    for row in doc["test"]:
        print(f"{row['model']} on {row['env']}: success {row['success_rate']:.0%}, steps by sub-policy "
              f"{row['step_share']}, last {LAST} steps of crashes {row[f'share_in_last_{LAST}_steps_of_crashes']}")
    for row in doc["alone"]:
        for name in ("validation", "test"):
            print(f"{row['model']} on {row['env']}, {name} episodes: master {row[name]['master']:.0%}, "
                  f"one sub-policy alone {row[name]['sub_policy_alone']}")
    for row in doc["training"]:
        print(f"{row['run']}: env steps per sub-policy in training {row['sub_added']} ({row['share']})")
    Path(out).write_text(json.dumps(doc, indent=1) + "\n")
