"""Hyper-parameters as typed data: the five algorithms and the presets.

One implementation, five switches (paper Table III): `hierarchical`,
`recurrent`, `attention`, `averaged`, plus `augment` (DrQ's random shift; off
is SAC). An algorithm is a choice of switches; a preset is the rest of the
numbers. Neither is a code path: `navctl train --algo drq --preset cpu` and
`TrainConfig(algo=ALGOS["drq"], ...)` mean the same thing.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, get_type_hints

from navctl.common.sim.envconfig import check_progress
from navctl.common.sim.observation import check_distance_input
from navctl.common.sim.scenes import MAX_LAYOUTS


@dataclass(frozen=True)
class Switches:
    """Which of the paper's mechanisms are on (Table III's columns)."""

    augment: bool = False       # DrQ random shift, K=2 target / M=2 query augmentations
    averaged: bool = False      # Eq. 2: average V(s') over K target snapshots
    recurrent: bool = False     # LSTM over the T per-frame features (else frames stacked as channels)
    attention: bool = False     # Eq. 4-5 temporal attention over the LSTM outputs
    hierarchical: bool = False  # DQN master choosing one of M sub-policies every N steps

    def validate(self) -> None:
        if self.attention and not self.recurrent:
            raise ValueError("attention weighs LSTM outputs: it needs recurrent=True")

    @property
    def name(self) -> str:
        for key, algo in ALGOS.items():
            if algo == self:
                return key
        on = [f.name for f in fields(self) if getattr(self, f.name)]
        return "+".join(on) if on else "sac"


ALGOS: dict[str, Switches] = {
    "sac": Switches(),
    "drq": Switches(augment=True),
    "adrq": Switches(augment=True, averaged=True, recurrent=True),
    "taradrq": Switches(augment=True, averaged=True, recurrent=True, attention=True),
    "htaradrq": Switches(augment=True, averaged=True, recurrent=True, attention=True, hierarchical=True),
}


# The paper's Table III rows, all on DrQ (augment), in its column order; the
# first row is DrQ itself, the last HTARADrQ.
TABLE_III_COLUMNS = ("hierarchical", "recurrent", "attention", "averaged")
TABLE_III: dict[str, Switches] = {
    "drq": ALGOS["drq"],
    "h": Switches(augment=True, hierarchical=True),
    "h+r": Switches(augment=True, hierarchical=True, recurrent=True),
    "h+r+att": Switches(augment=True, hierarchical=True, recurrent=True, attention=True),
    "h+avg": Switches(augment=True, hierarchical=True, averaged=True),
    "htaradrq": ALGOS["htaradrq"],
}


def switches_from(spec: str) -> Switches:
    """An algorithm name ("htaradrq") or a '+'-joined list of switches
    ("augment+recurrent"), so every row of Table III can be named."""
    spec = spec.strip().lower()
    if spec in ALGOS:
        return ALGOS[spec]
    names = {f.name for f in fields(Switches)}
    parts = [p for p in spec.split("+") if p]
    unknown = [p for p in parts if p not in names]
    if unknown or not parts:
        raise ValueError(f"unknown algorithm {spec!r}: use one of {', '.join(ALGOS)} "
                         f"or switches joined by '+' from {', '.join(sorted(names))}")
    sw = Switches(**{p: True for p in parts})
    sw.validate()
    return sw


ENCODER_DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True)
class NetConfig:
    """Network sizes. The encoder is DrQ's conv stack ending in global average
    pooling; `strides` are the four conv strides."""

    frames: int = 4                      # T
    filters: int = 32
    strides: tuple[int, ...] = (2, 1, 1, 1)
    lstm_hidden: int = 128
    hidden: int = 256                    # width of the actor's 3 and the critic's FC layers
    master_hidden: int = 256
    encoder_dtype: str = "float32"       # "bfloat16": the convs run under autocast (docs/performance.md, "Learner speed")


# int fields that may be 0; every other int field counts or sizes something
# and must be >= 1, every float must be finite (rates and gamma also > 0)
MAY_BE_ZERO = {"seed_steps", "aug_pad", "eps_decay_steps"}
POSITIVE_FLOATS = {"gamma", "lr_sub", "lr_master", "tau", "replay_ratio"}
MAX_REPLAY_RATIO = 64.0  # updates per env step; beyond it a typo, not a schedule


def _integer(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _wrong(name: str, kind: Any, value: Any) -> str | None:
    """What one field's value should be, if it is not; None if it is fine
    (or is a nested config, checked on its own)."""
    if kind is bool:
        return None if isinstance(value, bool) else "true or false"
    if kind is str:
        return None if isinstance(value, str) else "a string"
    if kind is int:
        low = 0 if name in MAY_BE_ZERO else 1
        return None if _integer(value) and value >= low else f"an integer >= {low}"
    if kind is float:
        positive = name in POSITIVE_FLOATS
        ok = (_integer(value) or isinstance(value, float)) and math.isfinite(value) and (value > 0 or not positive)
        return None if ok else "a finite number" + (" > 0" if positive else "")
    if name == "strides":
        ok = isinstance(value, tuple) and bool(value) and all(_integer(v) and v >= 1 for v in value)
        return None if ok else "a list of positive integers"
    return None


def _check_fields(obj: Any, prefix: str = "") -> None:
    hints = get_type_hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        want = _wrong(f.name, hints[f.name], value)
        if want:
            raise ValueError(f"{prefix}{f.name} must be {want}, got {value!r}")


def _refuse_unknown(top: dict, net: dict, algo: dict) -> None:
    """ValueError naming every key that is no field (a typo in `--set`, a
    newer navctl's file), rather than a TypeError from a constructor."""
    unknown = [prefix + k for prefix, given, cls in (("", top, TrainConfig), ("net.", net, NetConfig),
                                                     ("algo.", algo, Switches))
               for k in given if k not in {f.name for f in fields(cls)}]
    if unknown:
        raise ValueError(f"unknown config keys: {', '.join(sorted(unknown))}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything Algorithm 1 needs besides the environment (Table I)."""

    algo: Switches = field(default_factory=lambda: ALGOS["htaradrq"])
    net: NetConfig = field(default_factory=NetConfig)
    height: int = 144
    width: int = 256
    # training episodes fly layouts 0 .. layouts-1 of the scene in turn (UAVNavEnv's `layouts`):
    # one layout teaches that layout, many the kind of scene; evaluations and tests fly layout 0
    layouts: int = 1
    total_steps: int = 100_000           # Z
    seed_steps: int = 2_000              # n: uniform random actions and master choices
    batch_size: int = 128                # B
    gamma: float = 0.99
    lr_sub: float = 2.5e-4               # lambda_s (actor, critic)
    lr_master: float = 2.5e-4            # lambda_m
    alpha: float = 0.1                   # fixed temperature (Table I)
    # Eq. 3's soft value -alpha log pi(a'|s') in the critic's target (SAC's form); False: the critic
    # values Eq. 7's rewards alone and the entropy only shapes the actor's loss (jaxrl's SAC
    # `backup_entropy=False`). The soft bonus pays every step an episode lasts, which near the goal
    # can outweigh the arrival's +1; measured on C, it is not what makes policies orbit the goal
    # (docs/results.md, "Why C's policies orbit the goal")
    backup_entropy: bool = True
    # tune alpha towards target entropy -|A| instead (DrQ's setting): the narrower policy's mean is
    # closer to the actions training flies, and on C fewer seeds orbit the goal (docs/results.md)
    auto_alpha: bool = False
    tau: float = 0.01                    # Polyak rate of the target critic
    actor_every: int = 2                 # actor (and alpha) update period, as DrQ
    target_every: int = 2                # Polyak update period, as DrQ
    sub_capacity: int = 10_000           # per sub-policy
    master_capacity: int = 20_000
    n_sub_policies: int = 3              # M
    sub_steps: int = 5                   # N: env steps per master decision
    master_updates: int = 30             # master updates at each episode end (Table I)
    # master updates per master transition (finished N-step segment) instead, like replay_ratio:
    # Table I's 30 per episode end are ~10 per transition on 15-step episodes, ~85 % of a run's
    # update time (docs/performance.md, "The master's schedule"); 0: Table I's schedule
    master_ratio: float = 0.0
    # every sub-policy samples the transitions all of them flew, its updates one M-th of the run's:
    # SAC is off-policy, and the paper's own rings leave each about a third of the data
    # (docs/results.md, "How the hierarchy splits the data")
    shared_sub_replay: bool = False
    # the greedy master keeps the flying sub-policy unless another's Q beats it by more than this:
    # a hand-over on evidence, not on the noise between near-equal Q-values (0: Algorithm 1's argmax)
    master_keep_margin: float = 0.0
    master_gamma_n: bool = False         # bootstrap Eq. 10 with gamma**N instead of gamma (paper)
    master_target_every: int = 100       # master updates between hard target copies
    eps_start: float = 1.0               # master epsilon-greedy schedule after the seed phase
    eps_end: float = 0.05
    eps_decay_steps: int = 20_000
    averaged_k: int = 5                  # K of Eq. 2 (1 = plain target)
    snapshot_every: int = 250            # C: updates between snapshot ring refreshes
    aug_pad: int = 4                     # random shift in pixels
    aug_targets: int = 2                 # DrQ K: augmented next observations per target
    aug_queries: int = 2                 # DrQ M: augmented observations per critic loss
    shared_target_trunk: bool = False    # Eq. 2's K estimates: K Q-head pairs on the Polyak target's one trunk
    replay_ratio: float = 1.0            # sub-policy updates per env step after the seed phase (Table I: 1)
    # the goal distance in the state as d / scale (the paper) or sqrt(d / scale), which resolves the
    # last metres where C's policies circle the goal (navctl.common.sim.observation.DISTANCE_INPUTS)
    distance_input: str = "linear"
    # this share of training episodes is flown as the tests fly (greedy master, mean actions), as
    # Ape-X's actors run with different epsilons down to near greedy: a mean action's orbit of the
    # goal that sampled actions never fly reaches the replay, and the master learns what the
    # sub-policies' means do (docs/results.md, "Why C's policies orbit the goal"); 0: Algorithm 1
    greedy_episodes: float = 0.0
    # Eq. 7's progress along the straight line (the paper) or the shortest free path (EnvConfig.progress):
    # B's policies crash where the way to the goal first leads away from it (docs/results.md,
    # "Beyond the paper: unseen layouts"), and the straight line rewards flying into the wall between
    progress_reward: str = "straight"
    eval_every: int = 5_000
    eval_episodes: int = 40
    checkpoint_every: int = 5_000

    def greedy_episode(self, k: int) -> bool:
        """Whether training episode k (from 0, per actor) flies greedy: spread
        evenly, exactly `greedy_episodes` of them over any long stretch."""
        return math.floor((k + 1) * self.greedy_episodes) > math.floor(k * self.greedy_episodes)

    def env_options(self) -> dict[str, Any]:
        """UAVNavEnv's keywords for an env whose observations this config's
        policy reads: its image size, how the goal distance enters the state
        and what the reward's progress measures."""
        return {"height": self.height, "width": self.width, "distance_input": self.distance_input,
                "progress": self.progress_reward}

    def validate(self) -> None:
        """ValueError naming the first field that is of the wrong type or out
        of range (a value from `--set` or a file, where a mistake should stop
        the run before it starts, not as a torch error inside it)."""
        _check_fields(self.algo, "algo.")
        _check_fields(self.net, "net.")
        _check_fields(self)
        self.algo.validate()
        if self.gamma > 1 or self.tau > 1 or not 0 <= self.eps_end <= self.eps_start <= 1:
            raise ValueError("gamma and tau must be <= 1, and 0 <= eps_end <= eps_start <= 1")
        if self.master_keep_margin < 0:
            raise ValueError(f"master_keep_margin must be >= 0, got {self.master_keep_margin!r}")
        if self.master_ratio < 0 or self.master_ratio > MAX_REPLAY_RATIO:
            raise ValueError(f"master_ratio must be in [0, {MAX_REPLAY_RATIO:g}] updates per master transition, "
                             f"got {self.master_ratio!r}")
        if self.replay_ratio > MAX_REPLAY_RATIO:
            raise ValueError(f"replay_ratio must be <= {MAX_REPLAY_RATIO:g} updates per env step, "
                             f"got {self.replay_ratio!r}")
        if not 1 <= self.layouts <= MAX_LAYOUTS:
            raise ValueError(f"layouts must be in [1, {MAX_LAYOUTS}], got {self.layouts!r}")
        if self.batch_size < 2:
            raise ValueError("batch_size must be >= 2")
        check_distance_input(self.distance_input)
        check_progress(self.progress_reward, "progress_reward")
        if not 0 <= self.greedy_episodes <= 1:   # NaN fails too
            raise ValueError(f"greedy_episodes must be a share in [0, 1], got {self.greedy_episodes!r}")
        if self.net.encoder_dtype not in ENCODER_DTYPES:
            raise ValueError(f"net.encoder_dtype must be one of {', '.join(ENCODER_DTYPES)}, "
                             f"got {self.net.encoder_dtype!r}")
        h, w = self.height, self.width
        for s in self.net.strides:  # 3x3 convs without padding
            h, w = (h - 3) // s + 1, (w - 3) // s + 1
        if h < 1 or w < 1:
            raise ValueError(f"{self.height}x{self.width} frames are too small for conv strides "
                             f"{tuple(self.net.strides)}")

    def master_owed(self, episode_ends: int, master_transitions: int) -> float:
        """Master updates owed for this much experience after the seed phase:
        `master_ratio` per master transition where set, else `master_updates`
        per episode end."""
        if self.master_ratio > 0:
            return self.master_ratio * master_transitions
        return float(self.master_updates * episode_ends)

    @property
    def effective_k(self) -> int:
        """Snapshots averaged in Eq. 2: K with `averaged`, else 1."""
        return self.averaged_k if self.algo.averaged else 1

    @property
    def effective_m(self) -> int:
        """Sub-policies: M with `hierarchical`, else one policy."""
        return self.n_sub_policies if self.algo.hierarchical else 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["algo_name"] = self.algo.name
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "TrainConfig":
        """`to_dict`'s inverse, for config.json, checkpoints and the weights
        message. ValueError naming what does not fit: a key unknown at any
        level, or values `validate` refuses. `algo_name` (written for
        readers) follows from `algo`; `log_every`, retired, means nothing
        now; `update_every` (env steps per update) of older runs becomes
        `replay_ratio` = 1 / update_every."""
        if not isinstance(d, dict) or not isinstance(d.get("net", {}), dict) or \
                not isinstance(d.get("algo", {}), dict):
            raise ValueError("a config is a mapping, with mappings under net and algo")
        top = {k: v for k, v in d.items() if k not in ("algo_name", "log_every")}
        if "update_every" in top and "replay_ratio" not in top:
            every = top.pop("update_every")
            top["replay_ratio"] = 1.0 / every if _integer(every) and every >= 1 else every
        net, algo = dict(top.pop("net", {})), top.pop("algo", {})
        _refuse_unknown(top, net, algo)
        if "strides" in net:
            net["strides"] = tuple(net["strides"])
        cfg = TrainConfig(algo=Switches(**algo), net=NetConfig(**net), **top)
        cfg.validate()
        return cfg

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


# Presets are data: the paper's Table I, and the same algorithm sized for a
# 2-core CPU (smaller frames, fewer filters, a second stride-2 conv, smaller
# batch), so an hour of training makes real progress there.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "cpu": {"height": 36, "width": 64, "batch_size": 32,
            "net": {"filters": 16, "strides": (2, 2, 1, 1), "lstm_hidden": 64, "hidden": 256,
                    "master_hidden": 128}},
}


# Variants are data too: how much of DrQ's and Eq. 2's arithmetic an update
# spends, beside the resolution a preset sets. "paper" is the paper's form;
# "fast" keeps every mechanism but spends a fraction of it (docs/performance.md, "Learner
# speed", for what each change costs and gains):
# - one augmented view for the target and one for the critic loss, DrQ-v2's
#   published choice (DrQ averaged K=2 and M=2);
# - Eq. 2's K estimates as K Q-head pairs on one trunk, the Polyak target's:
#   the averaging still damps the heads' overestimation, the K-1 trunk passes
#   (over half an update's arithmetic) are saved.
VARIANTS: dict[str, dict[str, Any]] = {
    "paper": {},
    "fast": {"aug_targets": 1, "aug_queries": 1, "shared_target_trunk": True},
}


def _plain(value: Any) -> Any:
    """A field's value as JSON gives it back (tuples are lists), to compare."""
    return list(value) if isinstance(value, tuple) else value


def _fields(entry: dict[str, Any]) -> dict[str, Any]:
    """A preset's, variant's or override set's fields by `_flat`'s names."""
    return {**{k: v for k, v in entry.items() if k != "net"},
            **{f"net.{k}": v for k, v in entry.get("net", {}).items()}}


def _entry(table: dict[str, dict[str, Any]], name: str) -> dict[str, Any]:
    """Every field some entry of `table` (PRESETS or VARIANTS) sets, at the
    value entry `name` gives it: TrainConfig's default where it sets none
    (the defaults are Table I's, the paper preset and variant)."""
    base = _flat(TrainConfig())
    own = _fields(table[name])
    return {k: _plain(own.get(k, base[k])) for entry in table.values() for k in _fields(entry)}


def named(table: dict[str, dict[str, Any]], cfg: TrainConfig) -> str:
    """The entry of PRESETS or VARIANTS whose fields `cfg` has, or "custom"."""
    flat = _flat(cfg)
    return next((name for name in table
                 if all(_plain(flat[k]) == v for k, v in _entry(table, name).items())), "custom")


def variant_of(cfg: TrainConfig) -> str:
    """The name of the variant whose fields `cfg` has, or "custom"."""
    return named(VARIANTS, cfg)


def resume_refusal(old: TrainConfig, overrides: dict[str, Any], algo: str | None, preset_name: str | None,
                   variant: str | None) -> str | None:
    """Why `--algo`, `--preset` or `--variant` cannot go with --resume of a run
    with config `old`, or None. A resumed run keeps its algorithm, preset and
    variant (its name and records say what it trains); the flags it was
    started with pass, with the same --set items, so one command line can
    start and then resume a run (a restarted container's). --set may still
    change any field but the networks'."""
    if algo is not None and switches_from(algo) != old.algo:
        return f"trains {old.algo.name}: --resume keeps its algorithm (--algo {algo} refused)"
    given, flat = _fields(overrides), _flat(old)
    for flag, table, name in (("preset", PRESETS, preset_name), ("variant", VARIANTS, variant)):
        if name is None:
            continue
        if name not in table:
            raise ValueError(f"unknown {flag} {name!r}; choose one of {', '.join(table)}")
        differ = [k for k, v in _entry(table, name).items() if k not in given and _plain(flat[k]) != v]
        if differ:
            own = named(table, old)
            return (f"trains with {f'the {own} {flag}' if own != 'custom' else f'a {flag} of its own'}: --resume "
                    f"keeps it (--{flag} {name} refused, it would change {', '.join(sorted(differ))})")
    return None


def preset(name: str, algo: str | Switches = "htaradrq", variant: str = "paper", **overrides: Any) -> TrainConfig:
    """A preset for an algorithm in a variant, with field overrides (`net` as a dict)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    data = {**PRESETS[name], **VARIANTS[variant], **overrides}
    net_fields = {**PRESETS[name].get("net", {}), **overrides.get("net", {})}
    _refuse_unknown({k: v for k, v in data.items() if k != "net"}, net_fields, {})
    net = NetConfig(**{k: tuple(v) if k == "strides" else v for k, v in net_fields.items()})
    data.pop("net", None)
    sw = switches_from(algo) if isinstance(algo, str) else algo
    cfg = replace(TrainConfig(), algo=sw, net=net, **data)
    cfg.validate()
    return cfg


def _flat(cfg: TrainConfig) -> dict[str, Any]:
    """Every field but the algorithm's switches, `net.` fields by that name."""
    return _fields({k: v for k, v in cfg.to_dict().items() if k not in ("algo", "algo_name")})


def train_arguments(cfg: TrainConfig) -> list[str]:
    """The shortest `--preset P [--variant V] [--set KEY=VALUE ...]` that make
    `navctl train` build `cfg` (with `--algo` and `--steps`, which it leaves
    out): what a model's record says it was trained with."""
    variant = variant_of(cfg)
    named = variant if variant != "custom" else "paper"
    options = []
    for name in PRESETS:
        base = _flat(preset(name, cfg.algo, named))
        sets = [f"{k}={json.dumps(v, separators=(',', ':'))}" for k, v in _flat(cfg).items()
                if k != "total_steps" and v != base[k]]
        options.append(["--preset", name, *(["--variant", named] if named != "paper" else []),
                        *(a for kv in sets for a in ("--set", kv))])
    return min(options, key=len)


def parse_sets(items: list[str]) -> dict[str, Any]:
    """`key=value` overrides of TrainConfig fields (values parsed as JSON when
    they parse, else kept as strings); `net.key=value` for NetConfig.
    ValueError for an item that is not key=value."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set wants key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("net."):
            out.setdefault("net", {})[key[4:]] = value
        else:
            out[key] = value
    return out


def resumed(old: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """A resumed run's config: its own with `overrides` laid over it. The
    networks cannot change (their weights are the checkpoint's); ValueError
    naming what does not fit."""
    old_doc = old.to_dict()
    net = {**old_doc["net"], **overrides.get("net", {})}
    cfg = TrainConfig.from_dict({**old_doc, **{k: v for k, v in overrides.items() if k != "net"}, "net": net})
    if asdict(cfg.net) != old_doc["net"]:
        raise ValueError("--resume keeps the run's networks: net.* cannot change")
    return cfg
