"""`navctl bench transport` and `navctl bench system`: what the bus costs.

They sit beside the CLI (not in learner/ or actors/) because they drive both
sides at once, as real processes over a real loopback bus.

- transport / ingestion: a spawned publisher blasts pre-encoded experience
  batches (so encoding is not measured) at a real `Learner` whose trainer is
  held back (seed phase longer than the test): transitions/s decoded,
  checked and inserted into the replay, and batches lost.
- transport / broadcast: 1, 2, 4 spawned receivers decode each weights
  message and load it into their networks; latency = publish to the last
  receiver's loaded copy, median of repeats.
- system: `train --actors N` for a fixed time on scene A: aggregate env
  steps/s, updates/s, policy lag; and one actor against an idle learner, to
  compare with the bare env (what publishing and weight handling cost).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from navctl.common.algorithm.config import TrainConfig, preset, variant_of
from navctl.common.sim.bench import machine_info
from navctl.common.wire import protocol as P
from navctl.common.wire.bus import free_tcp_endpoint, open_session

BATCH = P.MAX_BATCH  # transitions per message: the most an actor may send


def _experience_stream(height: int, width: int, messages: int) -> list[bytes]:
    """Consistent, pre-encoded batches of one actor (ids chain across batches)."""
    from navctl.actors.experience import ExperienceBatcher

    rng = np.random.default_rng(0)
    batcher = ExperienceBatcher("bench-0", "inc", lambda: 0)
    frames = rng.integers(0, 256, (16, height, width), dtype=np.uint8)
    out, prev = [], None
    for i in range(messages * BATCH):
        if prev is None or i % 200 == 0:
            prev = batcher.add_obs(frames[i % 16], np.zeros(3, np.float32), None)
        nxt = batcher.add_obs(frames[(i + 1) % 16], np.zeros(3, np.float32), prev)
        batcher.add_sub(0, prev, np.zeros(1, np.float32), 0.0, nxt, False, False)
        prev = nxt
        if len(batcher) == BATCH:
            out.append(P.encode(batcher.take()))
    return out


def _publisher(endpoint: str, run: str, height: int, width: int, messages: int, ready) -> None:
    payloads = _experience_stream(height, width, messages)
    session = open_session("peer", connect=[endpoint])
    pub = P.publisher(session, P.Keys(run).experience("bench-0"))
    ready.wait()
    for p in payloads:
        pub.put(p)
    time.sleep(2.0)  # let the last batches drain before the session closes
    session.close()


def ingestion(height: int, width: int, messages: int = 400) -> dict[str, Any]:
    from navctl.learner.service import Learner, LearnerOptions

    total = messages * BATCH
    cfg = preset("cpu", "drq", height=height, width=width, seed_steps=10 ** 9, total_steps=total,
                 sub_capacity=total)
    endpoint, run = free_tcp_endpoint(), "bench-ingest"
    with tempfile.TemporaryDirectory() as out:
        learner = Learner(cfg, LearnerOptions(run=run, out=Path(out), listen=[endpoint], status_every_s=0.02,
                                              log_every_s=1e9, final_eval_wait_s=0), "A", log=lambda m: None)
        ctx = mp.get_context("spawn")
        ready = ctx.Event()
        proc = ctx.Process(target=_publisher, args=(endpoint, run, height, width, messages, ready))
        proc.start()
        first: list[float] = []

        def start_clock() -> None:  # the clock starts when the first batch is in
            while learner.algo.counters.env_steps == 0 and proc.is_alive():
                time.sleep(0.0005)
            first.append(time.perf_counter())

        t = threading.Thread(target=start_clock, daemon=True)
        t.start()
        threading.Timer(3.0, ready.set).start()  # sessions meet, then the blast
        deadline = time.monotonic() + 300
        learner.run(stop=lambda: time.monotonic() > deadline or (not proc.is_alive()
                                                                  and learner.inbox.empty()))
        elapsed = time.perf_counter() - first[0] if first else float("nan")
        proc.join(30)
    got = learner.algo.counters.env_steps
    return {"frames": f"{height}x{width}", "transitions": total, "inserted": got,
            "lost_batches": learner.ingest.counts.lost + learner.overflow,
            "transitions_per_s": (got - BATCH) / elapsed if elapsed > 0 else None,
            "mb_per_s": (got - BATCH) * height * width / elapsed / 1e6 if elapsed > 0 else None}


def _receiver(endpoint: str, run: str, config: str, ready, times) -> None:
    import torch

    from navctl.common.algorithm.agent import Agent

    torch.set_num_threads(1)
    agent = Agent.fresh(TrainConfig.from_dict(json.loads(config)))
    session = open_session("peer", connect=[endpoint])

    def on_weights(sample) -> None:
        msg = P.decode(sample.payload.to_bytes(), "weights")
        agent.load_weights(msg.tensors)
        times.put((msg.version, time.time()))

    sub = session.declare_subscriber(P.Keys(run).weights, on_weights)
    ready.put(1)
    time.sleep(60)
    sub.undeclare()
    session.close()


def broadcast(preset_name: str, actors: int, repeats: int = 10) -> dict[str, Any]:
    from navctl.common.algorithm.agent import Agent

    cfg = preset(preset_name, "htaradrq")
    blob = Agent.fresh(cfg).weights_blob()
    endpoint, run = free_tcp_endpoint(), f"bench-bcast-{actors}"
    session = open_session("peer", listen=[endpoint])
    pub = P.publisher(session, P.Keys(run).weights)
    ctx = mp.get_context("spawn")
    ready, times = ctx.Queue(), ctx.Queue()
    procs = [ctx.Process(target=_receiver, args=(endpoint, run, cfg.to_json(), ready, times), daemon=True)
             for _ in range(actors)]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=120)
    time.sleep(2.0)
    latencies = []
    for v in range(repeats + 1):  # the first is a warm-up
        sent = time.time()
        pub.put(P.encode(P.Weights(learner="bench", version=v, algo="htaradrq", config=cfg.to_json(), tensors=blob)))
        arrivals = [times.get(timeout=60)[1] for _ in procs]
        if v:
            latencies.append(max(arrivals) - sent)
        time.sleep(0.2)
    for p in procs:
        p.kill()
    session.close()
    return {"preset": preset_name, "actors": actors, "weights_mb": len(blob) / 1e6,
            "latency_ms_median": 1000 * statistics.median(latencies), "latency_ms_max": 1000 * max(latencies)}


def bench_transport(actor_counts=(1, 2, 4), presets=("cpu", "paper")) -> dict[str, Any]:
    rows = [ingestion(36, 64), ingestion(144, 256, messages=100)]
    bcast = [broadcast(p, n) for p in presets for n in actor_counts]
    return {"benchmark": "transport", "machine": machine_info(), "ingestion": rows, "broadcast": bcast}


def _system_run(cfg: TrainConfig, env: str, actors: int, seconds: float,
                threads: int | None = None) -> dict[str, Any]:
    """A learner and `actors` actor processes for `seconds`; the figures from
    the learner's status and the actors' stats over the last two thirds."""
    import torch

    from navctl.actors.supervisor import Supervisor, actor_specs
    from navctl.common.threads import decide, learner_update_threads
    from navctl.learner.service import Learner, LearnerOptions

    threads = decide("learner", others=actors, requested=threads,   # as `train --actors N` decides
                     update_threads=learner_update_threads(cfg.algo.hierarchical)).torch_threads
    torch.set_num_threads(threads)
    endpoint, run = free_tcp_endpoint(), f"bench-system-{actors}"
    with tempfile.TemporaryDirectory() as out:
        learner = Learner(cfg, LearnerOptions(run=run, out=Path(out), listen=[endpoint], log_every_s=1e9,
                                              final_eval_wait_s=0), env, log=lambda m: None)
        sup = Supervisor(actor_specs(run, [env], actors, 0, [endpoint], None, evaluators=False), lambda m: None)
        sup_stop = threading.Event()
        supervisor = threading.Thread(target=sup.run, args=(sup_stop,), daemon=True)
        supervisor.start()
        marks: list[tuple[float, int, int, float, float]] = []

        def sample() -> None:
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                time.sleep(1.0)
                c = learner.algo.counters
                per_actor = [s.steps_per_s for s in learner.actor_stats.values() if s.role == "train"]
                marks.append((time.monotonic(), c.env_steps, sum(c.sub_updates), learner.lag_ema,
                              float(np.mean(per_actor)) if per_actor else 0.0))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            learner.run(stop=lambda: not sampler.is_alive())
        finally:  # a learner that fails must not leave its actors flying (and this process waiting on them)
            sup_stop.set()
            supervisor.join(timeout=60)
    begin, end = marks[len(marks) // 3], marks[-1]
    dt = end[0] - begin[0]
    return {"actors": actors, "learner_threads": threads, "variant": variant_of(cfg), "replay_ratio": cfg.replay_ratio,
            "env_steps_per_s": (end[1] - begin[1]) / dt, "updates_per_s": (end[2] - begin[2]) / dt,
            "policy_lag": float(np.mean([m[3] for m in marks[len(marks) // 3:]])),
            "actor_reported_steps_per_s": float(np.mean([m[4] for m in marks[len(marks) // 3:]]))}


def bench_system(env: str = "A", actor_counts=(1, 2, 4), seconds: float = 60.0, variant: str = "paper",
                 threads: int | None = None, sets: dict[str, Any] | None = None) -> dict[str, Any]:
    from navctl.common.sim.bench import bench_one

    train = preset("cpu", "htaradrq", variant, **{"seed_steps": 500, **(sets or {}), "total_steps": 10 ** 9})
    rows = [_system_run(train, env, n, seconds, threads) for n in actor_counts]
    # one actor, learner idle (seed phase all along): the bus's share of an actor's step
    idle = _system_run(preset("cpu", "htaradrq", seed_steps=10 ** 9, total_steps=10 ** 9), env, 1, seconds / 2)
    bare = bench_one(env, 36, 64, 3000)["env_steps_per_s"]
    return {"benchmark": "system", "machine": machine_info(), "env": env, "preset": "cpu", "training": rows,
            "idle_learner_actor_steps_per_s": idle["actor_reported_steps_per_s"], "bare_env_steps_per_s": bare,
            "actor_bus_ratio": idle["actor_reported_steps_per_s"] / bare}
