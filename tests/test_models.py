"""The policies that ship in models/: each loads as a checkpoint, its
EVAL.json states what it achieved, and it flies far better than the greedy
baseline on the same 10 episodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from navctl.common import checkpoint
from navctl.common.agent import AgentPolicy
from navctl.common.baselines import make_baseline, run_episodes

MODELS = Path(__file__).resolve().parent.parent / "models"
SHIPPED = sorted(p.name for p in MODELS.iterdir() if p.is_dir())


def test_the_shipped_models_are_the_expected_ones():
    assert {"htaradrq-A-cpu", "htaradrq-B-cpu", "htaradrq-C-cpu"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_model_beats_greedy_on_its_scene(name, make_env):
    folder = MODELS / name
    record = json.loads((folder / "EVAL.json").read_text())
    assert record["episodes"] >= 100 and 0.0 <= record["success_rate"] <= 1.0
    agent = checkpoint.load_agent(folder)
    assert agent.cfg.algo.name == name.split("-")[0] == record["algo"]
    size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    assert size < 8 * 2 ** 20, "shipped policies are policy-only checkpoints"
    env = make_env(record["env"], height=agent.cfg.height, width=agent.cfg.width)
    learned = run_episodes(env, AgentPolicy(agent), 10, seed=0)
    greedy = run_episodes(env, make_baseline("greedy", env), 10, seed=0)
    assert learned.success_rate >= greedy.success_rate + 0.4, (learned, greedy)
    assert learned.success_rate >= 0.8


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_models_record_is_what_eval_measures(name, make_env):
    """EVAL.json's figure is what `navctl eval` gives on its test episodes.
    Within two episodes of 100: another convolution kernel (the channels-last
    encoder, or another CPU's) sums in another order and can flip a near miss,
    as it flipped one episode each on A and B."""
    folder = MODELS / name
    record = json.loads((folder / "EVAL.json").read_text())
    agent = checkpoint.load_agent(folder)
    env = make_env(record["env"], height=agent.cfg.height, width=agent.cfg.width)
    measured = run_episodes(env, AgentPolicy(agent), record["episodes"], seed=record["seed"])
    assert abs(measured.success_rate - record["success_rate"]) <= 0.02, (measured.success_rate, record)


def test_loading_a_policy_leaves_the_process_on_one_torch_thread():
    """Acting beside other busy processes with several torch threads was ~50x
    slower (see `checkpoint.load_agent`); a fresh process (not this one, whose
    conftest already chose one thread) set to two beforehand."""
    import subprocess
    import sys

    code = ("import torch; torch.set_num_threads(2); from navctl.common import checkpoint; "
            f"checkpoint.load_agent({str(MODELS / 'htaradrq-A-cpu')!r}); print(torch.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split()[-1] == "1"
