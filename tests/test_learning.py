"""HTARADrQ's rules against hand computations (tiny networks, real torch)."""

from __future__ import annotations

import json
import math
import re
import threading
import time

import numpy as np
import pytest
import torch

from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.acting import Acting
from navctl.common.algorithm.agent import Agent, to_u8
from navctl.common.algorithm.config import ALGOS, TABLE_III, Switches, TrainConfig, preset, switches_from
from navctl.common.algorithm.networks import Encoder, SubPolicy, Trunk
from navctl.learner.augment import random_shift
from navctl.learner.core import HTARADrQ
from navctl.learner.replay import Batch, Replay
from navctl.learner.updates import MasterLearner, SubLearner

TINY_NET = {"filters": 8, "strides": (2, 1, 1, 1), "lstm_hidden": 16, "hidden": 32, "master_hidden": 32}


def tiny(algo="htaradrq", **kw):
    return preset("cpu", algo, **{"height": 16, "width": 24, "batch_size": 8, "net": TINY_NET, **kw})


def batch_of(cfg, b=8, seed=0, terminated=None) -> Batch:
    g = torch.Generator().manual_seed(seed)
    t, h, w = cfg.net.frames, cfg.height, cfg.width

    def frames():
        return torch.randint(0, 256, (b, t, h, w), dtype=torch.uint8, generator=g)

    term = torch.zeros(b, 1) if terminated is None else terminated
    return Batch(frames=frames(), state=torch.rand(b, 3, generator=g), action=torch.rand(b, 1, generator=g) * 2 - 1,
                 reward=torch.randn(b, 1, generator=g), next_frames=frames(), next_state=torch.rand(b, 3, generator=g),
                 terminated=term, truncated=torch.zeros(b, 1), steps=torch.full((b, 1), 5.0))


def test_every_named_algorithm_and_table_iii_row_is_expressible():
    assert switches_from("sac") == Switches()
    assert switches_from("augment+averaged+recurrent") == ALGOS["adrq"]
    for name, sw in TABLE_III.items():
        spec = "+".join(f for f in ("augment", "hierarchical", "recurrent", "attention", "averaged")
                        if getattr(sw, f))
        assert switches_from(spec) == sw, name
    with pytest.raises(ValueError, match="needs recurrent"):
        switches_from("attention")
    with pytest.raises(ValueError, match="unknown algorithm"):
        switches_from("ppo")
    with pytest.raises(ValueError, match="too small for conv strides"):
        preset("cpu", "drq", height=8, width=8)
    with pytest.raises(ValueError, match="unknown preset"):
        preset("gpu")


@pytest.mark.parametrize("overrides, says", [
    ({"batch_size": "abc"}, "batch_size must be an integer >= 1, got 'abc'"),
    ({"total_steps": -5}, "total_steps must be an integer >= 1, got -5"),
    ({"net": {"filters": 0}}, "net.filters must be an integer >= 1, got 0"),
    ({"net": {"strides": (2, 0)}}, "net.strides must be a list of positive integers"),
    ({"gamma": float("nan")}, "gamma must be a finite number > 0"),
    ({"gamma": 1.5}, "gamma and tau must be <= 1"),
    ({"eps_end": 0.5, "eps_start": 0.1}, "eps_end <= eps_start"),
    ({"auto_alpha": 1}, "auto_alpha must be true or false, got 1"),
    ({"foo": 1, "net": {"bar": 2}}, "unknown config keys: foo, net.bar"),
])
def test_a_config_value_of_the_wrong_type_or_range_is_refused_by_name(overrides, says):
    """What `--set` and config files can carry: refused before a run starts,
    naming the field, instead of failing later inside torch."""
    with pytest.raises(ValueError, match=re.escape(says)):
        preset("cpu", "drq", **overrides)
    assert preset("cpu", "drq", seed_steps=0, aug_pad=0).seed_steps == 0   # the fields that may be 0


def test_gap_gives_one_feature_per_channel():
    enc = Encoder(1, 8, (2, 1, 1, 1))
    x = torch.rand(5, 1, 16, 24)
    out = enc(x)
    assert out.shape == (5, 8)
    torch.testing.assert_close(out, enc.convs(x).mean(dim=(2, 3)))


def test_bfloat16_encoder_keeps_float32_weights_features_and_grads():
    torch.manual_seed(0)
    full = Encoder(1, 8, (2, 1, 1, 1))
    half = Encoder(1, 8, (2, 1, 1, 1), dtype="bfloat16")
    half.load_state_dict(full.state_dict())
    x = torch.rand(5, 1, 16, 24)
    out = half(x)
    assert out.dtype == torch.float32 and half.convs[0].weight.dtype == torch.float32
    assert not torch.equal(out, full(x))  # the convs did run in bfloat16
    torch.testing.assert_close(out, full(x), rtol=0.05, atol=2e-3)  # to bfloat16's ~3 significant digits
    out.sum().backward()
    assert half.convs[0].weight.grad.dtype == torch.float32
    # a whole update runs, and the config refuses what autocast has no use for
    algo = HTARADrQ(tiny(net={**TINY_NET, "encoder_dtype": "bfloat16"}), seed=0)
    losses = algo.subs[0].update(batch_of(algo.cfg))
    assert math.isfinite(losses["critic_loss"])
    with pytest.raises(ValueError, match="encoder_dtype must be one of float32, bfloat16"):
        tiny(net={**TINY_NET, "encoder_dtype": "float16"})


def test_attention_weights_are_a_softmax_and_weigh_lstm_outputs():
    cfg = tiny("taradrq")
    trunk = Trunk(cfg.net, cfg.algo)
    frames = torch.randint(0, 256, (6, 4, 16, 24), dtype=torch.uint8)
    context, weights = trunk(frames)
    assert weights.shape == (6, 4) and torch.all(weights > 0)
    torch.testing.assert_close(weights.sum(1), torch.ones(6))
    # by hand: Eq. 4-5 on the LSTM outputs
    x = frames.float() / 255 - 0.5
    h, _ = trunk.lstm(trunk.encoder(x.reshape(24, 1, 16, 24)).reshape(6, 4, -1))
    scores = torch.relu((h * trunk.att_w).sum(-1) + trunk.att_b)
    w = torch.exp(scores) / torch.exp(scores).sum(1, keepdim=True)
    torch.testing.assert_close(weights, w)
    torch.testing.assert_close(context, (w.unsqueeze(-1) * h).sum(1))


def test_shift_stays_within_the_pad_and_is_shared_by_the_window():
    base = torch.arange(16 * 24, dtype=torch.float32).reshape(16, 24)
    frames = torch.stack([base + 1000 * t for t in range(4)]).unsqueeze(0).repeat(3, 1, 1, 1)
    shifts = torch.tensor([[0, 0], [8, 8], [3, 5]])
    out = random_shift(frames, 4, shifts=shifts)
    padded = torch.nn.functional.pad(frames, (4, 4, 4, 4), mode="replicate")
    for i, (dy, dx) in enumerate(shifts.tolist()):
        torch.testing.assert_close(out[i], padded[i, :, dy:dy + 16, dx:dx + 24])
        for t in range(4):  # every frame of a window moved by the same shift
            torch.testing.assert_close(out[i, t] - out[i, 0], torch.full((16, 24), 1000.0 * t))
    drawn = random_shift(frames, 4, torch.Generator().manual_seed(1))
    assert drawn.shape == frames.shape
    diffs = {round(float((drawn[i, 0] - base).flatten()[200])) for i in range(3)}
    assert all(abs(d) <= 4 * 24 + 4 for d in diffs)  # at most pad rows and pad columns away


@pytest.mark.parametrize("k, backup", [(1, True), (3, True), (3, False)])
def test_averaged_target_is_the_mean_over_k_estimates(k, backup):
    """Eq. 2's mean of K soft values (Eq. 3), or of the bare min Q where
    `backup_entropy` is off: the critic then values the rewards alone."""
    cfg = tiny("adrq", averaged_k=k, backup_entropy=backup, alpha=0.5)
    learner = SubLearner(cfg)
    for i, net in enumerate(learner.estimates()):  # make the K estimates differ
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.05 * (i + 1))
    assert len(learner.estimates()) == k
    b = batch_of(cfg, terminated=torch.tensor([[0.0]] * 6 + [[1.0]] * 2))
    torch.manual_seed(7)
    got = learner.target_value(b.next_frames, b.next_state, b.reward, b.terminated)
    torch.manual_seed(7)  # the same a' ~ pi(s') by hand
    feats, _ = learner.policy.critic.features(b.next_frames, b.next_state)
    a_next, log_pi = learner.policy.actor.sample(feats)
    values = []
    for critic in learner.estimates():
        f, _ = critic.features(b.next_frames, b.next_state)
        q1, q2 = critic.q(f, a_next)
        values.append(torch.min(q1, q2) - (cfg.alpha * log_pi if backup else 0.0))
    want = b.reward + cfg.gamma * (1 - b.terminated) * sum(values) / k
    torch.testing.assert_close(got, want.detach())
    torch.testing.assert_close(got[6:], b.reward[6:])  # terminal: no bootstrap


def test_snapshot_ring_refreshes_every_c_updates():
    cfg = tiny("adrq", averaged_k=3, snapshot_every=2, target_every=1)
    learner = SubLearner(cfg)
    first = learner.snapshots[0]
    learner.update(batch_of(cfg, seed=1))
    assert learner.snapshots[0] is first
    learner.update(batch_of(cfg, seed=2))
    assert len(learner.snapshots) == 2 and learner.snapshots[0] is not first
    newest = learner.snapshots[-1]
    for a, b in zip(newest.parameters(), learner.target.parameters()):
        torch.testing.assert_close(a, b)  # a copy of the Polyak target at that moment


@pytest.mark.parametrize("gamma_n", [False, True])
def test_master_target_uses_gamma_or_gamma_to_the_n(gamma_n):
    cfg = tiny("htaradrq", master_gamma_n=gamma_n)
    m = MasterLearner(cfg)
    b = batch_of(cfg, terminated=torch.tensor([[0.0]] * 7 + [[1.0]]))
    with torch.no_grad():
        q_next = m.target(b.next_frames, b.next_state).max(1, keepdim=True).values
    discount = cfg.gamma ** 5 if gamma_n else cfg.gamma
    want = b.reward + discount * (1 - b.terminated) * q_next
    torch.testing.assert_close(m.td_target(b, b.next_frames), want)


def test_replay_windows_stay_in_their_episode_and_keep_flags_apart():
    cfg = tiny("drq", sub_capacity=100)
    r = Replay(cfg)
    rng = np.random.default_rng(0)
    prev = None
    episode_of = {}
    for ep in range(20):
        prev = None
        length = int(rng.integers(2, 9))
        for t in range(length + 1):
            frame = np.full((16, 24), ep * 10 + t, np.uint8)
            idx = r.add_obs(frame, np.array([ep, t, 0], np.float32), prev)
            episode_of[idx] = ep
            if prev is not None:
                last = t == length
                r.add_sub(0, prev, np.array([0.1]), 0.5, idx, terminated=last and ep % 2 == 0,
                          truncated=last and ep % 2 == 1)
            prev = idx
    b = r.sample(r.sub[0], 64, rng)
    for i in range(64):
        eps = {int(v) // 10 for v in b.frames[i, :, 0, 0]}
        assert len(eps) == 1  # one episode per window
        assert int(b.frames[i, -1, 0, 0]) // 10 == int(b.state[i, 0])
        assert not (b.terminated[i] and b.truncated[i])
    ring = r.sub[0]
    n = len(ring)
    assert ring.terminated[:n].any() and ring.truncated[:n].any()
    for j in range(n):  # flags as inserted: even episodes end by crash/arrival, odd by time limit
        if ring.terminated[j]:
            assert episode_of[int(ring.obs[j])] % 2 == 0
        if ring.truncated[j]:
            assert episode_of[int(ring.obs[j])] % 2 == 1


def test_seed_phase_actions_ignore_the_networks():
    cfg = tiny("htaradrq")
    a, b = HTARADrQ(cfg, seed=1), HTARADrQ(cfg, seed=2)  # different weights
    obs = {"depth": np.random.default_rng(0).random((1, 16, 24), np.float32), "state": np.zeros(3, np.float32)}
    agents = [x.make_agent(seed=5) for x in (a, b)]
    for ag in agents:
        ag.reset(obs)
    random_actions = [[ag.act("random").action[0] for _ in range(20)] for ag in agents]
    assert random_actions[0] == random_actions[1]
    assert len(set(random_actions[0])) == 20 and all(-1 <= x <= 1 for x in random_actions[0])
    for ag in agents:
        ag.reset(obs)
    explored = [ag.act("eval").action[0] for ag in agents]
    assert explored[0] != explored[1]


def test_master_chooses_every_n_steps():
    cfg = tiny("htaradrq", sub_steps=3)
    agent = HTARADrQ(cfg).make_agent(0)
    obs = {"depth": np.zeros((1, 16, 24), np.float32), "state": np.zeros(3, np.float32)}
    agent.reset(obs)
    marks = [agent.act("random").new_segment for _ in range(9)]
    assert marks == [True, False, False] * 3
    flat = Agent(tiny("drq"), [SubPolicy(tiny("drq").net, ALGOS["drq"])], None)
    flat.reset(obs)
    assert not any(flat.act("eval").new_segment for _ in range(4))


class _ScriptedMaster(Acting):
    """An acting core whose master reads its Q-values from a script."""

    def __init__(self, values: list[list[float]], margin: float):
        super().__init__(1, 4, 4, hierarchical=True, n_sub=3, sub_steps=1, keep_margin=margin)
        self.values = iter(values)

    def master_values(self) -> np.ndarray:
        return np.array(next(self.values))

    def sub_action(self, k: int, deterministic: bool):
        return np.zeros(1, np.float32), None


@pytest.mark.parametrize("margin,picks", [(0.0, [0, 1, 0, 2, 1]), (0.5, [0, 0, 0, 2, 1])])
def test_a_keep_margin_hands_over_only_when_another_sub_policy_is_clearly_better(margin, picks):
    """Algorithm 1's greedy master takes the argmax at every decision; with a
    keep margin it keeps the flying sub-policy while its Q is within the
    margin of the best, and an episode's first decision is the argmax."""
    q = [[1.0, 0.0, 0.0], [1.0, 1.3, 0.0], [1.2, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 2.0, 1.9]]
    agent = _ScriptedMaster(q, margin)
    obs = {"depth": np.zeros((1, 4, 4), np.float32), "state": np.zeros(3, np.float32)}
    agent.reset(obs)
    got = [agent.act("eval").sub_policy for _ in range(4)]
    agent.reset(obs)   # a new episode: no flying sub-policy to keep
    assert got + [agent.act("eval").sub_policy] == picks


def test_to_u8_quantises_like_the_replay():
    d = np.array([[[0.0, 0.5, 1.0, 1.2]]], np.float32)
    assert to_u8(d).tolist() == [[0, 128, 255, 255]]


def test_a_narrow_policys_entropy_is_its_gaussians():
    """Agent.entropy of a policy with mean 0 and std 0.01 everywhere: tanh is
    the identity there, so the entropy is the Gaussian's 0.5 log(2 pi e s^2)."""
    from navctl.common.algorithm.networks import LOG_STD_MAX, LOG_STD_MIN

    cfg = tiny("htaradrq")
    agent = Agent.fresh(cfg)
    std = 0.01
    raw = math.atanh(2 * (math.log(std) - LOG_STD_MIN) / (LOG_STD_MAX - LOG_STD_MIN) - 1)
    last = agent.subs[1].actor.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, raw]))
    agent.reset({"depth": np.random.default_rng(0).random((cfg.height, cfg.width)), "state": np.zeros(3)})
    torch.manual_seed(0)
    assert agent.entropy(1, samples=4096) == pytest.approx(0.5 * math.log(2 * math.pi * math.e * std ** 2), abs=0.02)


def test_weights_blob_round_trip_and_refusals():
    cfg = tiny("htaradrq")
    src, dst = Agent.fresh(cfg, seed=1), Agent.fresh(cfg, seed=2)
    torch.manual_seed(3)
    src2 = Agent.fresh(cfg)
    blob = src2.weights_blob()
    dst.load_weights(blob)
    for (name, a), b in zip(src2.modules().items(), dst.modules().values()):
        for pa, pb in zip(a.state_dict().values(), b.state_dict().values()):
            torch.testing.assert_close(pa, pb)
    before = dst.weights_blob()
    with pytest.raises(ValueError, match="do not parse"):
        dst.load_weights(b"\\x00" * 30)
    with pytest.raises(ValueError, match="do not match"):
        dst.load_weights(Agent.fresh(tiny("drq")).weights_blob())
    with pytest.raises(ValueError, match="expected"):
        dst.load_weights(Agent.fresh(tiny("htaradrq", net={**TINY_NET, "hidden": 16})).weights_blob())
    from safetensors.torch import load, save

    t = load(blob)
    t[next(iter(t))] = t[next(iter(t))].clone().fill_(float("nan"))
    with pytest.raises(ValueError, match="non-finite"):
        dst.load_weights(save(t))
    assert dst.weights_blob() == before  # refused weights changed nothing
    assert src.weights_blob() != blob


def test_older_configs_update_every_becomes_the_replay_ratio():
    d = tiny("drq").to_dict()
    del d["replay_ratio"]
    assert TrainConfig.from_dict({**d, "update_every": 4}).replay_ratio == 0.25
    assert TrainConfig.from_dict({**d, "update_every": 1}).replay_ratio == 1.0
    with pytest.raises(ValueError, match="replay_ratio must be a finite number > 0"):
        TrainConfig.from_dict({**d, "update_every": 0})


@pytest.mark.parametrize("cfg", [
    preset("cpu", "htaradrq", "fast", shared_sub_replay=True, replay_ratio=0.75, master_ratio=1.0),
    preset("paper", "drq"),
    preset("cpu", "augment+hierarchical", net={"strides": [2, 1, 1, 1]}, aug_targets=1, total_steps=500),
    preset("paper", "sac", height=36, width=64)])
def test_train_arguments_rebuild_the_config(cfg):
    """What a shipped model's record says it was trained with gives that
    config back, through `--set`'s own parsing."""
    from navctl.common.algorithm.config import parse_sets, train_arguments

    args = train_arguments(cfg)
    opts = dict(zip(args[0::2], args[1::2]))
    sets = [v for k, v in zip(args[0::2], args[1::2]) if k == "--set"]
    rebuilt = preset(opts["--preset"], cfg.algo.name, opts.get("--variant", "paper"),
                     total_steps=cfg.total_steps, **parse_sets(sets))
    assert rebuilt == cfg
    assert len(args) <= 2 + 2 * 4, args   # the nearest preset, not every field


def test_the_fast_variants_estimates_are_k_head_pairs_on_the_target_trunk():
    cfg = tiny("adrq", averaged_k=3, shared_target_trunk=True)
    assert preset("cpu", "htaradrq", "fast").shared_target_trunk and preset("cpu", "htaradrq", "fast").aug_queries == 1
    learner = SubLearner(cfg)
    for i, net in enumerate(learner.estimates()):  # make the K estimates differ
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.05 * (i + 1))
    b = batch_of(cfg)
    torch.manual_seed(7)
    got = learner.target_value(b.next_frames, b.next_state, b.reward, b.terminated)
    torch.manual_seed(7)
    a_next, log_pi = learner.policy.actor.sample(learner.policy.critic.features(b.next_frames, b.next_state)[0])
    shared, _ = learner.target.features(b.next_frames, b.next_state)   # one trunk: the Polyak target's
    values = [torch.min(*critic.q(shared, a_next)) - cfg.alpha * log_pi for critic in learner.estimates()]
    torch.testing.assert_close(got, b.reward + cfg.gamma * sum(values) / 3)
    own = [torch.min(*c.q(c.features(b.next_frames, b.next_state)[0], a_next)) - cfg.alpha * log_pi
           for c in learner.estimates()]
    assert not torch.allclose(got, b.reward + cfg.gamma * sum(own) / 3)   # not the paper's K trunks
    with pytest.raises(ValueError, match="unknown variant"):
        preset("cpu", "htaradrq", "turbo")


def _filled(cfg, flown_by: list[int]) -> HTARADrQ:
    """A learner whose replay holds one episode per entry of `flown_by`,
    each flown by that sub-policy, with its index as every reward."""
    algo = HTARADrQ(cfg, seed=0)
    for ep, k in enumerate(flown_by):
        prev = None
        for t in range(4):
            idx = algo.replay.add_obs(np.full((cfg.height, cfg.width), t, np.uint8), np.zeros(3, np.float32), prev)
            if prev is not None:
                algo.replay.add_sub(k, prev, np.array([0.0]), float(k), idx, terminated=t == 3, truncated=False)
            prev = idx
    return algo


def test_a_shared_sub_replay_gives_every_sub_policy_every_transition():
    """The paper: sub-policy k learns only from its own ring; with
    `shared_sub_replay` it samples the union of all rings, in proportion."""
    flown = [1] * 30 + [2] * 10          # sub-policy 0 never flew
    own = _filled(tiny("htaradrq"), flown)
    assert own.update_sub(0) is None and own.update_sub(1) is not None
    shared = _filled(tiny("htaradrq", shared_sub_replay=True), flown)
    assert shared.update_sub(0) is not None
    rng = np.random.default_rng(0)
    rewards = np.concatenate([shared.replay.sample(shared.replay.sub, 100, rng).reward.numpy().ravel()
                              for _ in range(40)])
    assert set(rewards) == {1.0, 2.0} and abs((rewards == 1.0).mean() - 0.75) < 0.03
    ring = own.replay.sub[1]   # one ring alone, listed or not: the same draws as before
    a = own.replay.sample(ring, 16, np.random.default_rng(5))
    b = own.replay.sample([ring], 16, np.random.default_rng(5))
    assert torch.equal(a.frames, b.frames) and torch.equal(a.reward, b.reward)


def test_a_shared_sub_replay_shares_the_updates_out_evenly():
    """Owed updates follow each sub-policy's flying (paper), or the total's
    M-th (shared): the distributed trainer's order and the serial loop's pick."""
    own, shared = HTARADrQ(tiny("htaradrq")), HTARADrQ(tiny("htaradrq", shared_sub_replay=True))
    inserted, done = np.array([90, 10, 0]), np.array([60, 9, 0])
    assert list(own.update_order(inserted, done)) == [0, 1, 2]
    assert list(shared.update_order(inserted, done)) == [2, 1, 0]
    shared.counters.sub_updates = [4, 2, 3]
    assert own.sub_for_update(0) == 0 and shared.sub_for_update(0) == 1


def test_what_reads_the_masters_parameters_waits_for_its_update_in_flight(tmp_path):
    """The distributed learner updates the master on a thread of its own; the
    weights it publishes and its checkpoints read the master's parameters
    from another thread, and a read during an optimiser step mixes old and
    new values (`torch.isfinite` on a tensor being changed in place even
    reports non-finite values that were never there). So `finite` and `save`
    wait for an update in flight."""
    from navctl.common import runfolder
    from navctl.learner.bench import fill_random

    cfg = tiny()
    algo = HTARADrQ(cfg, seed=0)
    fill_random(algo, np.random.default_rng(0), per_ring=2 * cfg.batch_size)
    runfolder.create(tmp_path / "run", cfg, "open", 0, "serial")
    inside, release, real = threading.Event(), threading.Event(), algo.master.update

    def held_update(batch, gen):  # an update that stops inside until released
        inside.set()
        assert release.wait(30)
        return real(batch, gen)

    algo.master.update = held_update
    updater = threading.Thread(target=algo.update_master, args=(1,))
    updater.start()
    assert inside.wait(30)
    readers = [threading.Thread(target=algo.finite), threading.Thread(target=algo.save, args=(tmp_path / "run", {}))]
    for r in readers:
        r.start()
    time.sleep(0.5)
    assert all(r.is_alive() for r in readers) and algo.counters.master_updates == 0   # both wait
    release.set()
    for t in (updater, *readers):
        t.join(30)
        assert not t.is_alive()
    assert algo.counters.master_updates == 1
    saved = json.loads((checkpoint.resolve(tmp_path / "run") / "state.json").read_text())
    assert saved["state"]["counters"]["master_updates"] == 1   # the checkpoint holds the update it waited for
