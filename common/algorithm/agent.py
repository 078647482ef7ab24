"""The torch side of acting: an `Acting` agent (window and master/sub
switching in navctl.common.algorithm.acting) whose networks are the master and the M
sub-policies, plus the safetensors blob that carries their weights."""

from __future__ import annotations

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from navctl.common.algorithm.acting import Acting, AgentPolicy, Decision, Mode, to_u8
from navctl.common.algorithm.config import TrainConfig
from navctl.common.algorithm.networks import Master, SubPolicy

# No trained navctl network holds a parameter beyond ~2 (the shipped models'
# largest is 1.5 after 100k steps): weights beyond this are not a policy.
MAX_ABS_WEIGHT = 1e3

__all__ = ["Agent", "AgentPolicy", "Decision", "EntropyProbe", "Mode", "to_u8"]


class Agent(Acting):
    """Master + M sub-policies acting on one env, on CPU unless told otherwise."""

    def __init__(self, cfg: TrainConfig, subs: list[SubPolicy], master: Master | None, seed: int = 0,
                 device: torch.device | str = "cpu"):
        if cfg.algo.hierarchical and master is None:
            raise ValueError("a hierarchical agent needs a master network")
        super().__init__(cfg.net.frames, cfg.height, cfg.width, cfg.algo.hierarchical, cfg.n_sub_policies,
                         cfg.sub_steps, seed, cfg.master_keep_margin)
        self.cfg, self.subs, self.master, self.device = cfg, subs, master, device
        self._probe_rng = torch.Generator(device=device).manual_seed(0)   # Agent.entropy's samples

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
        that does not parse, lacks or adds a tensor, has a wrong shape, a
        non-finite value or one beyond `MAX_ABS_WEIGHT` raises ValueError and
        changes nothing."""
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
            if v.is_floating_point() and v.numel() and float(v.abs().max()) > MAX_ABS_WEIGHT:
                raise ValueError(f"weights: {key} holds {float(v.abs().max()):.3g}, beyond any trained "
                                 f"network's {MAX_ABS_WEIGHT:g}")
        with torch.no_grad():
            for key, v in tensors.items():
                wanted[key].copy_(v)

    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        frames = torch.as_tensor(self.window, device=self.device).unsqueeze(0)
        return frames, torch.as_tensor(self.state, device=self.device).unsqueeze(0)

    def master_values(self) -> np.ndarray:
        with torch.no_grad():
            return self.master(*self._tensors())[0].cpu().numpy()

    def sub_action(self, k: int, deterministic: bool) -> tuple[np.ndarray, np.ndarray | None]:
        action, weights = self.subs[k].act(*self._tensors(), deterministic=deterministic)
        return action[0].cpu().numpy(), None if weights is None else weights[0].cpu().numpy()

    def entropy(self, k: int, samples: int = 64) -> float:
        """E[-log pi_k(a|s)] of sub-policy k at the current window and state, a
        mean over `samples` actions: what Eq. 3's soft value pays its critic
        (times alpha) for this step, beside the reward. Its samples come from
        a generator of its own, so measuring leaves the actions flown (sampled
        ones too) as they are."""
        frames, state = self._tensors()
        with torch.no_grad():
            feats, _ = self.subs[k].critic.features(frames, state)
            _, log_pi = self.subs[k].actor.sample(feats.expand(samples, -1), self._probe_rng)
        return -float(log_pi.mean())


class EntropyProbe(AgentPolicy):
    """An `AgentPolicy` that also records, at every step it flies, the flying
    sub-policy's entropy (`Agent.entropy`): how much a soft target values an
    episode going on."""

    def __init__(self, agent: Agent, mode: Mode = "eval"):
        super().__init__(agent, mode)
        self.entropies: list[float] = []

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action = super().act(obs)
        self.entropies.append(self.agent.entropy(self.agent.k))
        return action
