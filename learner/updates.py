"""HTARADrQ's update rules: one sub-policy (SAC/DrQ with the averaged target,
Eq. 1-3 and Algorithm 1 line 22) and the DQN master (Eq. 10).

Averaged estimate (Eq. 2), as Averaged-DQN does it: the K estimates are the
current Polyak target and the K-1 most recent snapshots of it, kept in a ring
whose oldest entry is replaced by a copy of the target every C updates. So
K = 1 is exactly DrQ's target. With `shared_target_trunk` (the fast
variant) the estimates are the K snapshots' Q heads on the Polyak target's
trunk features. For each estimate k,
V_k(s') = min(Q1, Q2)_k(s', a') - alpha * log pi(a'|s') with one a' ~ pi(s')
shared by all k (without the alpha term where `backup_entropy` is off), and
Q_target = r + gamma * (1 - terminated) * mean_k V_k(s').
A time-limit truncation is not terminal: it bootstraps like any other step.

Every gradient step goes through `checked_step`: a loss or gradient norm that
is not finite or beyond `MAX_LOSS` / `MAX_GRAD_NORM` (honest rewards keep
Q-values within 1 / (1 - gamma)) raises `BadUpdate` before the optimiser
touches a parameter, so one poisoned batch costs one skipped update, never
NaN weights.
"""

from __future__ import annotations

import copy
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F

from navctl.common.algorithm.config import TrainConfig
from navctl.common.algorithm.networks import Master, SubPolicy, encoder_input
from navctl.learner.augment import random_shift
from navctl.learner.replay import Batch

MAX_LOSS = 1e8
MAX_GRAD_NORM = 1e8


class BadUpdate(Exception):
    """An update skipped because its loss or gradient was non-finite or exploding."""


def checked_step(opt: torch.optim.Optimizer, loss: torch.Tensor, what: str) -> float:
    """loss.backward() and opt.step(), unless the loss or the gradients' norm
    is not finite or too large: then the gradients are dropped, BadUpdate
    raised, and the parameters are as they were. Returns the loss."""
    value = loss.detach().item()
    if not abs(value) <= MAX_LOSS:  # also catches NaN
        raise BadUpdate(f"{what} loss {value:.3g}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grads = [p.grad for group in opt.param_groups for p in group["params"] if p.grad is not None]
    norm = float(torch.nn.utils.get_total_norm(grads)) if grads else 0.0
    if not norm <= MAX_GRAD_NORM:
        opt.zero_grad(set_to_none=True)
        raise BadUpdate(f"{what} gradient norm {norm:.3g}")
    opt.step()
    return value


def polyak(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)


class SubLearner:
    """One sub-policy's networks, target ring, optimisers and update."""

    def __init__(self, cfg: TrainConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = device
        self.policy = SubPolicy(cfg.net, cfg.algo).to(device)
        self.target = copy.deepcopy(self.policy.critic).requires_grad_(False)
        self.snapshots: deque = deque((copy.deepcopy(self.target) for _ in range(cfg.effective_k - 1)),
                                      maxlen=max(1, cfg.effective_k - 1))
        self.critic_opt = torch.optim.Adam(self.policy.critic.parameters(), lr=cfg.lr_sub)
        self.actor_opt = torch.optim.Adam(self.policy.actor.parameters(), lr=cfg.lr_sub)
        self.log_alpha = torch.tensor(np.log(cfg.alpha), device=device, requires_grad=cfg.auto_alpha)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr_sub) if cfg.auto_alpha else None
        self.target_entropy = -1.0  # -|A|
        self.updates = 0

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp().detach()

    def estimates(self) -> list[torch.nn.Module]:
        """The K critics averaged in Eq. 2: the Polyak target, then snapshots."""
        return [self.target] + (list(self.snapshots) if self.cfg.effective_k > 1 else [])

    def _views(self, frames: torch.Tensor, n: int, gen: torch.Generator | None) -> list[torch.Tensor]:
        """n augmented views of a batch of windows (DrQ), or the batch itself,
        each converted once to the encoder's input (`encoder_input`)."""
        shifted = [random_shift(frames, self.cfg.aug_pad, gen) for _ in range(n)] if self.cfg.algo.augment \
            else [frames]
        return [encoder_input(f, self.cfg.algo.recurrent) for f in shifted]

    @torch.no_grad()
    def target_value(self, next_frames: torch.Tensor, next_state: torch.Tensor,
                     reward: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
        """Q_target of Eq. 2 for one view of s' (uint8 windows)."""
        return self._target_value(encoder_input(next_frames, self.cfg.algo.recurrent), next_state, reward,
                                  terminated)

    def _target_value(self, view: torch.Tensor, next_state: torch.Tensor, reward: torch.Tensor,
                      terminated: torch.Tensor) -> torch.Tensor:
        """The same from a converted view, which the online critic and every
        estimate read."""
        feats, _ = self.policy.critic.encode(view, next_state)
        a_next, log_pi = self.policy.actor.sample(feats)
        shared = self.target.encode(view, next_state)[0] if self.cfg.shared_target_trunk else None
        values = []
        for critic in self.estimates():
            tf = shared if shared is not None else critic.encode(view, next_state)[0]
            q1, q2 = critic.q(tf, a_next)
            soft = self.alpha * log_pi if self.cfg.backup_entropy else 0.0
            values.append(torch.min(q1, q2) - soft)  # Eq. 3
        v = torch.stack(values).mean(0)
        return reward + self.cfg.gamma * (1.0 - terminated) * v

    def update(self, batch: Batch, gen: torch.Generator | None = None) -> dict[str, float]:
        """Random numbers in this order: the target views' shifts, the query
        views' shifts (from `gen`), then a' ~ pi(s') per target view and the
        actor's sample (torch's global generator)."""
        cfg = self.cfg
        target_views = self._views(batch.next_frames, cfg.aug_targets, gen)
        query_views = self._views(batch.frames, cfg.aug_queries, gen)
        with torch.no_grad():
            q_target = torch.stack([self._target_value(v, batch.next_state, batch.reward, batch.terminated)
                                    for v in target_views]).mean(0)

        critic_loss = torch.zeros((), device=self.device)
        query_feats = []
        for view in query_views:  # Eq. 1 per query view
            feats, _ = self.policy.critic.encode(view, batch.state)
            q1, q2 = self.policy.critic.q(feats, batch.action)
            critic_loss = critic_loss + F.mse_loss(q1, q_target) + F.mse_loss(q2, q_target)
            query_feats.append(feats)
        out = {"critic_loss": checked_step(self.critic_opt, critic_loss, "critic"), "q": q1.mean().item()}
        self.updates += 1

        if self.updates % cfg.actor_every == 0:
            out.update(self._update_actor(query_feats[0].detach()))
        if self.updates % cfg.target_every == 0:
            polyak(self.target, self.policy.critic, cfg.tau)
        if cfg.effective_k > 1 and self.updates % cfg.snapshot_every == 0:
            self.snapshots.append(copy.deepcopy(self.target))  # the oldest falls out of the ring
        return out

    def _update_actor(self, feats: torch.Tensor) -> dict[str, float]:
        """J_pi(phi) = E[alpha log pi(a|s) - min Q(s, a)] on the first query
        view's trunk features, detached (as DrQ-v2 reuses them)."""
        a, log_pi = self.policy.actor.sample(feats)
        q1, q2 = self.policy.critic.q(feats, a)
        actor_loss = (self.alpha * log_pi - torch.min(q1, q2)).mean()
        try:
            out = {"actor_loss": checked_step(self.actor_opt, actor_loss, "actor"),
                   "entropy": -log_pi.mean().item()}
        finally:
            self.critic_opt.zero_grad(set_to_none=True)  # the actor loss's grads on Q heads are dropped
        if self.alpha_opt is not None:
            alpha_loss = -(self.log_alpha * (log_pi.detach() + self.target_entropy)).mean()
            checked_step(self.alpha_opt, alpha_loss, "temperature")
        out["alpha"] = float(self.alpha)
        return out

    def modules(self) -> dict[str, torch.nn.Module]:
        named = {"critic": self.policy.critic, "actor": self.policy.actor, "target": self.target}
        named.update({f"snapshot{i}": s for i, s in enumerate(self.snapshots)} if self.cfg.effective_k > 1 else {})
        return named

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts = {"critic_opt": self.critic_opt, "actor_opt": self.actor_opt}
        if self.alpha_opt is not None:
            opts["alpha_opt"] = self.alpha_opt
        return opts


class MasterLearner:
    """The DQN master: Eq. 10 with a hard-copied target network xi-bar."""

    def __init__(self, cfg: TrainConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.net = Master(cfg.net, cfg.algo, cfg.n_sub_policies).to(device)
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr_master)
        self.updates = 0

    def td_target(self, batch: Batch, next_frames: torch.Tensor) -> torch.Tensor:
        """r_m + discount * (1 - terminated) * max_k Q_xi-bar(s', k), discount
        gamma (as the paper writes Eq. 10) or gamma**N (the segment's length)."""
        with torch.no_grad():
            q_next = self.target(next_frames, batch.next_state).max(dim=1, keepdim=True).values
        discount = self.cfg.gamma ** batch.steps if self.cfg.master_gamma_n else self.cfg.gamma
        return batch.reward + discount * (1.0 - batch.terminated) * q_next

    def update(self, batch: Batch, gen: torch.Generator | None = None) -> dict[str, float]:
        frames, next_frames = batch.frames, batch.next_frames
        if self.cfg.algo.augment:
            frames = random_shift(frames, self.cfg.aug_pad, gen)
            next_frames = random_shift(next_frames, self.cfg.aug_pad, gen)
        y = self.td_target(batch, next_frames)
        q = self.net(frames, batch.state).gather(1, batch.action.view(-1, 1))
        loss = checked_step(self.opt, 0.5 * F.mse_loss(q, y), "master")
        self.updates += 1
        if self.updates % self.cfg.master_target_every == 0:
            self.target.load_state_dict(self.net.state_dict())
        return {"master_loss": loss, "master_q": q.mean().item()}

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"net": self.net, "target": self.target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}
