"""One training episode of Algorithm 1 (lines 5-18), written once for the
serial loop and for actor processes.

The episode loop does not know where transitions go: it hands observations,
sub-policy transitions and master segments to a `Sink` (the learner's replay
in the serial loop, an experience batcher in an actor), which returns an id
for each observation so transitions can refer to them. Every N steps (and at
the episode end) the finished segment becomes a master transition with its
summed reward (Eq. 8).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np

from navctl.common.algorithm.agent import Agent, Decision, Mode, to_u8
from navctl.common.sim.env import UAVNavEnv


class Sink(Protocol):
    def add_obs(self, frame: np.ndarray, state: np.ndarray, prev: int | None) -> int: ...

    def add_sub(self, k: int, obs: int, action: np.ndarray, reward: float, next_obs: int,
                terminated: bool, truncated: bool) -> None: ...

    def add_master(self, obs: int, choice: int, reward: float, next_obs: int, terminated: bool,
                   truncated: bool, steps: int) -> None: ...


@dataclass
class Episode:
    ret: float
    steps: int
    info: dict[str, Any]  # the env's last info (its "outcome": arrival, crash or timeout)


def run_episode(env: UAVNavEnv, agent: Agent, sink: Sink, seed: int,
                mode: Callable[[], tuple[Mode, float]],
                after_step: Callable[[Decision], None] = lambda d: None, greedy: bool = False) -> Episode:
    """Fly one episode. `mode()` is asked before every step for the acting mode
    and the master's epsilon (the seed phase ends mid-episode); `greedy` flies
    its exploring steps as the tests do instead (greedy master, mean actions:
    TrainConfig.greedy_episodes); `after_step` runs after each transition
    reached the sink (the serial loop updates there)."""
    obs, _ = env.reset(seed=seed)
    agent.reset(obs)
    idx = sink.add_obs(to_u8(obs["depth"]), obs["state"], None)
    seg_start, seg_choice, seg_reward, seg_steps = idx, 0, 0.0, 0
    ret, steps, done, info = 0.0, 0, False, {}
    while not done:
        acting, epsilon = mode()
        if greedy and acting == "explore":
            acting, epsilon = "eval", 0.0
        d = agent.act(acting, epsilon)
        if d.new_segment:  # the master chose: the previous segment is a master transition
            if seg_steps:
                sink.add_master(seg_start, seg_choice, seg_reward, idx, False, False, seg_steps)
            seg_start, seg_choice, seg_reward, seg_steps = idx, d.sub_policy, 0.0, 0
        obs, reward, terminated, truncated, info = env.step(d.action)
        agent.observe(obs)
        nxt = sink.add_obs(to_u8(obs["depth"]), obs["state"], idx)
        sink.add_sub(d.sub_policy, idx, d.action, reward, nxt, terminated, truncated)
        idx = nxt
        seg_reward += reward
        seg_steps += 1
        ret += reward
        steps += 1
        done = terminated or truncated
        after_step(d)
    if agent.cfg.algo.hierarchical:
        sink.add_master(seg_start, seg_choice, seg_reward, idx, terminated, truncated, seg_steps)
    return Episode(ret, steps, info)
