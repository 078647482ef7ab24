"""The acting loop's bookkeeping without torch: the T-frame window and the
master's choice every N steps (Algorithm 1, lines 5-18). `Agent` (torch) and
the pilot's onnxruntime policy both build on it, so a policy acts the same
way in training, in actor processes, on the bus and on a companion computer
that has no torch.

Frames are quantised to uint8 here, exactly as the replay stores them, so a
policy sees the same numbers when acting and when learning.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from navctl.common.sim.observation import STATE_SIZE

Mode = Literal["random", "explore", "eval"]


def to_u8(depth: np.ndarray) -> np.ndarray:
    """(1, H, W) or (H, W) float depth in [0, 1] -> (H, W) uint8."""
    return np.rint(np.clip(depth.reshape(depth.shape[-2:]), 0.0, 1.0) * 255.0).astype(np.uint8)


@dataclass
class Decision:
    action: np.ndarray              # (1,) float32 in [-1, 1]
    sub_policy: int                 # index of the active sub-policy
    new_segment: bool               # the master chose at this step
    attention: np.ndarray | None    # (T,) weights of the active sub-policy, if it has attention


class Acting:
    """Window and segment state of one acting agent; subclasses supply the
    networks through `master_values` (the master's Q per sub-policy) and
    `sub_action`. `overrule`, when set, replaces every master choice with
    that sub-policy (how good one sub-policy is alone: `navctl eval
    --sub-policy K`). `keep_margin` (TrainConfig.master_keep_margin): the
    greedy master keeps the flying sub-policy unless another's Q is higher
    by more than it."""

    overrule: int | None = None

    def __init__(self, frames: int, height: int, width: int, hierarchical: bool, n_sub: int, sub_steps: int,
                 seed: int = 0, keep_margin: float = 0.0):
        self.hierarchical, self.n_sub, self.sub_steps = hierarchical, n_sub, sub_steps
        self.keep_margin = keep_margin
        self.rng = np.random.default_rng(seed)
        self.window = np.zeros((frames, height, width), np.uint8)
        self.state = np.zeros(STATE_SIZE, np.float32)
        self.k = 0
        self.segment_steps = 0

    def master_values(self) -> np.ndarray:
        """The master's Q-value (M,) of each sub-policy for the current window and state."""
        raise NotImplementedError

    def choose(self) -> int:
        """The greedy master's pick: the best sub-policy, or the flying one
        where it is within `keep_margin` of the best (never at an episode's
        first decision)."""
        q = self.master_values()
        best = int(np.argmax(q))
        if self.keep_margin > 0 and self.segment_steps > 0 and q[self.k] >= q[best] - self.keep_margin:
            return self.k
        return best

    def sub_action(self, k: int, deterministic: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Sub-policy k's action (1,) and attention weights (T,) or None."""
        raise NotImplementedError

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        """Episode start: the first frame fills the whole window."""
        self.window[:] = to_u8(obs["depth"])
        self.state = np.asarray(obs["state"], np.float32)
        self.segment_steps = 0

    def observe(self, obs: dict[str, np.ndarray]) -> None:
        """After a step: the new frame enters the window, the oldest leaves."""
        self.window = np.roll(self.window, -1, axis=0)
        self.window[-1] = to_u8(obs["depth"])
        self.state = np.asarray(obs["state"], np.float32)

    def act(self, mode: Mode, epsilon: float = 0.0) -> Decision:
        """`random`: uniform action and master choice (seed phase); `explore`:
        epsilon-greedy master, sampled action; `eval`: greedy master, mean action."""
        new_segment = False
        if self.hierarchical and self.segment_steps % self.sub_steps == 0:
            new_segment = True
            if mode == "random" or (mode == "explore" and self.rng.random() < epsilon):
                self.k = int(self.rng.integers(self.n_sub))
            elif self.overrule is not None:
                self.k = self.overrule
            else:
                self.k = self.choose()
        self.segment_steps += 1
        if mode == "random":
            return Decision(self.rng.uniform(-1, 1, 1).astype(np.float32), self.k, new_segment, None)
        action, att = self.sub_action(self.k, deterministic=mode == "eval")
        return Decision(action.astype(np.float32), self.k, new_segment, att)


class AgentPolicy:
    """An acting agent behind the `reset` / `act(obs)` protocol of the episode
    loop (navctl.common.evaluation.run_episodes), acting deterministically."""

    def __init__(self, agent: Acting, mode: Mode = "eval"):
        self.agent, self.mode = agent, mode
        self.fresh = True
        self.last: Decision | None = None

    @property
    def sub_policies(self) -> int:
        return self.agent.n_sub if self.agent.hierarchical else 0

    @property
    def sub_policy(self) -> int | None:
        """The sub-policy that chose the last action (None without a hierarchy)."""
        return self.last.sub_policy if self.agent.hierarchical and self.last is not None else None

    def reset(self) -> None:
        self.fresh = True

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.fresh:
            self.agent.reset(obs)
            self.fresh = False
        else:
            self.agent.observe(obs)
        self.last = self.agent.act(self.mode)
        return self.last.action
