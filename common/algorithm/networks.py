"""HTARADrQ's networks (paper Fig. 2, Eq. 4-6), shared by learner, actors and pilot.

Shapes: a window is uint8 frames (B, T, H, W) plus the state (B, STATE_SIZE).

Sharing (DrQ's choice, kept): the critic owns the trunk (conv encoder, LSTM,
attention). The actor reads the trunk's output detached, so the actor loss
never moves the encoder; only the critic's TD loss shapes the features. This
saves one encoder pass per update and is what DrQ found to work on pixels.
The target critic and its K snapshots are full copies, trunk included.

The master (DQN over M sub-policies, network xi) has a trunk of its own.

Initialisation: the paper draws both levels' weights from a uniform
distribution; PyTorch's default (Kaiming-uniform) init of Linear and Conv2d
layers is such a draw, so it is kept.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from navctl.common.algorithm.config import NetConfig, Switches
from navctl.common.sim.observation import STATE_SIZE

# oneDNN's fused convolution + pointwise op (what torch.compile emits on CPU),
# present in CPU builds of torch with oneDNN; without it the ReLU runs apart.
FUSED_CONV_RELU = getattr(getattr(torch.ops, "mkldnn", None), "_convolution_pointwise", None) \
    if torch.backends.mkldnn.is_available() else None
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0  # as DrQ


def encoder_input(frames: torch.Tensor, recurrent: bool) -> torch.Tensor:
    """uint8 windows (B, T, H, W) -> the encoder's float input in [-0.5, 0.5],
    channels-last: one 1-channel image per frame (B*T, 1, H, W) when
    recurrent, else the T frames stacked as channels (B, T, H, W).

    A separate step so that a batch is converted once and read by every
    critic that encodes it (the online critic and K estimates of the
    averaged target all see the same view)."""
    b, t, h, w = frames.shape
    x = frames.to(torch.float32, copy=True).div_(255.0).sub_(0.5)
    if recurrent:
        return x.reshape(b * t, h, w, 1).permute(0, 3, 1, 2)  # channels-last: strides (HW, 1, W, 1)
    return x.contiguous(memory_format=torch.channels_last)


class Encoder(nn.Module):
    """DrQ's conv stack (3x3 convs, ReLU) with global average pooling in place
    of the final Linear: one feature per channel, no parameters to overfit.

    Weights and input are channels-last (NHWC): oneDNN's CPU convolutions run
    these small one-channel frames faster so (docs/performance.md, "Learner speed").
    Checkpoints and weight messages store tensors contiguous, so the layout
    never leaves the process. Where no gradient is wanted (target values,
    acting) on the CPU in float32, each ReLU is fused into its convolution
    (oneDNN's conv+ReLU kernel: the same numbers, one pass over the
    activations less).

    With dtype "bfloat16" the convs (most of an update's time) run under
    autocast: weights stay float32, the pooled features come out float32, so
    the LSTM, attention and Q-heads keep full precision. It pays only where
    the hardware has bfloat16 units (AMX on recent Xeons, any recent GPU)."""

    def __init__(self, in_channels: int, filters: int, strides: tuple[int, ...], dtype: str = "float32"):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for s in strides:
            layers += [nn.Conv2d(c, filters, 3, stride=s), nn.ReLU(inplace=True)]
            c = filters
        self.convs = nn.Sequential(*layers).to(memory_format=torch.channels_last)
        self.out_dim = filters
        self.bfloat16 = dtype == "bfloat16"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: `encoder_input`'s layout (any other is converted) -> (N, filters)."""
        x = x.contiguous(memory_format=torch.channels_last)
        if FUSED_CONV_RELU and not torch.is_grad_enabled() and not self.bfloat16 and x.device.type == "cpu" \
                and not torch.jit.is_tracing():  # an ONNX export traces the plain ops, which it knows
            for conv in self.convs[::2]:
                x = FUSED_CONV_RELU(x, conv.weight, conv.bias, conv.padding, conv.stride, conv.dilation,
                                    conv.groups, "relu", [None], "")
            return x.mean(dim=(2, 3))
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.bfloat16):
            y = self.convs(x)
        return y.float().mean(dim=(2, 3))


class Trunk(nn.Module):
    """Window -> context vector U and attention weights W (or None).

    - not recurrent: the T frames are stacked as channels (SAC / DrQ);
    - recurrent: each frame is encoded alone, an LSTM runs over the T
      features, and U is its last output;
    - attention (Eq. 4-5): W_i = softmax_i(ReLU(w_i . h_i + b_i)) with one
      (w_i, b_i) per window position, U = sum_i W_i h_i.
    """

    def __init__(self, net: NetConfig, sw: Switches):
        super().__init__()
        self.recurrent, self.attention = sw.recurrent, sw.attention
        self.frames = net.frames
        self.encoder = Encoder(1 if sw.recurrent else net.frames, net.filters, net.strides, net.encoder_dtype)
        if sw.recurrent:
            self.lstm = nn.LSTM(net.filters, net.lstm_hidden, batch_first=True)
            self.out_dim = net.lstm_hidden
        else:
            self.out_dim = net.filters
        if sw.attention:
            self.att_w = nn.Parameter(torch.empty(net.frames, net.lstm_hidden).uniform_(
                -1 / math.sqrt(net.lstm_hidden), 1 / math.sqrt(net.lstm_hidden)))
            self.att_b = nn.Parameter(torch.zeros(net.frames))

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """uint8 windows (B, T, H, W) -> (U, W)."""
        return self.encode(encoder_input(frames, self.recurrent))

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The same from `encoder_input(frames, self.recurrent)`."""
        if not self.recurrent:
            return self.encoder(x), None
        feats = self.encoder(x).reshape(-1, self.frames, self.encoder.out_dim)
        out, _ = self.lstm(feats)  # (B, T, hidden): h_i for every window position
        if not self.attention:
            return out[:, -1], None
        scores = F.relu((out * self.att_w).sum(-1) + self.att_b)  # (B, T)
        weights = torch.softmax(scores, dim=1)
        return (weights.unsqueeze(-1) * out).sum(1), weights


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Three fully connected layers. ReLUs here and in the Encoder work in
    place (no layer's backward needs its output before the ReLU): the same
    numbers, one allocation less per layer (docs/performance.md, "Learner speed")."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden),
                         nn.ReLU(inplace=True), nn.Linear(hidden, out_dim))


class Critic(nn.Module):
    """Twin soft Q-functions (theta) on a shared trunk."""

    def __init__(self, net: NetConfig, sw: Switches):
        super().__init__()
        self.trunk = Trunk(net, sw)
        d = self.trunk.out_dim + STATE_SIZE + 1
        self.q1, self.q2 = mlp(d, net.hidden, 1), mlp(d, net.hidden, 1)

    def features(self, frames: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """uint8 windows and states -> trunk features [U, state] and attention."""
        return self.encode(encoder_input(frames, self.trunk.recurrent), state)

    def encode(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The same from a converted view (`encoder_input`), which several critics may share."""
        context, weights = self.trunk.encode(x)
        return torch.cat([context, state], dim=-1), weights

    def q(self, feats: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([feats, action], dim=-1)
        return self.q1(x), self.q2(x)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy (phi) on trunk features."""

    def __init__(self, feat_dim: int, hidden: int):
        super().__init__()
        self.net = mlp(feat_dim, hidden, 2)

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(feats).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mu, log_std

    def sample(self, feats: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in [-1, 1] and its log-probability (the
        noise from `generator`, torch's global one when None)."""
        mu, log_std = self(feats)
        std = log_std.exp()
        u = mu + std * torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        a = torch.tanh(u)
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1, keepdim=True)
        return a, log_prob

    def mean_action(self, feats: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(feats)[0])


class SubPolicy(nn.Module):
    """One sub-policy (varphi): critic theta, its target, and actor phi."""

    def __init__(self, net: NetConfig, sw: Switches):
        super().__init__()
        self.critic = Critic(net, sw)
        self.actor = Actor(self.critic.trunk.out_dim + STATE_SIZE, net.hidden)

    @torch.no_grad()
    def act(self, frames: torch.Tensor, state: torch.Tensor,
            deterministic: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        feats, weights = self.critic.features(frames, state)
        a = self.actor.mean_action(feats) if deterministic else self.actor.sample(feats)[0]
        return a, weights


class Master(nn.Module):
    """DQN master (xi): Q-values over the M sub-policies (Eq. 6)."""

    def __init__(self, net: NetConfig, sw: Switches, n_sub: int):
        super().__init__()
        self.trunk = Trunk(net, sw)
        self.head = mlp(self.trunk.out_dim + STATE_SIZE, net.master_hidden, n_sub)

    def forward(self, frames: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        context, _ = self.trunk(frames)
        return self.head(torch.cat([context, state], dim=-1))

