"""Experience batches from several actors into the replay; the rate limiter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_learning import TINY_NET

from navctl.common.algorithm.config import preset
from navctl.common.wire import protocol as P
from navctl.learner.contract import Contract
from navctl.learner.ingest import AGE_OUT_S, ID_MEMORY, MAX_ACTORS, SEQ_WINDOW, Ingest, RateLimiter
from navctl.learner.replay import Replay


class FakeActor:
    """An actor's stream: episodes of `length` steps, frames encoding
    (actor, episode, step), cut into batches of `per_batch` transitions."""

    def __init__(self, name: str, actor_code: int, length: int = 7, incarnation: str = "i0",
                 shape: tuple[int, int] = (16, 24)):
        self.name, self.code, self.length, self.incarnation = name, actor_code, length, incarnation
        self.shape = shape
        self.next_id, self.seq, self.episode, self.t, self.prev = 0, 0, 0, 0, -1
        self.version = 0

    def batch(self, per_batch: int) -> P.Experience:
        obs, prev, frames, sub = [], [], [], []
        for _ in range(per_batch):
            if self.prev == -1:  # episode start observation
                obs.append(self.next_id), prev.append(-1), frames.append(self._frame())
                self.prev, self.next_id = self.next_id, self.next_id + 1
            self.t += 1
            oid = self.next_id
            obs.append(oid), prev.append(self.prev), frames.append(self._frame())
            done = self.t == self.length
            sub.append((self.prev, oid, done))
            self.next_id += 1
            self.prev = -1 if done else oid
            if done:
                self.episode, self.t = self.episode + 1, 0
        m = len(sub)
        i8 = lambda xs: np.array(xs, np.int64)  # noqa: E731
        msg = P.Experience(
            actor=self.name, incarnation=self.incarnation, seq=self.seq, policy_version=self.version,
            obs_ids=i8(obs), prev_ids=i8(prev), frames=np.stack(frames), states=np.zeros((len(obs), 3), np.float32),
            sub_obs=i8([s[0] for s in sub]), sub_next=i8([s[1] for s in sub]), sub_policy=np.zeros(m, np.int8),
            action=np.zeros((m, 1), np.float32), reward=np.ones(m, np.float32),
            terminated=np.array([s[2] for s in sub]), truncated=np.zeros(m, bool),
            master_obs=i8([sub[0][0]]), master_next=i8([sub[-1][1]]), choice=np.zeros(1, np.int8),
            master_reward=np.full(1, float(m), np.float32), master_terminated=np.zeros(1, bool),
            master_truncated=np.zeros(1, bool), master_steps=np.full(1, m, np.int16))
        self.seq += 1
        return P.decode(P.encode(msg), "experience")  # exactly what the learner would see

    def _frame(self) -> np.ndarray:
        f = np.zeros(self.shape, np.uint8)
        f[0, 0], f[0, 1], f[0, 2] = self.code, self.episode % 256, self.t % 256
        return f


def make_ingest(algo="htaradrq", lag=None):
    cfg = preset("cpu", algo, height=16, width=24, batch_size=8, net=TINY_NET)
    return Ingest(Replay(cfg), Contract.of(cfg, P.MAX_BATCH), lag), cfg


def test_windows_span_batches_and_never_mix_actors():
    ingest, cfg = make_ingest()
    a, b = FakeActor("a", 1), FakeActor("b", 2)
    for _ in range(12):
        for actor in (a, b):
            ingest.insert(actor.batch(3), learner_version=0)
    c = ingest.counts
    assert c.transitions == 72 and c.lost == c.orphaned == c.broken_windows == 0
    assert c.master_transitions == 24
    batch = ingest.replay.sample(ingest.replay.sub[0], 64, np.random.default_rng(0))
    for i in range(64):
        tags = {(int(f[0, 0]), int(f[0, 1])) for f in batch.frames[i]}
        assert len(tags) == 1  # one actor, one episode per window
        steps = [int(f[0, 2]) for f in batch.frames[i]]
        assert steps == sorted(steps) and steps[-1] - steps[0] <= 3
        assert int(batch.next_frames[i, -1, 0, 2]) == steps[-1] + 1  # s' follows s


def test_whole_episodes_come_back_as_records_and_broken_ones_are_counted():
    """The learner rebuilds each actor's episodes (return, length, outcome)
    from the stream for its episode records; one it did not see whole is
    counted, not recorded with a wrong return."""
    ingest, _ = make_ingest()
    a = FakeActor("a", 1, length=7)
    for _ in range(7):
        ingest.insert(a.batch(3), 0)                     # 21 transitions: three episodes, reward 1 a step
    got = [(e.actor, e.ret, e.length, e.outcome, e.transition, e.episode) for e in ingest.take_finished()]
    assert got == [("a", 7.0, 7, "arrival", 7, 1), ("a", 7.0, 7, "arrival", 14, 2), ("a", 7.0, 7, "arrival", 21, 3)]
    assert ingest.take_finished() == []
    a.batch(3)                                           # lost: steps 1-3 of the fourth episode
    for _ in range(4):
        ingest.insert(a.batch(3), 0)
    assert [(e.ret, e.length) for e in ingest.take_finished()] == [(7.0, 7)]   # the fifth, whole
    assert ingest.counts.partial_episodes == 1
    # Eq. 7's ends: -1 at a crash; a timeout truncates
    for last_reward, truncated, outcome in ((-1.0, False, "crash"), (-1.0, True, "timeout")):
        b = FakeActor("b" + outcome, 2, length=3)
        msg = b.batch(3)
        msg = dataclasses.replace(msg, reward=np.array([0.5, 0.25, last_reward], np.float32),
                                  terminated=np.array([False, False, not truncated]),
                                  truncated=np.array([False, False, truncated]))
        ingest.insert(msg, 0)
        assert [(e.ret, e.outcome) for e in ingest.take_finished()] == [(0.75 + last_reward, outcome)]
    # an actor met mid-stream (a learner restarted under it): its running episode began unseen
    c = FakeActor("c", 3, length=5)
    c.batch(2)
    ingest.insert(c.batch(2), 0)
    ingest.insert(c.batch(2), 0)
    assert ingest.take_finished() == [] and ingest.counts.partial_episodes == 2


def test_lost_duplicate_stale_and_new_incarnation_are_counted():
    ingest, _ = make_ingest(lag=2)
    a = FakeActor("a", 1)
    ingest.insert(a.batch(3), 0)
    a.batch(3)  # lost on the way
    ingest.insert(a.batch(3), 0)
    c = ingest.counts
    # the batch after the gap starts from an observation that was lost: its first
    # sub transition and its master segment are orphaned, its first window broken
    assert c.lost == 1 and c.orphaned == 2 and c.broken_windows == 1
    dup = a.batch(3)
    ingest.insert(dup, 0)
    assert ingest.insert(dup, 0) == 0 and c.duplicate == 1
    a.version = 1
    assert ingest.insert(a.batch(3), learner_version=4) == 0 and c.stale == 1
    restarted = FakeActor("a", 1, incarnation="i1")  # the supervisor restarted it: seq and ids from 0
    lost_before = c.lost
    assert ingest.insert(restarted.batch(3), 0) == 3
    assert c.lost == lost_before


def _lie(field: str, value):
    def change(m: P.Experience) -> None:
        if field in ("policy_version", "seq"):
            setattr(m, field, value)
        else:
            arr = getattr(m, field).copy()
            arr.flat[0] = value
            setattr(m, field, arr)
    return change


def _big_frames(m: P.Experience) -> None:
    m.frames = np.zeros((len(m.obs_ids), 36, 64), np.uint8)


def _too_many(m: P.Experience) -> None:
    big = FakeActor("a", 1, length=10 ** 6).batch(P.MAX_BATCH + 1)
    for name in ("obs_ids", "prev_ids", "frames", "states", "sub_obs", "sub_next", "sub_policy", "action",
                 "reward", "terminated", "truncated"):
        setattr(m, name, getattr(big, name))


LIES = {  # well-formed batches no honest actor of this run sends, and the words of their refusal
    "reward 3e38": (_lie("reward", 3e38), "a reward of 3e\\+38"),
    "reward just beyond one step": (_lie("reward", 1.001), "at most 1"),
    "master reward": (_lie("master_reward", 1e6), "master reward beyond 5 steps"),
    "state outside its space": (_lie("states", 7.0), "outside the env's observation space"),
    "sub-policy beyond M": (_lie("sub_policy", 3), "beyond the run's M = 3"),
    "master choice beyond M": (_lie("choice", 100), "beyond the run's M = 3"),
    "segment beyond N": (_lie("master_steps", 30_000), "longer than N = 5"),
    "version from the future": (_lie("policy_version", 10 ** 15), "this learner is at v0"),
    "frames of another size": (_big_frames, "36x64 frames, the run's are 16x24"),
    "a batch beyond the protocol's": (_too_many, "more than a batch of 64"),
}


@pytest.mark.parametrize("lie", sorted(LIES))
def test_a_batch_that_breaks_the_runs_contract_is_refused_whole(lie):
    """Poisoned batches (a reward of 3e38 made every parameter NaN within
    25 s) are refused whole: nothing of them reaches the replay, no count
    moves but the actor's refusals, and the actor's next honest batch goes in
    (its master segment and first transition start in the refused batch)."""
    ingest, cfg = make_ingest()
    a = FakeActor("a", 1)
    ingest.insert(a.batch(3), 0)
    before = (ingest.replay.store.count, [r.added for r in ingest.replay.sub], ingest.replay.master.added,
              vars(ingest.counts).copy(), ingest.actors["a"].next_seq)
    change, words = LIES[lie]
    bad = a.batch(3)
    change(bad)
    with pytest.raises(P.ProtocolError, match=words) as refused:
        ingest.admit(bad, learner_version=0)
    assert refused.value.reason == "contract"
    after = (ingest.replay.store.count, [r.added for r in ingest.replay.sub], ingest.replay.master.added,
             vars(ingest.counts).copy(), ingest.actors["a"].next_seq)
    assert after == before and ingest.actors["a"].refused == 1
    # the next honest batch goes in, less its first transition, which reached back into the refused one
    assert ingest.insert(a.batch(3), 0) == 2 and ingest.counts.orphaned == 2


def test_sequence_leaps_are_refused_and_tracks_are_bounded():
    """A batch numbered 2^62 froze ingest (2^62 "lost" batches); 400 made-up
    actor ids each kept an id map: now a leap beyond the window is refused,
    the honest stream goes on, and the table of actors is bounded, aged by
    time, its memory fixed per actor."""
    clock = [0.0]
    cfg = preset("cpu", "htaradrq", height=16, width=24, batch_size=8, net=TINY_NET)
    ingest = Ingest(Replay(cfg), Contract.of(cfg, P.MAX_BATCH), clock=lambda: clock[0])
    a = FakeActor("a", 1)
    ingest.insert(a.batch(3), 0)
    honest = a.batch(3)
    with pytest.raises(P.ProtocolError, match="jumps from batch 1 to 4611686018427387904") as refused:
        ingest.insert(dataclasses.replace(honest, seq=2 ** 62), 0)
    assert refused.value.reason == "sequence" and ingest.counts.lost == 0
    # the honest stream goes on where it was
    assert ingest.insert(honest, 0) == 3 and ingest.counts.lost == ingest.counts.duplicate == 0
    within = a.batch(3)
    within.seq += SEQ_WINDOW  # a gap within the window is batches lost on the way
    ingest.insert(within, 0)
    assert ingest.counts.lost == SEQ_WINDOW
    for i in range(MAX_ACTORS - 1):
        ingest.insert(FakeActor(f"made-up-{i}", 2).batch(1), 0)
    assert len(ingest.actors) == MAX_ACTORS
    with pytest.raises(P.ProtocolError, match="no room for newcomer") as refused:
        ingest.insert(FakeActor("newcomer", 3).batch(1), 0)
    assert refused.value.reason == "quota"
    clock[0] = AGE_OUT_S + 1  # now everyone is old: the oldest (actor "a") makes room
    ingest.insert(FakeActor("newcomer", 3).batch(1), 0)
    assert "newcomer" in ingest.actors and "a" not in ingest.actors and len(ingest.actors) == MAX_ACTORS
    # an id map holds ID_MEMORY slots whatever ids arrive
    huge = FakeActor("newcomer", 3).batch(2)
    huge.seq, huge.obs_ids = 1, huge.obs_ids + 10 ** 15
    huge.prev_ids = np.where(huge.prev_ids >= 0, huge.prev_ids + 10 ** 15, -1)
    huge.sub_obs, huge.sub_next = huge.sub_obs + 10 ** 15, huge.sub_next + 10 ** 15
    huge.master_obs, huge.master_next = huge.master_obs + 10 ** 15, huge.master_next + 10 ** 15
    assert ingest.insert(huge, 0) == 2
    ids = ingest.actors["newcomer"].ids
    assert (len(ids.oid) * ids.oid.itemsize + len(ids.index) * ids.index.itemsize) == 16 * ID_MEMORY


@pytest.mark.parametrize("actors", [1, 4])
@pytest.mark.parametrize("ratio", [1.0, 0.25, 2.0])
def test_rate_limiter_holds_the_ratio_whatever_the_actor_count(actors, ratio):
    """The replay ratio (updates per inserted transition) holds within the
    slack whether actors or the learner are the faster side."""
    lim = RateLimiter(ratio=ratio, min_inserts=100, slack=50)
    rng = np.random.default_rng(actors)
    inserts = updates = 0
    for _ in range(20_000):  # actors offer 1-3 transitions each tick, the trainer tries 2 updates
        for _ in range(actors):
            n = int(rng.integers(1, 4))
            if lim.may_insert(updates, inserts):
                inserts += n
        for _ in range(2):
            if lim.may_update(updates, inserts):
                updates += 1
    assert inserts > 1000
    assert abs(updates - ratio * (inserts - 100)) <= ratio * (50 + 3 * actors) + 1
    free = RateLimiter(ratio=None)
    assert free.may_update(10 ** 9, 0) and free.may_insert(0, 10 ** 9)
