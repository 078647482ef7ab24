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
A batch of the wrong frame size is refused whole (ValueError): it comes from
a misconfigured actor, not from the network.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from navctl.common.protocol import Experience
from navctl.learner.replay import Replay

ID_MEMORY = 4096  # observation ids remembered per actor (windows and segments reach back < N + T)


@dataclass
class ActorTrack:
    incarnation: str
    next_seq: int = 0
    ids: dict[int, int] = field(default_factory=dict)  # actor obs id -> replay index
    newest: int = -1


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


class Ingest:
    def __init__(self, replay: Replay, n_sub_policies: int, max_policy_lag: int | None = None):
        self.replay = replay
        self.m = n_sub_policies
        self.max_policy_lag = max_policy_lag
        self.actors: dict[str, ActorTrack] = {}
        self.counts = IngestCounts()
        self.per_sub = [0] * n_sub_policies  # sub transitions inserted into each ring

    def insert(self, msg: Experience, learner_version: int) -> int:
        """Insert one batch; returns the sub transitions it added."""
        h, w = self.replay.store.frames.shape[1:]
        if len(msg.frames) and msg.frames.shape[1:] != (h, w):
            raise ValueError(f"actor {msg.actor} sends {msg.frames.shape[1]}x{msg.frames.shape[2]} frames, "
                             f"the learner stores {h}x{w}")
        track = self.actors.get(msg.actor)
        if track is None or track.incarnation != msg.incarnation:
            # first sight of this process: its sequence starts here (a learner that
            # restarts meets actors mid-stream, and cannot know what came before)
            track = self.actors[msg.actor] = ActorTrack(msg.incarnation, next_seq=msg.seq)
        c = self.counts
        if msg.seq < track.next_seq:
            c.duplicate += 1
            return 0
        c.lost += msg.seq - track.next_seq
        track.next_seq = msg.seq + 1
        if self.max_policy_lag is not None and learner_version - msg.policy_version > self.max_policy_lag:
            c.stale += 1
            return 0
        c.batches += 1
        for oid, prev, frame, state in zip(msg.obs_ids.tolist(), msg.prev_ids.tolist(), msg.frames, msg.states):
            if prev != -1 and prev not in track.ids:
                c.broken_windows += 1
            track.ids[oid] = self.replay.add_obs(frame, state, track.ids.get(prev))
            track.newest = max(track.newest, oid)
        added = 0
        for o, n, k, a, r, te, tr in zip(msg.sub_obs.tolist(), msg.sub_next.tolist(), msg.sub_policy.tolist(),
                                         msg.action, msg.reward.tolist(), msg.terminated.tolist(),
                                         msg.truncated.tolist()):
            if o in track.ids and n in track.ids and k < self.m:
                self.replay.add_sub(k, track.ids[o], a, r, track.ids[n], te, tr)
                self.per_sub[k] += 1
                c.episode_ends += te or tr
                added += 1
            else:
                c.orphaned += 1
        if self.replay.master is not None:
            for o, n, k, r, te, tr, s in zip(msg.master_obs.tolist(), msg.master_next.tolist(),
                                             msg.choice.tolist(), msg.master_reward.tolist(),
                                             msg.master_terminated.tolist(), msg.master_truncated.tolist(),
                                             msg.master_steps.tolist()):
                if o in track.ids and n in track.ids and k < self.m:
                    self.replay.add_master(track.ids[o], k, r, track.ids[n], te, tr, s)
                    c.master_transitions += 1
                else:
                    c.orphaned += 1
        c.transitions += added
        if len(track.ids) > 2 * ID_MEMORY:  # forget ids no window or segment can reach any more
            track.ids = {i: j for i, j in track.ids.items() if i > track.newest - ID_MEMORY}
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
