"""What an experience batch may hold in one particular run, checked before
anything of it reaches the replay.

`protocol.decode` already guarantees a well-formed batch: arrays of the right
dtypes and consistent lengths, finite floats, actions in [-1, 1]. A batch can
be all that and still lie: a reward of 3e38 makes every parameter NaN within
seconds of training on it. The contract holds each field to what an honest
actor of *this* run can produce, and a batch that breaks any part of it is
refused whole (`ProtocolError` with reason "contract"), never partly
inserted:

- at most `max_batch` sub transitions (and as many master segments), at most
  two observations per transition (each episode start adds one);
- frames of the run's size;
- states inside the env's observation space;
- rewards within what one env step can give (`EnvConfig.max_step_reward`:
  actors fly the env's own vehicle), master rewards within N of them (Eq. 8
  sums at most N steps), N = `sub_steps`;
- sub-policy and master choices below M, master segments of 1..N steps;
- a policy version this learner has reached (a version from the future was
  not acted with any weights it published).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from navctl.common.algorithm.config import TrainConfig
from navctl.common.sim.envconfig import EnvConfig
from navctl.common.sim.observation import STATE_HIGH, STATE_LOW
from navctl.common.wire.protocol import Experience, ProtocolError

STATE_SLACK = 1e-5  # float32 rounding at the space's edges


@dataclass(frozen=True)
class Contract:
    height: int
    width: int
    n_sub: int            # M
    sub_steps: int        # N
    max_batch: int        # sub transitions per message (protocol.MAX_BATCH)
    reward_bound: float   # |r| of one env step

    @classmethod
    def of(cls, cfg: TrainConfig, max_batch: int) -> "Contract":
        return cls(cfg.height, cfg.width, cfg.effective_m, cfg.sub_steps, max_batch, EnvConfig().max_step_reward)

    def check(self, m: Experience, learner_version: int) -> None:
        """Raise ProtocolError (reason "contract") naming the first broken rule."""
        n_sub, n_master, n_obs = len(m.sub_obs), len(m.master_obs), len(m.obs_ids)
        if n_sub > self.max_batch or n_master > self.max_batch or n_obs > 2 * self.max_batch + 2:
            _refuse(f"{n_obs} observations, {n_sub} transitions and {n_master} segments in one batch, "
                    f"more than a batch of {self.max_batch} holds")
        if n_obs and m.frames.shape[1:] != (self.height, self.width):
            _refuse(f"{m.frames.shape[1]}x{m.frames.shape[2]} frames, the run's are {self.height}x{self.width}")
        if np.any(m.states < STATE_LOW - STATE_SLACK) or np.any(m.states > STATE_HIGH + STATE_SLACK):
            _refuse("states outside the env's observation space")
        if np.any(np.abs(m.reward) > self.reward_bound):
            _refuse(f"a reward of {float(np.max(np.abs(m.reward))):.3g}, one env step gives at most "
                    f"{self.reward_bound:g}")
        if np.any(np.abs(m.master_reward) > self.sub_steps * self.reward_bound):
            _refuse(f"a master reward beyond {self.sub_steps} steps' worth")
        if np.any(m.sub_policy >= self.n_sub) or np.any(m.choice >= self.n_sub):
            _refuse(f"a sub-policy index beyond the run's M = {self.n_sub}")
        if np.any(m.master_steps > self.sub_steps):
            _refuse(f"a master segment longer than N = {self.sub_steps} steps")
        if m.policy_version > learner_version:
            _refuse(f"acted with weights v{m.policy_version}, this learner is at v{learner_version}")


def _refuse(why: str) -> None:
    raise ProtocolError(f"experience: {why}", reason="contract")
