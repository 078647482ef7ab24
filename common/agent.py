"""Acting: the T-frame window, the master's choice every N steps and the
active sub-policy's action (Algorithm 1, lines 5-18). The same code acts in
the serial loop, in actor processes and in the pilot.

Frames are quantised to uint8 here, exactly as the replay stores them, so a
policy sees the same numbers when acting and when learning.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from navctl.common.config import TrainConfig
from navctl.common.networks import Master, SubPolicy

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


class Agent:
    """Master + M sub-policies acting on one env, on CPU unless told otherwise."""

    def __init__(self, cfg: TrainConfig, subs: list[SubPolicy], master: Master | None, seed: int = 0,
                 device: torch.device | str = "cpu"):
        if cfg.algo.hierarchical and master is None:
            raise ValueError("a hierarchical agent needs a master network")
        self.cfg, self.subs, self.master, self.device = cfg, subs, master, device
        self.rng = np.random.default_rng(seed)
        self.window = np.zeros((cfg.net.frames, cfg.height, cfg.width), np.uint8)
        self.state = np.zeros(3, np.float32)
        self.k = 0
        self.segment_steps = 0

    @staticmethod
    def fresh(cfg: TrainConfig, seed: int = 0, device: torch.device | str = "cpu") -> "Agent":
        """An agent with newly initialised networks (to be filled by weights)."""
        subs = [SubPolicy(cfg.net, cfg.algo).to(device).eval() for _ in range(cfg.effective_m)]
        master = Master(cfg.net, cfg.algo, cfg.n_sub_policies).to(device).eval() if cfg.algo.hierarchical else None
        return Agent(cfg, subs, master, seed=seed, device=device)

    def modules(self) -> dict[str, torch.nn.Module]:
        """The acting networks by the names checkpoints and weight messages use."""
        named: dict[str, torch.nn.Module] = {}
        for k, sub in enumerate(self.subs):
            named[f"sub{k}.critic"], named[f"sub{k}.actor"] = sub.critic, sub.actor
        if self.master is not None:
            named["master.net"] = self.master
        return named

    def weights_blob(self) -> bytes:
        """The acting networks as safetensors bytes (what the learner broadcasts)."""
        return save_tensors({f"{name}.{k}": v.detach().cpu().contiguous()
                             for name, m in self.modules().items() for k, v in m.state_dict().items()})

    def load_weights(self, blob: bytes) -> None:
        """Replace the acting networks' weights from `weights_blob` bytes; a blob
        that does not parse, lacks or adds a tensor, has a wrong shape or a
        non-finite value raises ValueError and changes nothing."""
        try:
            tensors = load_tensors(blob)
        except (SafetensorError, ValueError, RuntimeError) as e:
            raise ValueError(f"weights do not parse as safetensors: {e}") from None
        wanted = {f"{name}.{k}": v for name, m in self.modules().items() for k, v in m.state_dict().items()}
        if set(tensors) != set(wanted):
            missing, extra = sorted(set(wanted) - set(tensors)), sorted(set(tensors) - set(wanted))
            raise ValueError(f"weights do not match these networks: missing {missing[:3]}, extra {extra[:3]}")
        for key, v in tensors.items():
            if v.shape != wanted[key].shape or v.dtype != wanted[key].dtype:
                raise ValueError(f"weights: {key} is {tuple(v.shape)} {v.dtype}, expected "
                                 f"{tuple(wanted[key].shape)} {wanted[key].dtype}")
            if v.is_floating_point() and not torch.isfinite(v).all():
                raise ValueError(f"weights: {key} has non-finite values")
        with torch.no_grad():
            for key, v in tensors.items():
                wanted[key].copy_(v)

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

    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        frames = torch.as_tensor(self.window, device=self.device).unsqueeze(0)
        return frames, torch.as_tensor(self.state, device=self.device).unsqueeze(0)

    def act(self, mode: Mode, epsilon: float = 0.0) -> Decision:
        """`random`: uniform action and master choice (seed phase); `explore`:
        epsilon-greedy master, sampled action; `eval`: greedy master, mean action."""
        new_segment = False
        if self.cfg.algo.hierarchical and self.segment_steps % self.cfg.sub_steps == 0:
            new_segment = True
            if mode == "random" or (mode == "explore" and self.rng.random() < epsilon):
                self.k = int(self.rng.integers(self.cfg.n_sub_policies))
            else:
                with torch.no_grad():
                    self.k = int(self.master(*self._tensors()).argmax(dim=1))
        self.segment_steps += 1
        if mode == "random":
            return Decision(self.rng.uniform(-1, 1, 1).astype(np.float32), self.k, new_segment, None)
        action, weights = self.subs[self.k].act(*self._tensors(), deterministic=mode == "eval")
        att = None if weights is None else weights[0].cpu().numpy()
        return Decision(action[0].cpu().numpy().astype(np.float32), self.k, new_segment, att)


class AgentPolicy:
    """An Agent behind the `reset` / `act(obs)` protocol of the episode loop
    (navctl.common.baselines.run_episodes), acting deterministically."""

    def __init__(self, agent: Agent, mode: Mode = "eval"):
        self.agent, self.mode = agent, mode
        self.fresh = True
        self.last: Decision | None = None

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
