"""Peers that speak the protocol but lie: what reaches the learner's updates,
the actors' weights and the whole running system."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from navctl.actors.actor import MAX_VERSION_RATE, VERSION_SLACK_S, VersionGate
from navctl.common import protocol as P
from navctl.learner.core import MAX_BAD_STREAK, HTARADrQ, TrainingDiverged
from test_learning import tiny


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
