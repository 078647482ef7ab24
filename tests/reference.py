"""The sub-policy update written as plainly as the paper states it (Eq. 1-5,
Algorithm 1 line 22), with none of the speed work of navctl.learner.updates:
the oracle that the optimised update must match parameter for parameter.

It reads the learner's modules' weights but computes every forward pass
itself (F.conv2d + ReLU, the LSTM module, Eq. 4-5 by hand) on NCHW float
tensors, crops each sample's random shift with a slice, and consumes random
numbers in the order the update documents: the target views' shifts, the
query views' shifts (one `randint` of (B, 2) each, from the generator), then
a' ~ pi(s') per target view and the actor's sample (torch's global RNG).
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F

from navctl.learner.updates import SubLearner, polyak


def shift(frames: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    b, _, h, w = frames.shape
    shifts = torch.randint(0, 2 * pad + 1, (b, 2), generator=gen)
    padded = F.pad(frames.float(), (pad, pad, pad, pad), mode="replicate")
    return torch.stack([padded[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(shifts.tolist())])


def trunk(module, frames: torch.Tensor) -> torch.Tensor:
    """Fig. 2: conv stack + global average pooling per frame (or on the
    stacked window), LSTM over the T features, Eq. 4-5 attention."""
    b, t, h, w = frames.shape
    x = frames.float() / 255.0 - 0.5
    x = x.reshape(b * t, 1, h, w) if module.recurrent else x
    for layer in module.encoder.convs:
        if isinstance(layer, torch.nn.Conv2d):
            x = F.relu(F.conv2d(x.contiguous(), layer.weight.contiguous(), layer.bias, stride=layer.stride))
    feats = x.mean(dim=(2, 3))
    if not module.recurrent:
        return feats
    out, _ = module.lstm(feats.reshape(b, t, -1))
    if not module.attention:
        return out[:, -1]
    weights = torch.softmax(F.relu((out * module.att_w).sum(-1) + module.att_b), dim=1)
    return (weights.unsqueeze(-1) * out).sum(1)


def q_values(critic, frames, state, action):
    feats = torch.cat([trunk(critic.trunk, frames), state], dim=-1)
    x = torch.cat([feats, action], dim=-1)
    return critic.q1(x), critic.q2(x), feats


def sample(actor, feats):
    mu, log_std = actor(feats)
    std = log_std.exp()
    u = mu + std * torch.randn_like(mu)
    log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
    log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1, keepdim=True)
    return torch.tanh(u), log_prob


def update(learner: SubLearner, batch, gen: torch.Generator) -> None:
    """One update of `learner` (a SubLearner used only for its modules,
    optimisers and counters), fixed temperature."""
    cfg, critic, actor = learner.cfg, learner.policy.critic, learner.policy.actor
    alpha = cfg.alpha
    views = (lambda frames, n: [shift(frames, cfg.aug_pad, gen) for _ in range(n)]) if cfg.algo.augment \
        else (lambda frames, n: [frames])
    target_views = views(batch.next_frames, cfg.aug_targets)
    query_views = views(batch.frames, cfg.aug_queries)
    with torch.no_grad():
        targets = []
        for nf in target_views:
            a_next, log_pi = sample(actor, torch.cat([trunk(critic.trunk, nf), batch.next_state], -1))
            v = torch.stack([torch.min(*q_values(c, nf, batch.next_state, a_next)[:2]) - alpha * log_pi
                             for c in learner.estimates()]).mean(0)                       # Eq. 2-3
            targets.append(batch.reward + cfg.gamma * (1 - batch.terminated) * v)
        y = torch.stack(targets).mean(0)
    loss, first_feats = 0, None
    for f in query_views:                                                                   # Eq. 1
        q1, q2, feats = q_values(critic, f, batch.state, batch.action)
        loss = loss + F.mse_loss(q1, y) + F.mse_loss(q2, y)
        first_feats = feats.detach() if first_feats is None else first_feats
    learner.critic_opt.zero_grad(set_to_none=True)
    loss.backward()
    learner.critic_opt.step()
    learner.updates += 1
    if learner.updates % cfg.actor_every == 0:  # on the first query view's features, from before the step
        a, log_pi = sample(actor, first_feats)
        x = torch.cat([first_feats, a], -1)
        actor_loss = (alpha * log_pi - torch.min(critic.q1(x), critic.q2(x))).mean()
        learner.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        learner.actor_opt.step()
        learner.critic_opt.zero_grad(set_to_none=True)
    if learner.updates % cfg.target_every == 0:
        polyak(learner.target, critic, cfg.tau)
    if cfg.effective_k > 1 and learner.updates % cfg.snapshot_every == 0:
        learner.snapshots.append(copy.deepcopy(learner.target))
