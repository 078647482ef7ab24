"""Peers that speak the protocol but lie: what reaches the learner's updates,
the actors' weights and the whole running system."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_learning import tiny

from navctl.actors.actor import MAX_VERSION_RATE, VERSION_SLACK_S, VersionGate
from navctl.common.wire import protocol as P
from navctl.learner.core import MAX_BAD_STREAK, HTARADrQ, TrainingDiverged


def _filled(algo: HTARADrQ, reward: float, n: int = 16) -> None:
    """n sub transitions of reward `reward` in ring 0, straight into the replay
    (as data that slipped past every check would be)."""
    rng = np.random.default_rng(0)
    h, w = algo.cfg.height, algo.cfg.width
    prev = None
    for _ in range(n + 1):
        obs = algo.replay.add_obs(rng.integers(0, 256, (h, w), dtype=np.uint8), np.zeros(3, np.float32), prev)
        if prev is not None:
            algo.replay.add_sub(0, prev, np.zeros(1, np.float32), reward, obs, False, False)
        prev = obs


def _params(algo: HTARADrQ) -> dict[str, torch.Tensor]:
    modules, _ = algo._named()
    return {f"{n}.{k}": v.clone() for n, m in modules.items() for k, v in m.state_dict().items()}


def test_a_poisoned_batch_skips_the_update_and_repeats_stop_training(tmp_path):
    """A reward of 3e38 made every parameter NaN within 25 s and training went
    on, published and checkpointed NaN: now the update is skipped with the
    parameters untouched, counted, and a streak of them ends training."""
    algo = HTARADrQ(tiny("htaradrq", seed_steps=0), seed=0)
    _filled(algo, 3e38)
    before, version = _params(algo), algo.counters.version
    assert algo.update_sub(0) is None
    after = _params(algo)
    assert all(torch.equal(before[k], after[k]) for k in before), "a skipped update changed a parameter"
    assert algo.skipped == 1 and algo.counters.version == version and algo.finite()
    with pytest.raises(TrainingDiverged, match=f"{MAX_BAD_STREAK} updates in a row skipped"):
        for _ in range(MAX_BAD_STREAK):
            algo.update_sub(0)
    # and weights that are not finite are never checkpointed
    with torch.no_grad():
        next(algo.subs[0].policy.actor.parameters()).fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="not checkpointed"):
        algo.save(tmp_path / "run", {})
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_honest_updates_reset_the_streak():
    algo = HTARADrQ(tiny("htaradrq", seed_steps=0), seed=0)
    _filled(algo, 0.5)
    for _ in range(3):
        assert algo.update_sub(0) is not None
    assert algo.skipped == 0 and algo.bad_streak == 0 and algo.counters.version == 3


def test_the_version_gate_follows_one_learner_and_plausible_versions():
    """A forged copy at version 10^15 pinned both actors to it: now versions
    are ordered within the followed learner's incarnation and may lead the
    newest seen by what a learner can reach; a restarted learner (liveliness
    gone and back) is followed at whatever version it has."""
    now = [100.0]
    gate = VersionGate(clock=lambda: now[0])
    gate.check("l1", 10 ** 15)       # nothing followed yet: the first copy that loads chooses
    gate.seen("l1", 40)
    gate.check("l1", 60)
    with pytest.raises(P.ProtocolError, match="beyond what learner l1 can have reached") as e:
        gate.check("l1", 10 ** 15)
    assert e.value.reason == "version"
    limit = 40 + int(MAX_VERSION_RATE * VERSION_SLACK_S)
    gate.check("l1", limit)
    with pytest.raises(P.ProtocolError):
        gate.check("l1", limit + 1)
    now[0] += 60.0                    # a minute on, a learner may have made 60 s of versions more
    gate.check("l1", limit + int(MAX_VERSION_RATE * 60))
    with pytest.raises(P.ProtocolError, match="not the one followed"):
        gate.check("stranger", 1)
    gate.relearn = True               # the learner's token went and came back
    gate.check("l2", 3)
    gate.seen("l2", 3)                # a restarted learner, resumed at an older version
    assert gate.learner == "l2" and not gate.relearn
    with pytest.raises(P.ProtocolError, match="not the one followed"):
        gate.check("l1", 10 ** 6)
    gate.relearn = True               # the token flickered, and the same learner is heard again
    gate.seen("l2", 4)
    with pytest.raises(P.ProtocolError, match="not the one followed"):
        gate.check("stranger", 1)     # the wait is over: no stranger slips in afterwards


# -- a hostile peer against a running learner and its actors -----------------


def _forged_weights(real: P.Weights, learner: str, version: int, nan: bool = False) -> bytes:
    from safetensors.torch import load, save

    tensors = load(real.tensors)
    if nan:
        next(iter(tensors.values())).fill_(float("nan"))
    return P.encode(P.Weights(learner=learner, version=version, algo=real.algo, config=real.config,
                              tensors=save(tensors)))


def attack(session, keys: P.Keys, status: P.LearnerStatus, victim: P.ActorStats, weights: P.Weights,
           height: int, width: int) -> dict[str, int]:
    """Every class of well-formed lie, once or a few hundred times, from one
    session: what it sent, by class. `victim` is a training actor whose id and
    incarnation the liar copies; `weights` the learner's current copy."""
    import dataclasses

    import msgpack
    from test_ingest import FakeActor
    from test_protocol import report

    sent: dict[str, int] = {}

    def put(cls: str, key: str, payload: bytes) -> None:
        session.put(key, payload)
        sent[cls] = sent.get(cls, 0) + 1

    # 1. one message that used to end a process: an eval step beyond int64, lost counters to 2^64
    body = msgpack.unpackb(P.encode(report()), raw=False)
    put("crash", keys.eval_reports, msgpack.packb({**body, "step": 2 ** 64 - 1}))
    put("crash", keys.eval_reports, msgpack.packb({**body, "actor": victim.actor, "env": victim.env}))
    shape = (height, width)
    liar = FakeActor(victim.actor, 9, incarnation=victim.incarnation, shape=shape)
    for i in range(3):  # the victim's own id and incarnation, numbered far ahead: it would look a duplicate after
        put("sequence", keys.experience(victim.actor),
            P.encode(dataclasses.replace(liar.batch(3), seq=2 ** 62 + i)))
    # 2. replay poisoning, from an actor of its own (whose batches would go in)
    poisoner = FakeActor("poisoner", 8, shape=shape)
    for name, value in (("reward", 3e38), ("states", 7.0), ("sub_policy", 99), ("master_steps", 30_000)):
        bad = poisoner.batch(3)
        arr = getattr(bad, name).copy()
        arr[:] = value
        put("poison", keys.experience(poisoner.name), P.encode(dataclasses.replace(bad, **{name: arr})))
    bad = poisoner.batch(3)
    put("poison", keys.experience(poisoner.name), P.encode(dataclasses.replace(bad, policy_version=10 ** 15)))
    # 3. version pinning: the learner's own incarnation at 10^15, a NaN copy one version on, a stranger
    put("pinning", keys.weights, _forged_weights(weights, status.learner, 10 ** 15))
    put("pinning", keys.weights, _forged_weights(weights, status.learner, status.version + 1, nan=True))
    put("pinning", keys.weights, _forged_weights(weights, "stranger", 10 ** 15))
    put("pinning", keys.learner_status, P.encode(dataclasses.replace(status, version=10 ** 15)))
    # 4. quota: one batch beyond the protocol's size, 400 made-up actor ids
    huge = FakeActor("flood", 1, length=10 ** 6, shape=shape)
    put("quota", keys.experience("flood"), P.encode(huge.batch(5000)))
    for i in range(400):
        a = FakeActor(f"made-up-{i}", 1, shape=shape)
        put("quota", keys.experience(a.name), P.encode(a.batch(3)))
        put("quota", keys.stats(a.name), P.encode(dataclasses.replace(victim, actor=a.name, episodes=2 ** 62)))
    # 8. smaller: an overflowing shape, an eval scene that is no scene
    over = msgpack.unpackb(P.encode(liar.batch(3)), raw=False)
    over["frames"]["shape"], over["frames"]["data"] = [2 ** 32, 2 ** 32, 4], b""
    put("smaller", keys.experience(victim.actor), msgpack.packb(over))
    put("smaller", keys.eval_reports, msgpack.packb({**body, "env": "A B"}))
    return sent


def memory_mb(pid: int) -> float:
    """Resident memory of a process (MB)."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for {pid}")


def unharmed(bus, procs, learner_pid: int, rss_before: float, trainers: tuple[str, ...], query=None) -> dict:
    """After an attack: every process alive, the learner's weights finite and
    loadable, updates and env steps still rising, every training actor on the
    learner's current weights (not a forged version), memory growth bounded.
    `query`: the session that may ask for weights (default the bus's)."""
    import json

    from navctl.common.algorithm.agent import Agent
    from navctl.common.algorithm.config import TrainConfig

    st = bus.wait(lambda: bus.status, procs=procs)
    updates, steps = st.updates, st.env_steps
    bus.wait(lambda: bus.status.updates > updates and bus.status.env_steps > steps, procs=procs)
    replies = [r.ok for r in (query or bus.session).get(bus.keys.weights, timeout=2.0) if r.ok is not None]
    w = P.decode(replies[0].payload.to_bytes(), "weights")
    assert w.learner == bus.status.learner
    Agent.fresh(TrainConfig.from_dict(json.loads(w.config))).load_weights(w.tensors)  # finite, sane: or raises
    version = bus.status.version

    def following() -> bool:
        return all(bus.stats[a].applied_version >= version and bus.stats[a].applied_version <= bus.status.version
                   for a in trainers)

    bus.wait(following, procs=procs)
    growth = memory_mb(learner_pid) - rss_before
    assert growth < 150, f"the learner grew by {growth:.0f} MB"
    return {"rejects": dict(bus.status.rejects), "actor_rejected": {a: bus.stats[a].rejected for a in trainers},
            "growth_mb": round(growth, 1)}
