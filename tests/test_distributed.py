"""Distributed training: the actor's experience stream rebuilds the serial
replay exactly; a learner and supervised actors over a real loopback bus."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from navctl.actors.experience import ExperienceBatcher
from navctl.common import checkpoint
from navctl.common import protocol as P
from navctl.common.agent import Agent
from navctl.common.bus import free_tcp_endpoint, open_session
from navctl.common.config import preset
from navctl.common.env import UAVNavEnv
from navctl.common.rollout import run_episode
from navctl.learner.ingest import Ingest
from navctl.learner.replay import Replay
from test_cli import NAVCTL
from test_learning import TINY_NET

TINY_SETS = ["--set", "height=16", "--set", "width=24", "--set", "batch_size=8", "--set", "net.filters=8",
             "--set", "net.lstm_hidden=16", "--set", "net.hidden=32", "--set", "net.master_hidden=32",
             "--set", "net.strides=[2,1,1,1]"]


def test_actor_stream_rebuilds_the_serial_replay():
    """The same episodes, once straight into a replay (serial) and once through
    ExperienceBatcher -> encode -> decode -> Ingest in odd-sized batches, give
    identical frames, windows and master/sub rings."""
    cfg = preset("cpu", "htaradrq", height=16, width=24, net=TINY_NET, sub_steps=3)
    envs = [UAVNavEnv("open", height=16, width=24), UAVNavEnv("open", height=16, width=24)]
    serial, distributed = Replay(cfg), Replay(cfg)
    ingest = Ingest(distributed, cfg.effective_m)
    agents = [Agent.fresh(cfg, seed=5), Agent.fresh(cfg, seed=5)]
    batcher = ExperienceBatcher("a-1", "inc", lambda: 0)

    def ship(_decision=None) -> None:
        if len(batcher) >= 7:
            ingest.insert(P.decode(P.encode(batcher.take()), "experience"), 0)

    for ep in range(4):
        run_episode(envs[0], agents[0], serial, 100 + ep, lambda: ("random", 1.0))
        run_episode(envs[1], agents[1], batcher, 100 + ep, lambda: ("random", 1.0), ship)
    ingest.insert(P.decode(P.encode(batcher.take()), "experience"), 0)
    for env in envs:
        env.close()
    assert ingest.counts.lost == ingest.counts.orphaned == ingest.counts.broken_windows == 0
    n = serial.store.count
    assert n == distributed.store.count and n > 20
    for name in ("frames", "states", "prev"):
        np.testing.assert_array_equal(getattr(serial.store, name)[:n], getattr(distributed.store, name)[:n])
    for a, b in zip(serial.sub + [serial.master], distributed.sub + [distributed.master]):
        assert a.added == b.added
        for name in ("obs", "next_obs", "action", "reward", "terminated", "truncated", "steps"):
            np.testing.assert_array_equal(getattr(a, name)[:a.added], getattr(b, name)[:b.added])
    assert serial.master.added > 0 and sum(r.added for r in serial.sub) == ingest.counts.transitions


def test_train_with_local_actors(tmp_path):
    """`navctl train --actors 2`: a learner and two actor processes (plus an
    evaluator) on a loopback bus train, evaluate and checkpoint."""
    run = tmp_path / "dist"
    proc = subprocess.run([NAVCTL, "train", "--actors", "2", "--algo", "htaradrq", "--env", "open", "--steps", "500",
                           "--out", str(run), "--set", "seed_steps=150", "--set", "eval_every=300",
                           "--set", "eval_episodes=2", *TINY_SETS], capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "with 2 actor process(es)" in proc.stdout and "checkpoint at step" in proc.stdout
    state = checkpoint.read_state(run)["state"]
    c = state["counters"]
    assert c["env_steps"] >= 500 and c["episodes"] > 0 and c["master_updates"] > 0
    updates = sum(c["sub_updates"])
    # the samples-per-insert limiter: about one update per env step after the seed phase
    assert 0 < updates <= c["env_steps"] - 150 + 500
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any(r["kind"] == "eval" and r["episodes"] == 2 for r in records)
    assert any(r["kind"] == "train" and r["lost_batches"] == 0 for r in records)
    assert json.loads((run / "run.json").read_text())["mode"] == "distributed"
