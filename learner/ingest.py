"""From actors' experience batches into the replay, and the rate limiter.

Each actor numbers its observations from 0 per incarnation (a restarted actor
process is a new incarnation) and its batches by `seq`. The ingest keeps, per
actor, a bounded map from those ids to replay indices, so windows and
transitions that reach back into earlier batches resolve, and it accounts
for everything it does not insert:
- lost: batches skipped in an incarnation's sequence after its first batch
  reached this learner (they never arrived);
- duplicate: a batch with a sequence number already seen;
- stale: a batch acted with weights more than `max_policy_lag` versions old;
- orphaned: a transition whose observations are unknown (their batch was lost
  or dropped); an observation whose predecessor is unknown starts a fresh
  window instead (counted in `broken_windows`).
A batch that breaks the run's contract (navctl.learner.contract: batch size,
frame size, rewards, states, indices, a version from the future) is refused
whole by `admit`, and `insert` refuses one whose sequence number leaps more
than `SEQ_WINDOW` batches ahead (an honest stream cannot: an actor sends only
while the learner hears it); both raise ProtocolError and change nothing.

The ingest also rebuilds each actor's episodes from the stream (return,
length, outcome: Eq. 7 ends an episode with +1 at arrival and -1 at a crash,
a timeout truncates it), so a distributed run writes the same episode
records as a serial one; an episode with a transition this learner did not
insert (lost, stale, orphaned, or begun before it heard the actor) is
counted in `partial_episodes` instead.

Memory is bounded whatever peers send: each actor's id map is a fixed ring
of `ID_MEMORY` slots, and at most `MAX_ACTORS` actors are tracked; when the
table is full, an actor not heard for `AGE_OUT_S` makes room for a new one,
and without such a one the newcomer is refused (reason "quota").
"""

from __future__ import annotations

import time
from array import array
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from navctl.common.wire.protocol import Experience, ProtocolError
from navctl.learner.contract import Contract
from navctl.learner.replay import Replay

ID_MEMORY = 4096   # observation ids remembered per actor (windows and segments reach back < N + T)
SEQ_WINDOW = 256   # batches an incarnation's sequence may skip at once
MAX_ACTORS = 512   # actors tracked at once (64 KB each)
AGE_OUT_S = 60.0   # an actor not heard for this long may be forgotten


class IdRing:
    """Actor observation id -> replay index for the newest `ID_MEMORY` ids
    (an incarnation numbers its observations 0, 1, 2, ...): fixed memory,
    16 bytes a slot (`array`, whose single items read faster than numpy's)."""

    def __init__(self) -> None:
        self.oid = array("q", [-1]) * ID_MEMORY
        self.index = array("q", [0]) * ID_MEMORY

    def get(self, oid: int) -> int | None:
        j = oid % ID_MEMORY
        return self.index[j] if self.oid[j] == oid else None

    def __contains__(self, oid: int) -> bool:
        return self.oid[oid % ID_MEMORY] == oid

    def __setitem__(self, oid: int, index: int) -> None:
        j = oid % ID_MEMORY
        self.oid[j], self.index[j] = oid, index

    def __getitem__(self, oid: int) -> int:
        return self.index[oid % ID_MEMORY]


@dataclass
class ActorTrack:
    incarnation: str
    next_seq: int = 0
    ids: IdRing = field(default_factory=IdRing)
    heard: float = 0.0      # monotonic time of the last batch
    refused: int = 0        # batches of this actor refused (contract, sequence)
    whole: bool = False     # every transition of the running episode was inserted
    ret: float = 0.0        # the running episode's return and length so far
    length: int = 0


@dataclass
class EpisodeEnd:
    """An episode of an actor whose every transition was inserted."""

    actor: str
    transition: int         # the ingest's count of inserted transitions at its last one
    episode: int            # ...and of episode ends
    ret: float
    length: int
    outcome: str            # arrival, crash or timeout


@dataclass
class IngestCounts:
    batches: int = 0
    transitions: int = 0
    master_transitions: int = 0
    lost: int = 0
    duplicate: int = 0
    stale: int = 0
    orphaned: int = 0
    broken_windows: int = 0
    episode_ends: int = 0   # inserted sub transitions that ended an episode
    partial_episodes: int = 0   # ...of them, episodes with a transition not inserted


class Ingest:
    def __init__(self, replay: Replay, contract: Contract, max_policy_lag: int | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.replay, self.contract = replay, contract
        self.max_policy_lag = max_policy_lag
        self.clock = clock
        self.actors: dict[str, ActorTrack] = {}
        self.counts = IngestCounts()
        self.per_sub = [0] * contract.n_sub  # sub transitions inserted into each ring
        # whole episodes since the last take_finished (bounded: a caller that never takes keeps the newest)
        self.finished: deque[EpisodeEnd] = deque(maxlen=4096)

    def _track(self, msg: Experience) -> ActorTrack:
        """This actor's track; a new incarnation (a restarted process) starts
        one: its sequence counts from its first batch here (a learner that
        restarts meets actors mid-stream, and cannot know what came before)."""
        track = self.actors.get(msg.actor)
        if track is not None and track.incarnation == msg.incarnation:
            if msg.seq > track.next_seq + SEQ_WINDOW:
                track.refused += 1
                raise ProtocolError(f"experience: {msg.actor} jumps from batch {track.next_seq} to {msg.seq}",
                                    reason="sequence")
            return track
        if track is None and len(self.actors) >= MAX_ACTORS:
            now = self.clock()
            oldest = min(self.actors, key=lambda a: self.actors[a].heard)
            if now - self.actors[oldest].heard < AGE_OUT_S:
                raise ProtocolError(f"experience: {MAX_ACTORS} actors heard in the last {AGE_OUT_S:g} s, "
                                    f"no room for {msg.actor}", reason="quota")
            del self.actors[oldest]
        refused = track.refused if track is not None else 0
        # a process's first batch starts its first episode; a later one is mid-episode
        track = self.actors[msg.actor] = ActorTrack(msg.incarnation, next_seq=msg.seq, refused=refused,
                                                    whole=msg.seq == 0)
        return track

    def take_finished(self) -> list[EpisodeEnd]:
        """The whole episodes ended since the last call."""
        done = list(self.finished)
        self.finished.clear()
        return done

    def admit(self, msg: Experience, learner_version: int) -> None:
        """The run's contract, before a batch takes any room: ProtocolError
        (counted in its actor's `refused`) or nothing. The learner admits in
        its bus callback, so a lying batch never even waits in the inbox."""
        try:
            self.contract.check(msg, learner_version)
        except ProtocolError:
            track = self.actors.get(msg.actor)
            if track is not None:
                track.refused += 1
            raise

    def insert(self, msg: Experience, learner_version: int) -> int:
        """Insert one admitted batch; returns the sub transitions it added. A
        sequence leap or a full actor table raises ProtocolError and leaves
        every count but the actor's `refused` as it was."""
        track = self._track(msg)
        track.heard = self.clock()
        c = self.counts
        if msg.seq < track.next_seq:
            c.duplicate += 1
            return 0
        c.lost += msg.seq - track.next_seq
        track.whole &= msg.seq == track.next_seq
        track.next_seq = msg.seq + 1
        if self.max_policy_lag is not None and learner_version - msg.policy_version > self.max_policy_lag:
            c.stale += 1
            track.whole = False
            return 0
        c.batches += 1
        ids = track.ids
        for oid, prev, frame, state in zip(msg.obs_ids.tolist(), msg.prev_ids.tolist(), msg.frames, msg.states):
            before = ids.get(prev) if prev != -1 else None
            if prev != -1 and before is None:
                c.broken_windows += 1
            ids[oid] = self.replay.add_obs(frame, state, before)
        added = 0
        for o, n, k, a, r, te, tr in zip(msg.sub_obs.tolist(), msg.sub_next.tolist(), msg.sub_policy.tolist(),
                                         msg.action, msg.reward.tolist(), msg.terminated.tolist(),
                                         msg.truncated.tolist()):
            if o in ids and n in ids:
                self.replay.add_sub(k, ids[o], a, r, ids[n], te, tr)
                self.per_sub[k] += 1
                c.episode_ends += te or tr
                added += 1
                track.ret, track.length = track.ret + r, track.length + 1
            else:
                c.orphaned += 1
                track.whole = False
            if te or tr:
                if track.whole:
                    outcome = "timeout" if tr else "arrival" if r > 0 else "crash"
                    self.finished.append(EpisodeEnd(msg.actor, c.transitions + added, c.episode_ends, track.ret,
                                                    track.length, outcome))
                elif o in ids and n in ids:
                    c.partial_episodes += 1
                track.whole, track.ret, track.length = True, 0.0, 0
        if self.replay.master is not None:
            for o, n, k, r, te, tr, s in zip(msg.master_obs.tolist(), msg.master_next.tolist(),
                                             msg.choice.tolist(), msg.master_reward.tolist(),
                                             msg.master_terminated.tolist(), msg.master_truncated.tolist(),
                                             msg.master_steps.tolist()):
                if o in ids and n in ids:
                    self.replay.add_master(ids[o], k, r, ids[n], te, tr, s)
                    c.master_transitions += 1
                else:
                    c.orphaned += 1
        c.transitions += added
        return added


class RateLimiter:
    """Keeps sub-policy updates per inserted transition near `ratio` (Reverb's
    samples-per-insert limiter): updates wait while they are ahead, inserts
    wait while they are ahead, each by at most `slack` transitions, so the
    learner's replay ratio is the same however many actors feed it.
    `ratio=None` runs free (update as fast as possible)."""

    def __init__(self, ratio: float | None = 1.0, min_inserts: int = 0, slack: int = 1000):
        if ratio is not None and ratio <= 0:
            raise ValueError("ratio must be positive (or None for free-running)")
        self.ratio, self.min_inserts, self.slack = ratio, min_inserts, slack

    def may_update(self, updates: int, inserts: int) -> bool:
        if inserts < self.min_inserts:
            return False
        return self.ratio is None or updates < self.ratio * (inserts - self.min_inserts) + self.slack * self.ratio

    def credit(self, updates: int, inserts: int) -> int | None:
        """Inserts `may_insert` allows from here on (None: no limit); actors
        hear it through the learner's status and hold back instead of flooding."""
        if self.ratio is None:
            return None
        return int(self.min_inserts + updates / self.ratio + self.slack - inserts)

    def may_insert(self, updates: int, inserts: int) -> bool:
        if self.ratio is None or inserts < self.min_inserts:
            return True
        return (inserts - self.min_inserts) * self.ratio < updates + self.slack * self.ratio
