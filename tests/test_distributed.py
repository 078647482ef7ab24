"""Distributed training: the actor's experience stream rebuilds the serial
replay exactly; a learner and supervised actors over a real loopback bus."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from test_cli import NAVCTL
from test_hostile import attack, memory_mb, unharmed
from test_learning import TINY_NET

from navctl.actors.experience import ExperienceBatcher
from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.agent import Agent
from navctl.common.algorithm.config import preset
from navctl.common.algorithm.rollout import run_episode
from navctl.common.sim.env import UAVNavEnv
from navctl.common.wire import protocol as P
from navctl.common.wire.bus import free_tcp_endpoint, open_session
from navctl.learner.contract import Contract
from navctl.learner.ingest import Ingest
from navctl.learner.replay import Replay
from navctl.learner.service import Learner, LearnerOptions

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
    ingest = Ingest(distributed, Contract.of(cfg, P.MAX_BATCH))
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


def test_a_joint_run_waits_for_every_scenes_last_evaluation(tmp_path):
    """A learner at its budget with local evaluators for "open" and "A" stops
    only once both have reported the evaluation at the budget: the first to
    report used to end the run, and the other scene's curve lost its last point.
    An evaluator of a scene the run does not fly is not waited for."""
    endpoint = free_tcp_endpoint()
    cfg = preset("cpu", "drq", height=16, width=24, net=TINY_NET, total_steps=400, eval_every=200)
    learner = Learner(cfg, LearnerOptions(run="joint", out=tmp_path / "joint", listen=[endpoint],
                                          expect_evaluator=True), "open,A", 0, lambda _: None)
    learner.algo.counters.env_steps = 400  # at the budget from the start
    keys, stop, done, up = P.Keys("joint"), threading.Event(), threading.Event(), threading.Event()
    threading.Thread(target=lambda: (learner.run(stop=stop.is_set), done.set()), daemon=True).start()
    session = open_session("peer", connect=[endpoint])
    try:
        session.declare_subscriber(keys.learner_status, lambda _sample: up.set())
        pub = session.declare_publisher(keys.eval_reports)

        def hello(env: str) -> None:  # an evaluator says what it evaluates (its stats)
            session.put(keys.stats(f"eval-{env}"), P.encode(P.ActorStats(
                actor=f"eval-{env}", role="eval", incarnation="e0", host="h", pid=1, env=env, episodes=2,
                env_steps=8, successes=1, collisions=1, timeouts=0, mean_return=0.0, steps_per_s=1.0,
                applied_version=1, restarts=0, rejected=0)))

        def report(env: str) -> None:  # ...then reports
            hello(env)
            time.sleep(0.5)
            pub.put(P.encode(P.EvalReport(actor=f"eval-{env}", env=env, step=400, version=0, episodes=2,
                                          success_rate=0.5, collision_rate=0.5, timeout_rate=0.0,
                                          mean_collision_steps=3.0, mean_return=0.0, mean_steps=4.0)))

        assert up.wait(60.0), "no learner status on the bus"
        hello("C")   # an evaluator of a scene not in the run: its reports are refused, so it is not awaited
        report("open")
        assert not done.wait(4.0), "stopped before A's evaluator had its last say"
        report("A")
        assert done.wait(60.0), "still running after both scenes reported"
    finally:
        stop.set()
        session.close()
    evals = [json.loads(line) for line in (tmp_path / "joint" / "metrics.jsonl").read_text().splitlines()]
    assert sorted(r["env"] for r in evals if r["kind"] == "eval" and r["step"] == 400) == ["A", "open"]


@pytest.mark.parametrize("master_ratio", [0.0, 0.5])
def test_the_distributed_learner_owes_the_master_what_the_serial_loop_does(tmp_path, master_ratio):
    """Episodes published over a loopback bus, one batch each: the learner
    does Table I's 30 master updates per episode end after the seed phase, or
    `master_ratio` per master transition (N-step segment) those episodes
    brought, as `navctl train --serial` does; the episode whose batch arrived
    in the seed phase owes nothing, and no update is done beyond what is owed."""
    endpoint = free_tcp_endpoint()
    cfg = preset("cpu", "htaradrq", height=16, width=24, net=TINY_NET, sub_steps=3, batch_size=4, seed_steps=1,
                 total_steps=10 ** 6, master_ratio=master_ratio)
    learner = Learner(cfg, LearnerOptions(run="owed", out=tmp_path / "owed", listen=[endpoint],
                                          status_every_s=0.2), "open", 0, lambda _: None)
    c, keys, stop, done = learner.algo.counters, P.Keys("owed"), threading.Event(), threading.Event()
    threading.Thread(target=lambda: (learner.run(stop=stop.is_set), done.set()), daemon=True).start()
    session = open_session("peer", connect=[endpoint])
    env, agent = UAVNavEnv("open", height=16, width=24), Agent.fresh(cfg, seed=5)
    batcher, segments = ExperienceBatcher("a-1", "inc", lambda: 0), []
    try:
        bus = Bus(endpoint, "owed", session)
        bus.wait(lambda: bus.status)
        pub = session.declare_publisher(keys.experience("a-1"))
        for ep in range(8):
            run_episode(env, agent, batcher, 100 + ep, lambda: ("random", 1.0))
            segments.append(len(batcher.master))
            sent = c.env_steps + len(batcher.sub)
            pub.put(P.encode(batcher.take()))
            bus.wait(lambda: c.env_steps == sent, timeout=30.0)
        owed = 30 * (len(segments) - 1) if master_ratio == 0 else int(master_ratio * sum(segments[1:]))
        assert sum(segments[1:]) >= 3 * len(segments[1:]) and owed > 0
        bus.wait(lambda: c.master_updates >= owed, timeout=120.0)
        time.sleep(1.0)   # the trainer had time to overshoot, were it to
        assert c.master_updates == owed and c.episodes == len(segments)
        assert learner.rejections.count == 0
    finally:
        stop.set()
        env.close()
        session.close()
    assert done.wait(60.0)


def test_an_actor_flies_the_layouts_of_the_run_it_joins(tmp_path, monkeypatch):
    """An actor takes its configuration from the learner's weights message:
    a run trained on three layouts has its actor fly all three (its
    training env is the real one, recording each reset's layout)."""
    from navctl.actors import actor as actor_module

    flown: list[int] = []

    class Recording(UAVNavEnv):
        def reset(self, *, seed=None, options=None):
            obs, info = super().reset(seed=seed, options=options)
            flown.append(info["layout_seed"])
            return obs, info

    monkeypatch.setattr(actor_module, "UAVNavEnv", Recording)
    endpoint = free_tcp_endpoint()
    cfg = preset("cpu", "drq", height=16, width=24, net=TINY_NET, batch_size=4, seed_steps=10 ** 6,
                 total_steps=10 ** 6, layouts=3)
    learner = Learner(cfg, LearnerOptions(run="laid", out=tmp_path / "laid", listen=[endpoint],
                                          status_every_s=0.2), "open", 0, lambda _: None)
    stop, done = threading.Event(), threading.Event()
    threading.Thread(target=lambda: (learner.run(stop=stop.is_set), done.set()), daemon=True).start()
    session = open_session("peer", connect=[endpoint])
    actor = actor_module.Actor(actor_module.ActorSpec(run="laid", actor="a-1", env="open", seed=3,
                                                      connect=[endpoint], batch=8), session, stop, lambda _: None)
    flying = threading.Thread(target=actor.run, daemon=True)
    try:
        flying.start()
        deadline = time.time() + 90.0
        while len(flown) < 9 and time.time() < deadline and flying.is_alive():
            time.sleep(0.1)
        assert actor.cfg is not None and actor.cfg.layouts == 3
        assert len(flown) >= 9 and set(flown) == {0, 1, 2}, flown
    finally:
        stop.set()
        flying.join(30.0)
        actor.close()
        session.close()
    assert done.wait(60.0)


def malformed(n: int):
    """n hostile payloads: random bytes, truncated msgpack, another schema
    version, NaN arrays, wrong shapes, one over the size limit."""
    from test_protocol import experience, stats

    rng = np.random.default_rng(0)
    good = P.encode(experience())
    nan = experience()
    nan.states[0, 0] = np.nan
    shape = msgpack.unpackb(good, raw=False)
    shape["frames"]["shape"] = [3, 36, 64]
    version = {**msgpack.unpackb(P.encode(stats()), raw=False), "v": P.SCHEMA_VERSION + 1}
    kinds = [lambda: rng.bytes(int(rng.integers(0, 300))), lambda: good[: int(rng.integers(1, len(good)))],
             lambda: msgpack.packb(version), lambda: P.encode(nan), lambda: msgpack.packb(shape)]
    for i in range(n - 1):
        yield kinds[i % len(kinds)]()
    yield bytes(P.MAX_MESSAGE_BYTES + 1)


class Bus:
    """A test's own session on the run's bus: the newest learner status and actor stats."""

    def __init__(self, endpoint: str, run: str, session: zenoh.Session | None = None):
        self.session = session or open_session("peer", connect=[endpoint])
        self.keys = P.Keys(run)
        self.status: P.LearnerStatus | None = None
        self.stats: dict[str, P.ActorStats] = {}
        self.subs = [self.session.declare_subscriber(self.keys.learner_status, self._on_status),
                     self.session.declare_subscriber(self.keys.stats_all, self._on_stats)]

    def _on_status(self, sample) -> None:
        self.status = P.decode(sample.payload.to_bytes(), "learner_status")

    def _on_stats(self, sample) -> None:
        try:
            msg = P.decode(sample.payload.to_bytes(), "stats")
        except P.ProtocolError:
            return  # a test's own malformed stats: the learner's count is what it checks
        self.stats[msg.actor] = msg

    def wait(self, what, timeout: float = 90.0, procs=()):
        deadline = time.time() + timeout
        while time.time() < deadline:
            for p in procs:
                assert p.poll() is None, p.communicate()[1][-2000:]
            value = what()
            if value:
                return value
            time.sleep(0.1)
        own = {a: (s.pid, s.incarnation, s.restarts, s.env_steps, s.applied_version)
               for a, s in sorted(self.stats.items()) if not a.startswith("made-up")}
        raise AssertionError(f"timed out; status {self.status}, {len(self.stats)} actors' stats, "
                             f"the test's own (pid, incarnation, restarts, env steps, applied version): {own}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def test_an_actor_told_another_scene_than_the_runs_does_not_train_it(tmp_path):
    """`navctl actors --env A,B` beside a learner of B (named Corridor): the
    actor of B flies and its experience arrives; the actor of A says once
    why it does not fly, refuses every copy of the weights (counted) and
    sends nothing. Without the scenes in the weights, it trained the B run
    on A without a word. `navctl actors` without --env flies B."""
    endpoint = free_tcp_endpoint()
    cfg = preset("cpu", "drq", height=16, width=24, net=TINY_NET, seed_steps=10 ** 6, total_steps=10 ** 7)
    learner = Learner(cfg, LearnerOptions(run="sc", out=tmp_path / "sc", listen=[endpoint], status_every_s=0.2),
                      "Corridor", 0, lambda _: None)
    stop = threading.Event()
    threading.Thread(target=lambda: learner.run(stop=stop.is_set), daemon=True).start()
    actors = subprocess.Popen([NAVCTL, "actors", "--n", "2", "--run", "sc", "--env", "A,B", "--connect", endpoint,
                               "--prefix", "s", "--no-evaluators"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    bus, default = Bus(endpoint, "sc"), None
    try:
        bus.wait(lambda: "s-0" in bus.stats and bus.stats["s-0"].rejected >= 3 and "s-1" in bus.stats
                 and bus.stats["s-1"].env_steps > 0 and learner.ingest.counts.transitions > 0)
        a, b = bus.stats["s-0"], bus.stats["s-1"]
        assert (a.env, a.env_steps, a.episodes) == ("A", 0, 0) and b.env == "B"
        assert "s-1" in learner.ingest.actors and "s-0" not in learner.ingest.actors   # nothing of A's arrived
        # without --env, the actors fly the run's own scenes, as the learner's weights say
        default = subprocess.Popen([NAVCTL, "actors", "--n", "1", "--run", "sc", "--connect", endpoint, "--prefix", "d",
                                    "--no-evaluators"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        bus.wait(lambda: "d-0" in bus.stats and bus.stats["d-0"].env_steps > 0 and "d-0" in learner.ingest.actors)
        assert bus.stats["d-0"].env == "B" and bus.stats["d-0"].rejected == 0
    finally:
        for proc in (actors, default):
            if proc is not None:
                proc.send_signal(signal.SIGINT)
        said = actors.communicate(timeout=60)[0]
        stop.set()
        bus.close()
    refusal = "s-0: the learner of 'sc' trains on B, not on A: not flying (check --env)"
    assert said.count(refusal) == 1 and "s-1: the learner" not in said, said
    assert "supervising 1 actor(s) of run 'sc' on B" in default.communicate(timeout=60)[0]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_learner_up_actors_status_restarts_and_resume(tmp_path):
    """The multi-process story on loopback: `learner up` and `actors --n 2`
    meet; `status --json` shows both; a late session gets weights at once;
    4,000 malformed payloads on each learner key are rejected and counted; a
    peer that lies in well-formed messages (tests/test_hostile.py) changes
    nothing; a killed actor is
    restarted; the learner stops with a checkpoint on SIGINT and a resumed
    learner continues counters, weight versions and its replay while the same
    actors reconnect; SIGTERM stops the supervisor and every actor."""
    endpoint, out, run = free_tcp_endpoint(), tmp_path / "run", "itest"
    learner_cmd = [NAVCTL, "learner", "up", "--run", run, "--env", "open", "--out", str(out), "--listen", endpoint,
                   "--steps", "1000000", "--publish-every", "5", "--set", "seed_steps=100",
                   "--set", "replay_ratio=0.25", *TINY_SETS]
    popen = lambda cmd: subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # noqa
    actors = popen([NAVCTL, "actors", "--n", "2", "--run", run, "--env", "open", "--connect", endpoint,
                    "--prefix", "t", "--no-evaluators"])
    bus = Bus(endpoint, run)
    learner = None
    try:
        # actors started before the learner wait for it (no learner, no bus: nothing to see yet)
        time.sleep(3.0)
        assert actors.poll() is None and not bus.stats
        learner = popen(learner_cmd)
        # transitions from both arrive, the learner updates, weight versions >= 2 reach both actors
        both = lambda: (bus.status and bus.status.updates > 0  # noqa: E731
                        and all(a in bus.stats and bus.stats[a].applied_version >= 2 and bus.stats[a].env_steps > 0
                                for a in ("t-0", "t-1")))
        bus.wait(both, procs=(learner, actors))
        # a late joiner asks for the weights and has them within a second
        t0 = time.monotonic()
        replies = [r.ok for r in bus.session.get(bus.keys.weights, timeout=1.0) if r.ok is not None]
        assert time.monotonic() - t0 < 1.0 and len(replies) == 1
        weights = P.decode(replies[0].payload.to_bytes(), "weights")
        assert weights.algo == "htaradrq" and json.loads(weights.config)["height"] == 16
        Agent.fresh(checkpoint_config(weights)).load_weights(weights.tensors)
        # navctl status --json
        proc = subprocess.run([NAVCTL, "status", "--run", run, "--connect", endpoint, "--json", "--wait", "2"],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        doc = json.loads(proc.stdout)
        assert doc["learner"]["version"] > 0 and doc["learner"]["env_steps"] >= 100
        ids = {a["id"]: a for a in doc["actors"]}
        assert {"t-0", "t-1"} <= set(ids) and all(ids[a]["restarts"] == 0 and ids[a]["env"] == "open"
                                                  for a in ("t-0", "t-1"))
        # 4,000 malformed payloads on each key the learner listens to: all rejected, the learner trains on
        updates = bus.status.updates
        sent = 0
        for key in (bus.keys.experience("t-9"), bus.keys.stats("t-9"), bus.keys.eval_reports):
            pub = bus.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for payload in malformed(4_000):
                pub.put(payload)
                sent += 1
            pub.undeclare()
        bus.wait(lambda: bus.status.rejected >= sent, procs=(learner, actors))
        assert bus.status.rejected == sent == bus.status.rejects["malformed"]
        bus.wait(lambda: bus.status.updates > updates, procs=(learner, actors))
        # kill an actor: the supervisor restarts it, and the new process flies and sends
        pid = ids["t-0"]["pid"]
        os.kill(pid, signal.SIGKILL)
        bus.wait(lambda: bus.stats["t-0"].restarts == 1 and bus.stats["t-0"].pid != pid, procs=(learner, actors))
        steps = bus.stats["t-0"].env_steps
        bus.wait(lambda: bus.stats["t-0"].env_steps > steps + 50, procs=(learner, actors))
        # a peer that speaks the protocol and lies, every class, while training runs
        rss = memory_mb(learner.pid)
        current = next(r.ok for r in bus.session.get(bus.keys.weights, timeout=2.0) if r.ok is not None)
        lies = attack(bus.session, bus.keys, bus.status, bus.stats["t-0"],
                      P.decode(current.payload.to_bytes(), "weights"), 16, 24)
        want = {"malformed": sent + 3, "eval": 1, "sequence": 3, "contract": 6}
        bus.wait(lambda: all(bus.status.rejects.get(k, 0) >= n for k, n in want.items()), procs=(learner, actors))
        outcome = unharmed(bus, (learner, actors), learner.pid, rss, ("t-0", "t-1"))
        print("hostile peer:", lies, outcome)
        assert {k: outcome["rejects"].get(k, 0) for k in want} == want
        assert all(n >= 3 for n in outcome["actor_rejected"].values()), "each actor refused the forged weights"
        # the honest actors fly on once the learner has taken the made-up actors' 1,200 transitions
        # (well-formed, from ids it cannot tell from real ones) at its replay ratio: 8-48 s on 2 cores
        steps, t0 = {a: bus.stats[a].env_steps for a in ("t-0", "t-1")}, time.monotonic()
        bus.wait(lambda: all(bus.stats[a].env_steps > n + 50 for a, n in steps.items()), timeout=300,
                 procs=(learner, actors))
        print(f"the honest actors flew on {time.monotonic() - t0:.0f} s after the attack")
        assert bus.status.lost_batches == 0  # the dead process lost what it had not sent, and no more
        # SIGINT: the learner checkpoints and exits; the actors wait for it
        learner.send_signal(signal.SIGINT)
        _, err = learner.communicate(timeout=120)
        assert learner.returncode == 0, err[-2000:]
        before = checkpoint.read_state(out)["state"]["counters"]
        assert before["env_steps"] > 0 and before["version"] > 0
        time.sleep(1.0)
        assert actors.poll() is None
        # a resumed learner continues the counters; the same actors come back to it
        bus.status = None
        learner = popen(learner_cmd + ["--resume"])
        bus.wait(lambda: bus.status and bus.status.env_steps > before["env_steps"] + 50, procs=(learner, actors))
        assert bus.status.version >= before["version"]
        assert bus.stats["t-0"].restarts == 1 and bus.stats["t-1"].restarts == 0  # reconnected, not restarted
        learner.send_signal(signal.SIGINT)
        log, err = learner.communicate(timeout=120)
        assert learner.returncode == 0, err[-2000:]
        restored = int(log.split("replay of ")[1].split()[0])
        assert restored > 0, "the replay came back with the checkpoint"
        after = checkpoint.read_state(out)["state"]["counters"]
        assert after["env_steps"] > before["env_steps"] and after["version"] >= before["version"]
        # SIGTERM: the supervisor stops every actor and exits
        pids = [s.pid for s in bus.stats.values()]
        actors.send_signal(signal.SIGTERM)
        assert actors.wait(timeout=60) == 0
        deadline = time.time() + 10
        while any(_pid_alive(p) for p in pids) and time.time() < deadline:
            time.sleep(0.1)
        assert not any(_pid_alive(p) for p in pids)
    finally:
        bus.close()
        for p in (learner, actors):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


def checkpoint_config(weights: P.Weights):
    from navctl.common.algorithm.config import TrainConfig

    return TrainConfig.from_dict(json.loads(weights.config))


def test_actor_specs_spread_scenes_and_seeds():
    from navctl.actors.supervisor import actor_specs

    specs = actor_specs("r", ["A", "B", "C"], 4, seed=2, connect=["tcp/127.0.0.1:1"], zenoh_config=None,
                        evaluators=True, prefix="h")
    train = [s for s in specs if s.role == "train"]
    assert [s.env for s in train] == ["A", "B", "C", "A"]
    assert len({s.seed for s in train}) == 4 and len({s.actor for s in specs}) == len(specs)
    assert sorted(s.env for s in specs if s.role == "eval") == ["A", "B", "C"]


def test_actors_stop_when_their_supervisor_is_killed():
    """A supervisor killed with SIGKILL (the OOM killer's way) leaves no actor
    flying on: each gets SIGTERM from the kernel and exits."""
    sup = subprocess.Popen([NAVCTL, "actors", "--n", "2", "--run", "orphans", "--env", "open", "--connect",
                            free_tcp_endpoint(), "--no-evaluators"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        children: list[int] = []
        while time.time() < deadline and len(children) < 2:
            children = [int(c) for t in Path(f"/proc/{sup.pid}/task").iterdir()
                        for c in (t / "children").read_text().split()
                        if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]  # not the resource tracker
            time.sleep(0.2)
        assert len(children) == 2, "the supervisor never started its actors"
        time.sleep(3.0)  # the actors are past their start-up (signal armed)
        sup.kill()
        sup.wait(10)
        deadline = time.time() + 30
        while time.time() < deadline and any(_pid_alive(p) for p in children):
            time.sleep(0.2)
        assert not any(_pid_alive(p) for p in children), "an orphaned actor flies on"
    finally:
        if sup.poll() is None:
            sup.kill()


def test_actors_fly_when_their_supervisor_is_pid_1():
    """In a container the supervisor is the entry point, PID 1 of its PID
    namespace. Actors that took "my parent is PID 1" for "my supervisor died"
    killed themselves at start-up; run as PID 1 of a namespace of its own
    (`unshare --pid`), the supervisor's actors start, wait for their learner
    and stay up."""
    if subprocess.run(["unshare", "--pid", "--fork", "--mount-proc", "true"], capture_output=True).returncode:
        pytest.skip("no PID namespaces here (unshare --pid needs CAP_SYS_ADMIN)")
    sup = subprocess.Popen(["unshare", "--pid", "--fork", "--mount-proc", "--kill-child=SIGKILL",
                            NAVCTL, "actors", "--n", "2", "--run", "pid1", "--env", "open", "--connect",
                            free_tcp_endpoint(), "--no-evaluators"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(sup.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.time() + 90
        while time.time() < deadline and sum("waiting for a learner" in ln for ln in lines) < 2:
            time.sleep(0.2)
        time.sleep(3.0)  # long enough for a self-killed actor's death to be reported
        text = "".join(lines)
        assert sum("waiting for a learner" in ln for ln in lines) >= 2, text
        assert "restart" not in text and sup.poll() is None, text
        # stopped as a container engine stops it: SIGTERM to PID 1 (unshare itself ignores it)
        (pid1,) = (int(c) for t in Path(f"/proc/{sup.pid}/task").iterdir() for c in (t / "children").read_text().split())
        os.kill(pid1, signal.SIGTERM)
        assert sup.wait(30) == 0, "".join(lines)
    finally:
        if sup.poll() is None:
            sup.kill()  # the supervisor and its namespace go with unshare (--kill-child)
            sup.wait(10)
