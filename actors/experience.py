"""The actor's side of the replay: a `Sink` for the episode loop that cuts the
stream into numbered `Experience` messages.

Observation ids count from 0 per incarnation (process start) and a
transition names its observations by id, so the learner can rebuild T-frame
windows and N-step segments that reach back into earlier batches
(navctl.learner.ingest). Nothing here is float-converted or stacked: frames
leave as the uint8 the replay stores.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from navctl.common.sim.observation import STATE_SIZE
from navctl.common.wire.protocol import Experience


class ExperienceBatcher:
    def __init__(self, actor: str, incarnation: str, version: Callable[[], int]):
        self.actor, self.incarnation, self.version = actor, incarnation, version
        self.next_id = 0
        self.seq = 0
        self._clear()

    def _clear(self) -> None:
        self.obs: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.sub: list[tuple[int, int, int, float, float, bool, bool]] = []
        self.master: list[tuple[int, int, int, float, bool, bool, int]] = []
        self.first_version: int | None = None

    # -- the Sink protocol (navctl.common.algorithm.rollout) ------------------------------

    def add_obs(self, frame: np.ndarray, state: np.ndarray, prev: int | None) -> int:
        oid = self.next_id
        self.next_id += 1
        self.obs.append((oid, -1 if prev is None else prev, frame, np.asarray(state, np.float32)))
        return oid

    def add_sub(self, k: int, obs: int, action: np.ndarray, reward: float, next_obs: int,
                terminated: bool, truncated: bool) -> None:
        if self.first_version is None:
            self.first_version = self.version()
        self.sub.append((obs, next_obs, k, float(np.asarray(action).reshape(-1)[0]), float(reward),
                         bool(terminated), bool(truncated)))

    def add_master(self, obs: int, choice: int, reward: float, next_obs: int, terminated: bool,
                   truncated: bool, steps: int) -> None:
        self.master.append((obs, next_obs, choice, float(reward), bool(terminated), bool(truncated), steps))

    # -- batches ---------------------------------------------------------------

    def __len__(self) -> int:
        """Sub-policy transitions waiting to be sent."""
        return len(self.sub)

    def take(self) -> Experience | None:
        """Everything added since the last take as one message (None if no
        transition is waiting). The policy version is the one the batch's first
        transition was acted with: the learner's staleness test is then
        conservative."""
        if not self.sub and not self.master:
            return None
        obs, sub, master = self.obs, self.sub, self.master
        version = self.first_version if self.first_version is not None else self.version()
        self._clear()
        i8 = lambda xs: np.asarray(xs, np.int64)  # noqa: E731
        col = lambda rows, j: [r[j] for r in rows]  # noqa: E731
        frames = np.stack(col(obs, 2)) if obs else np.zeros((0, 1, 1), np.uint8)
        msg = Experience(
            actor=self.actor, incarnation=self.incarnation, seq=self.seq, policy_version=version,
            obs_ids=i8(col(obs, 0)), prev_ids=i8(col(obs, 1)), frames=frames.astype(np.uint8),
            states=np.asarray(col(obs, STATE_SIZE), np.float32).reshape(-1, STATE_SIZE),
            sub_obs=i8(col(sub, 0)), sub_next=i8(col(sub, 1)), sub_policy=np.asarray(col(sub, 2), np.int8),
            action=np.asarray(col(sub, 3), np.float32).reshape(-1, 1),
            reward=np.asarray(col(sub, 4), np.float32), terminated=np.asarray(col(sub, 5), bool),
            truncated=np.asarray(col(sub, 6), bool),
            master_obs=i8(col(master, 0)), master_next=i8(col(master, 1)),
            choice=np.asarray(col(master, 2), np.int8), master_reward=np.asarray(col(master, 3), np.float32),
            master_terminated=np.asarray(col(master, 4), bool), master_truncated=np.asarray(col(master, 5), bool),
            master_steps=np.asarray(col(master, 6), np.int16))
        self.seq += 1
        return msg
