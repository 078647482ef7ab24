"""The wire protocol: every key expression, message schema and QoS choice of
the navctl bus lives here, and nowhere else writes a key string.

Messages are msgpack maps with a schema version `v` and a `kind`. Arrays
travel as {"dtype", "shape", "data"} with raw little-endian bytes (never
pickle, never msgpack-numpy, which can call pickle.loads). Weights travel as
safetensors bytes with a monotonically increasing version.

`decode` is written for hostile input: a payload that is too large, not
msgpack, of another schema version or kind, missing a field, of the wrong
type, with non-finite floats, integers beyond int64, values outside their
meaning (a rate above 1, an unknown role) or with inconsistent shapes raises
`ProtocolError` naming the problem, so a long-running process can count it,
log it now and then, and go on. What a message may hold for one particular
run (rewards, states, versions) is the receiver's to check on top
(navctl.learner.contract for the learner, the version gate for actors).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, fields
from typing import Any, Callable

import msgpack
import numpy as np

from navctl.common.algorithm.config import TrainConfig
from navctl.common.sim.observation import STATE_SIZE
from navctl.common.sim.scenes import scene_list

SCHEMA_VERSION = 3
ROOT = "navctl"
MAX_MESSAGE_BYTES = 64 * 2 ** 20          # transitions, stats, status
MAX_WEIGHTS_BYTES = 512 * 2 ** 20         # the paper preset's networks are ~10 MB
MAX_FRAME_PIXELS = 1024 * 1024
MAX_BATCH = 64                            # sub transitions in one experience message (actors send 32)
NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")  # run, actor and vehicle ids: no key-expression syntax
SCENE = re.compile(r"^[A-Za-z0-9_\-./]{1,64}$")  # a scene's letter, name or gymnasium id
INT64_MAX = 2 ** 63 - 1   # every integer on the wire fits an int64 (numpy, TensorBoard, JSON readers)
MAX_REASONS = 32          # distinct rejection reasons a process keeps apart (the rest count as "other")


class ProtocolError(ValueError):
    """A message that must be rejected, with the reason in words and a short
    `reason` class ("malformed", "contract", "sequence", ...) it is counted by."""

    def __init__(self, message: str, reason: str = "malformed"):
        super().__init__(message)
        self.reason = reason


def saturate(n: int) -> int:
    """A counter as it goes on the wire: never beyond int64, never below 0."""
    return max(0, min(int(n), INT64_MAX))


class Rejections:
    """Rejected messages of a long-running process: counted in all and by
    reason, and logged at the 1st, 10th, 100th and every 1000th so a flood
    cannot flood the log too."""

    def __init__(self, log: Callable[[str], None]):
        self.count, self.log = 0, log
        self.by_reason: dict[str, int] = {}

    def add(self, error: Exception) -> None:
        self.count += 1
        reason = getattr(error, "reason", "malformed")
        if reason not in self.by_reason and len(self.by_reason) >= MAX_REASONS:
            reason = "other"
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1
        if self.count in (1, 10, 100) or self.count % 1000 == 0:
            self.log(f"rejected {self.count} message(s); latest: {error}")


def check_name(kind: str, name: str) -> str:
    if not isinstance(name, str) or not NAME.match(name):
        raise ProtocolError(f"{kind} id {name!r} must be 1-64 letters, digits, '_' or '-'")
    return name


def check_scene(kind: str, scene: str) -> str:
    if not SCENE.match(scene):
        raise ProtocolError(f"{kind}: scene {scene[:80]!r} must be 1-64 letters, digits or '_-./'")
    return scene


# ---------------------------------------------------------------------------
# key expressions: each a Topic, which knows its message kind (the schema
# that decodes it, the QoS it is published with)


class Topic(str):
    """A key expression that knows what flows on it: `kind` names the message
    (MESSAGES, for `decode`) and its QoS (QOS, for `publisher`), so a caller
    holds one object per topic, not a key, a schema and a QoS to keep in step.
    It is a str, so Zenoh takes it wherever a key goes."""

    kind: str

    def __new__(cls, key: str, kind: str) -> "Topic":
        t = super().__new__(cls, key)
        t.kind = kind
        return t


def publisher(session, topic: Topic):
    """A Zenoh publisher on `topic` with its message kind's QoS."""
    return session.declare_publisher(topic, **zenoh_qos(topic.kind))


def decode_sample(sample, topic: Topic) -> Any:
    """A received sample as a checked message of its topic's kind, or ProtocolError."""
    return decode(sample.payload.to_bytes(), topic.kind)


class Keys:
    """Key expressions of one training run."""

    def __init__(self, run: str):
        self.run = check_name("run", run)
        self.base = f"{ROOT}/{run}"

    def experience(self, actor: str) -> Topic:
        return Topic(f"{self.base}/experience/{check_name('actor', actor)}", "experience")

    @property
    def experience_all(self) -> Topic:
        return Topic(f"{self.base}/experience/*", "experience")

    @property
    def weights(self) -> Topic:
        return Topic(f"{self.base}/weights", "weights")

    def stats(self, actor: str) -> Topic:
        return Topic(f"{self.base}/stats/{check_name('actor', actor)}", "stats")

    @property
    def stats_all(self) -> Topic:
        return Topic(f"{self.base}/stats/*", "stats")

    @property
    def learner_status(self) -> Topic:
        return Topic(f"{self.base}/learner/status", "learner_status")

    @property
    def eval_reports(self) -> Topic:
        return Topic(f"{self.base}/eval", "eval")

    @property
    def alive_learner(self) -> str:
        return f"{self.base}/alive/learner"

    def alive_actor(self, actor: str) -> str:
        return f"{self.base}/alive/actor/{check_name('actor', actor)}"

    @property
    def alive_actors(self) -> str:
        return f"{self.base}/alive/actor/*"


def actor_of(key: str) -> str:
    """The actor id at the end of an experience, stats or liveliness key."""
    return check_name("actor", str(key).rsplit("/", 1)[-1])


VEHICLE_ROOT = "navctl-vehicle"  # field deployment (pilot, bridge): its own root, never a run's


def vehicle_keys() -> str:
    """Every vehicle key (observations, commands, control, telemetry)."""
    return f"{VEHICLE_ROOT}/**"


class VehicleKeys:
    """Key expressions of one vehicle. Who may publish on each is fixed by
    `access_control`: sensors/bridge the observations and telemetry, the
    pilot the commands, the ground station control and goals."""

    def __init__(self, vehicle: str):
        self.vehicle = check_name("vehicle", vehicle)
        self.base = f"{VEHICLE_ROOT}/{vehicle}"

    @property
    def obs(self) -> Topic:
        return Topic(f"{self.base}/obs", "observation")

    @property
    def command(self) -> Topic:
        return Topic(f"{self.base}/cmd", "command")

    @property
    def control(self) -> Topic:
        return Topic(f"{self.base}/control", "control")

    @property
    def goal(self) -> Topic:
        return Topic(f"{self.base}/goal", "goal")

    @property
    def telemetry(self) -> Topic:
        return Topic(f"{self.base}/telemetry", "telemetry")

    @property
    def bridge(self) -> Topic:
        return Topic(f"{self.base}/bridge", "bridge_state")

    def all(self) -> dict[str, Topic]:
        """Message kind -> topic, for the flight recorder."""
        return {t.kind: t for t in (self.obs, self.command, self.control, self.goal, self.telemetry, self.bridge)}


# ---------------------------------------------------------------------------
# access control


def access_control(run: str = "*", learners: tuple[str, ...] = ("learner",), actors: tuple[str, ...] = ("actor",),
                   pilots: tuple[str, ...] = ("pilot",), grounds: tuple[str, ...] = ("ground",),
                   vehicles: tuple[str, ...] = ("vehicle",),
                   subject: str = "usernames") -> dict[str, Any]:
    """Zenoh `access_control` rules for a router (default deny), by username
    (or by `subject="cert_common_names"` under mTLS):
    actors may only publish experience, stats and eval reports (and read
    weights and the learner's status); the learner alone publishes weights
    and status; vehicle keys are open to the vehicle-side users only, closed
    to learner and actors. `run="*"` covers every run."""
    k = Keys(run) if run != "*" else None
    base = k.base if k else f"{ROOT}/*"
    experience, stats = f"{base}/experience/*", f"{base}/stats/*"
    weights, status, evals = f"{base}/weights", f"{base}/learner/status", f"{base}/eval"
    alive_learner, alive_actor = f"{base}/alive/learner", f"{base}/alive/actor/*"

    def rule(rid: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
        return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": keys}

    rules = [
        # what actors send in, and what they may receive
        rule("actor-publish", ["put"], ["ingress"], [experience, stats, evals]),
        # a declared publisher sends only once it has heard of a matching
        # subscriber: the router must pass subscriber declarations back to
        # whoever publishes (else its puts are dropped at the source)
        rule("actor-see-subscribers", ["declare_subscriber"], ["egress"], [experience, stats, evals]),
        rule("actor-see-queryables", ["declare_queryable"], ["egress"], [weights]),
        rule("actor-tokens", ["liveliness_token"], ["ingress"], [alive_actor]),
        rule("actor-listen", ["declare_subscriber", "query"], ["ingress"], [weights, status]),
        rule("actor-receive", ["put", "reply"], ["egress"], [weights, status]),
        rule("actor-watch", ["declare_liveliness_subscriber"], ["ingress"], [alive_learner]),
        rule("actor-see-learner", ["liveliness_token"], ["egress"], [alive_learner]),
        # what the learner sends in, and what it may receive
        rule("learner-publish", ["put", "reply"], ["ingress"], [weights, status]),
        rule("learner-see-subscribers", ["declare_subscriber"], ["egress"], [weights, status]),
        rule("learner-serve", ["declare_queryable"], ["ingress"], [weights]),
        rule("learner-asked", ["query"], ["egress"], [weights]),
        rule("learner-tokens", ["liveliness_token"], ["ingress"], [alive_learner]),
        # (the learner's credentials also serve `navctl status`)
        rule("learner-listen", ["declare_subscriber"], ["ingress"], [experience, stats, evals, status]),
        rule("learner-receive", ["put"], ["egress"], [experience, stats, evals, status]),
        rule("learner-watch", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"],
             [alive_actor, alive_learner]),
        rule("learner-see", ["liveliness_token", "reply"], ["egress"], [alive_actor, alive_learner]),
        # the vehicle side on its own keys only: each role publishes its own
        # kind (the bridge obeys commands from the pilot and control from the
        # ground station, nobody else); all of them may listen to all of it
        rule("pilot-command", ["put"], ["ingress"], [f"{VEHICLE_ROOT}/*/cmd"]),
        rule("ground-control", ["put"], ["ingress"], [f"{VEHICLE_ROOT}/*/control", f"{VEHICLE_ROOT}/*/goal"]),
        rule("vehicle-report", ["put"], ["ingress"],
             [f"{VEHICLE_ROOT}/*/obs", f"{VEHICLE_ROOT}/*/telemetry", f"{VEHICLE_ROOT}/*/bridge"]),
        rule("vehicle-side-listen", ["declare_subscriber"], ["ingress", "egress"], [vehicle_keys()]),
        rule("vehicle-side-receive", ["put"], ["egress"], [vehicle_keys()]),
    ]
    subjects = [{"id": "actors", subject: list(actors)}, {"id": "learners", subject: list(learners)},
                {"id": "pilots", subject: list(pilots)}, {"id": "grounds", subject: list(grounds)},
                {"id": "vehicles", subject: list(vehicles)}]
    listen = ["vehicle-side-listen", "vehicle-side-receive"]
    policies = [
        {"rules": [r["id"] for r in rules if r["id"].startswith("actor-")], "subjects": ["actors"]},
        {"rules": [r["id"] for r in rules if r["id"].startswith("learner-")], "subjects": ["learners"]},
        {"rules": ["pilot-command", *listen], "subjects": ["pilots"]},
        {"rules": ["ground-control", *listen], "subjects": ["grounds"]},
        {"rules": ["vehicle-report", *listen], "subjects": ["vehicles"]},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---------------------------------------------------------------------------
# QoS


@dataclass(frozen=True)
class Qos:
    """Zenoh publication settings, by name so this module needs no zenoh import."""

    priority: str      # a zenoh.Priority member
    congestion: str    # a zenoh.CongestionControl member
    express: bool


QOS: dict[str, Qos] = {
    # experience batches are numbered: BLOCK keeps the actor from outrunning
    # the bus, and a gap in sequence numbers shows what was lost anyway
    "experience": Qos("DATA", "BLOCK", False),
    # the newest weights replace older ones: dropping a stale copy is harmless
    "weights": Qos("DATA_HIGH", "DROP", False),
    "stats": Qos("DATA_LOW", "DROP", True),
    # the learner's status doubles as the actors' flow control (insert credit):
    # it must not queue behind experience
    "learner_status": Qos("INTERACTIVE_LOW", "DROP", True),
    "eval": Qos("DATA_LOW", "BLOCK", False),
    # field deployment: commands and ground control go first, whatever else
    # shares the bus (docs/references.md, "Priorities": p99 4.4 ms at REAL_TIME beside a weight
    # stream, 76 ms and lost at DATA); a stale command is worthless, so DROP
    "command": Qos("REAL_TIME", "DROP", True),
    "control": Qos("REAL_TIME", "BLOCK", True),
    "goal": Qos("INTERACTIVE_HIGH", "BLOCK", True),
    "observation": Qos("INTERACTIVE_HIGH", "DROP", True),
    "telemetry": Qos("INTERACTIVE_LOW", "DROP", True),
    "bridge_state": Qos("INTERACTIVE_LOW", "DROP", True),
}


def zenoh_qos(kind: str) -> dict[str, Any]:
    """Keyword arguments for `session.declare_publisher` for a message kind."""
    import zenoh

    q = QOS[kind]
    return {"priority": getattr(zenoh.Priority, q.priority),
            "congestion_control": getattr(zenoh.CongestionControl, q.congestion), "express": q.express}


# ---------------------------------------------------------------------------
# arrays


def pack_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(obj: Any, name: str, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Decode and check an array: exact dtype, the given rank, every fixed
    dimension as given (None = any size), finite if floating point."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise ProtocolError(f"{name}: not an array (want keys dtype, shape, data)")
    want = np.dtype(dtype)
    if obj["dtype"] != want.str:
        raise ProtocolError(f"{name}: dtype {obj['dtype']!r}, expected {want.str!r}")
    dims = obj["shape"]
    if (not isinstance(dims, list) or len(dims) != len(shape)
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in dims)):
        raise ProtocolError(f"{name}: shape {dims!r} is not {len(shape)} non-negative integers")
    for d, w in zip(dims, shape):
        if w is not None and d != w:
            want_shape = "(" + ", ".join("*" if x is None else str(x) for x in shape) + ")"
            raise ProtocolError(f"{name}: shape {tuple(dims)}, expected {want_shape}")
    count = 1
    for d in dims:  # Python integers: a product that overflows int64 must not wrap into a plausible size
        count *= d
    data = obj["data"]
    if not isinstance(data, bytes) or len(data) != count * want.itemsize:
        raise ProtocolError(f"{name}: {len(data) if isinstance(data, bytes) else type(data).__name__} "
                            f"bytes of data do not fill shape {tuple(dims)} of {want.str}")
    arr = np.frombuffer(data, dtype=want).reshape(dims)
    if want.kind == "f" and not np.all(np.isfinite(arr)):
        raise ProtocolError(f"{name}: non-finite values")
    return arr


# ---------------------------------------------------------------------------
# messages


@dataclass
class Experience:
    """One chunk of an actor's stream. Observations carry actor-local ids
    (counting from 0 per incarnation) and the id of the previous observation
    of their episode (-1 at a start), so the learner can rebuild windows
    across chunks; transitions refer to observations by those ids."""

    actor: str
    incarnation: str
    seq: int                   # per incarnation, from 0: a gap is a lost batch
    policy_version: int        # weights the actor acted with
    obs_ids: np.ndarray        # (n,) int64
    prev_ids: np.ndarray       # (n,) int64, -1 at an episode start
    frames: np.ndarray         # (n, H, W) uint8
    states: np.ndarray         # (n, STATE_SIZE) float32
    sub_obs: np.ndarray        # (m,) int64
    sub_next: np.ndarray       # (m,) int64
    sub_policy: np.ndarray     # (m,) int8: which sub-policy acted
    action: np.ndarray         # (m, 1) float32 in [-1, 1]
    reward: np.ndarray         # (m,) float32
    terminated: np.ndarray     # (m,) bool
    truncated: np.ndarray      # (m,) bool
    master_obs: np.ndarray     # (k,) int64
    master_next: np.ndarray    # (k,) int64
    choice: np.ndarray         # (k,) int8
    master_reward: np.ndarray  # (k,) float32, Eq. 8
    master_terminated: np.ndarray
    master_truncated: np.ndarray
    master_steps: np.ndarray   # (k,) int16

    kind = "experience"


_EXPERIENCE_ARRAYS: dict[str, tuple[str, tuple]] = {
    "obs_ids": ("<i8", (None,)), "prev_ids": ("<i8", (None,)), "frames": ("|u1", (None, None, None)),
    "states": ("<f4", (None, STATE_SIZE)), "sub_obs": ("<i8", (None,)), "sub_next": ("<i8", (None,)),
    "sub_policy": ("|i1", (None,)), "action": ("<f4", (None, 1)), "reward": ("<f4", (None,)),
    "terminated": ("|b1", (None,)), "truncated": ("|b1", (None,)), "master_obs": ("<i8", (None,)),
    "master_next": ("<i8", (None,)), "choice": ("|i1", (None,)), "master_reward": ("<f4", (None,)),
    "master_terminated": ("|b1", (None,)), "master_truncated": ("|b1", (None,)),
    "master_steps": ("<i2", (None,)),
}


@dataclass
class Weights:
    """The acting networks. `config` (TrainConfig JSON) lets an actor that
    knows nothing but the run name build matching networks. `learner` is the
    publishing process's incarnation: versions are ordered within one.
    `scenes` are the run's (scene keys joined by commas, "" for any): an
    actor told to fly another one does not train the run on it."""

    learner: str
    version: int
    algo: str
    config: str
    tensors: bytes  # safetensors
    scenes: str = ""

    kind = "weights"


@dataclass
class ActorStats:
    actor: str
    role: str          # "train" or "eval"
    incarnation: str
    host: str
    pid: int
    env: str
    episodes: int
    env_steps: int
    successes: int
    collisions: int
    timeouts: int
    mean_return: float
    steps_per_s: float
    applied_version: int
    restarts: int
    rejected: int      # messages this actor refused (malformed, another learner's, implausible versions)

    kind = "stats"


@dataclass
class LearnerStatus:
    run: str
    learner: str        # the learner process's incarnation (as in its weights)
    algo: str
    version: int
    updates: int
    env_steps: int
    replay_fill: float
    updates_per_s: float
    ingest_per_s: float
    lost_batches: int
    stale_dropped: int
    rejected: int
    policy_lag: float
    epsilon: float      # the master's exploration rate actors should use now
    insert_credit: int  # transitions the learner takes before it must update (flow control)
    rejects: dict       # reason -> messages refused (the classes of `rejected`)

    kind = "learner_status"


@dataclass
class EvalReport:
    """An evaluation actor's verdict on one weight version (Fig. 6 numbers);
    mean_collision_steps is -1 when no episode crashed."""

    actor: str
    env: str
    step: int
    version: int
    episodes: int
    success_rate: float
    collision_rate: float
    timeout_rate: float
    mean_collision_steps: float
    mean_return: float
    mean_steps: float

    kind = "eval"


# -- field deployment ---------------------------------------------------------
# Frames: positions and yaw are ENU in the vehicle's local frame (x east,
# y north, z up; yaw counter-clockwise from +x), as in the env; the bridge
# converts to and from MAVLink's NED. Stamps are UNIX seconds: pilot, bridge
# and sensors must share a clock (NTP/PTP across computers).

CONTROL_ACTIONS = ("arm", "disarm", "offboard", "hold", "resume", "land", "kill", "handover")


@dataclass
class Observation:
    """What the vehicle's sensors saw: one depth frame and the pose."""

    vehicle: str
    seq: int
    stamp: float
    depth: np.ndarray      # (H, W) float32, metres of planar depth, 0 = no return
    max_range: float       # m: readings at or beyond it mean "nothing nearer"
    position: np.ndarray   # (3,) float64 ENU, m
    yaw: float             # rad, ENU

    kind = "observation"


@dataclass
class Command:
    """One pilot command. `hold` = stop (zero velocity) with the `reason`; a
    flying command is a yaw rate (deg/s, ENU: + turns left) and a forward
    speed. `decision` counts policy steps; `obs_seq` is the observation the
    decision used (-1 none) and `fresh` says the T-frame window restarted
    there, and `distance_scale` is the goal distance that read 1.0 in the
    policy's state, so a replay can re-run the exact decisions."""

    vehicle: str
    pilot: str             # the pilot process's incarnation: its seq counts from 0
    seq: int
    stamp: float
    yaw_rate_deg: float
    speed: float
    hold: bool
    reason: str
    policy_step: int       # training step (env steps) of the checkpoint flown
    sub_policy: int
    attention: np.ndarray  # (T,) float32, empty without attention
    obs_seq: int
    decision: int
    fresh: bool
    goal: np.ndarray       # (2,) float64 ENU: the goal the decision steered for
    distance_scale: float  # m: the model's normalisation of the goal distance

    kind = "command"


@dataclass
class Control:
    """A ground-station order (one of CONTROL_ACTIONS) for the bridge. `seq`
    is the sender's clock in nanoseconds, so orders from successive
    ground-station processes keep increasing and a replayed one does not."""

    vehicle: str
    seq: int
    stamp: float
    action: str

    kind = "control"


@dataclass
class Goal:
    vehicle: str
    seq: int
    stamp: float
    x: float  # m, ENU
    y: float

    kind = "goal"


@dataclass
class Telemetry:
    """The autopilot's view, from MAVLink, in ENU."""

    vehicle: str
    stamp: float
    position: np.ndarray   # (3,) float64
    velocity: np.ndarray   # (3,) float64
    attitude: np.ndarray   # (3,) float64 roll, pitch, yaw (rad, ENU yaw)
    mode: str
    armed: bool
    battery: float         # remaining fraction, -1 unknown
    autopilot: str         # "px4" or "ardupilot"

    kind = "telemetry"


@dataclass
class BridgeState:
    """The bridge's safety state, once a second and at every change (`event`
    names the change, "" for the periodic report)."""

    vehicle: str
    stamp: float
    state: str             # waiting, active, hold, failsafe
    event: str
    command_age: float     # s since the last valid command, -1 none yet
    setpoints: int         # setpoints sent to the autopilot
    rejected: int
    rejects: dict          # reason -> count
    mode_request: str      # the last mode the bridge asked for, "" none

    kind = "bridge_state"


Message = (Experience | Weights | ActorStats | LearnerStatus | EvalReport | Observation | Command | Control | Goal
           | Telemetry | BridgeState)
MESSAGES = {cls.kind: cls for cls in (Experience, Weights, ActorStats, LearnerStatus, EvalReport, Observation,
                                      Command, Control, Goal, Telemetry, BridgeState)}
_LIMITS = {"weights": MAX_WEIGHTS_BYTES}
# array fields: (dtype, shape with None = any size)
_ARRAYS: dict[str, dict[str, tuple[str, tuple]]] = {
    "experience": _EXPERIENCE_ARRAYS,
    "observation": {"depth": ("<f4", (None, None)), "position": ("<f8", (3,))},
    "command": {"attention": ("<f4", (None,)), "goal": ("<f8", (2,))},
    "telemetry": {"position": ("<f8", (3,)), "velocity": ("<f8", (3,)), "attitude": ("<f8", (3,))},
}
# numeric fields where -1 means "none"; every other int is >= 0
_MINUS_ONE = {"mean_collision_steps", "obs_seq", "command_age", "battery"}


def encode(msg: Message) -> bytes:
    body: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": msg.kind}
    for f in fields(msg):
        value = getattr(msg, f.name)
        body[f.name] = pack_array(value) if isinstance(value, np.ndarray) else value
    return msgpack.packb(body, use_bin_type=True)


def _field(body: dict, name: str, kind: str) -> Any:
    if name not in body:
        raise ProtocolError(f"{kind}: missing field {name!r}")
    return body[name]


def _typed(value: Any, name: str, typ: type, lo: float | None = None) -> Any:
    ok = isinstance(value, typ) and not (typ in (int, float) and isinstance(value, bool))
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        raise ProtocolError(f"{name}: expected {typ.__name__}, got {type(value).__name__}")
    if typ is int and value > INT64_MAX:
        raise ProtocolError(f"{name}: {value} does not fit an int64")
    if typ is float and not np.isfinite(value):
        raise ProtocolError(f"{name}: non-finite value")
    if lo is not None and value < lo:
        raise ProtocolError(f"{name}: {value} is below {lo}")
    return value


def decode(payload: bytes | bytearray | memoryview, kind: str) -> Any:
    """Bytes off the bus -> a checked message of `kind`, or ProtocolError."""
    if kind not in MESSAGES:
        raise ValueError(f"unknown message kind {kind!r}")
    limit = _LIMITS.get(kind, MAX_MESSAGE_BYTES)
    raw = bytes(payload)
    if len(raw) > limit:
        raise ProtocolError(f"{kind}: {len(raw)} bytes, more than the {limit} allowed")
    try:
        body = msgpack.unpackb(raw, raw=False, strict_map_key=True, max_bin_len=limit, max_str_len=2 ** 16,
                               max_array_len=64, max_map_len=64, max_ext_len=0)
    except Exception as e:  # msgpack raises several types for broken input
        raise ProtocolError(f"{kind}: not msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(body, dict):
        raise ProtocolError(f"{kind}: top level is a {type(body).__name__}, not a map")
    if body.get("v") != SCHEMA_VERSION:
        raise ProtocolError(f"{kind}: schema version {body.get('v')!r}, this navctl speaks {SCHEMA_VERSION}")
    if body.get("kind") != kind:
        raise ProtocolError(f"expected a {kind} message, got kind {body.get('kind')!r}")
    cls = MESSAGES[kind]
    arrays = _ARRAYS.get(kind, {})
    values: dict[str, Any] = {}
    for f in fields(cls):
        value = _field(body, f.name, kind)
        lo = -1 if f.name in _MINUS_ONE else None
        if f.name in arrays:
            dtype, shape = arrays[f.name]
            values[f.name] = unpack_array(value, f.name, dtype, shape)
        elif f.type in ("int", int):
            values[f.name] = _typed(value, f.name, int, 0 if lo is None else lo)
        elif f.type in ("float", float):
            values[f.name] = _typed(value, f.name, float, lo)
        elif f.type == "dict":
            values[f.name] = _counts(value, f.name)
        else:
            values[f.name] = _typed(value, f.name, {"bytes": bytes, "bool": bool}.get(f.type, str))
    for name in ("actor", "incarnation", "vehicle", "pilot", "learner"):
        if name in values:
            check_name(name, values[name])
    msg = cls(**values)
    _CHECKS.get(kind, lambda m: None)(msg)
    return msg


def _counts(value: Any, name: str) -> dict[str, int]:
    if not isinstance(value, dict):
        raise ProtocolError(f"{name}: expected a map of counts")
    return {check_name(name, k): _typed(v, f"{name}.{k}", int, 0) for k, v in value.items()}


def _check_experience(m: Experience) -> None:
    n = len(m.obs_ids)
    for name in ("prev_ids", "frames", "states"):
        if len(getattr(m, name)) != n:
            raise ProtocolError(f"experience: {name} has {len(getattr(m, name))} rows, obs_ids {n}")
    if n and m.frames.shape[1] * m.frames.shape[2] > MAX_FRAME_PIXELS:
        raise ProtocolError(f"experience: frames of {m.frames.shape[1]}x{m.frames.shape[2]} are too large")
    groups = {"sub": ("sub_obs", "sub_next", "sub_policy", "action", "reward", "terminated", "truncated"),
              "master": ("master_obs", "master_next", "choice", "master_reward", "master_terminated",
                         "master_truncated", "master_steps")}
    for group, names in groups.items():
        rows = {len(getattr(m, x)) for x in names}
        if len(rows) != 1:
            raise ProtocolError(f"experience: the {group} arrays disagree in length ({sorted(rows)})")
    if np.any(np.abs(m.action) > 1.0):
        raise ProtocolError("experience: actions outside [-1, 1]")
    if np.any(m.sub_policy < 0) or np.any(m.choice < 0):
        raise ProtocolError("experience: negative sub-policy index")
    if np.any(m.master_steps < 1):
        raise ProtocolError("experience: master segments must span at least one step")
    if np.any(m.obs_ids < 0) or np.any((m.prev_ids >= m.obs_ids) | (m.prev_ids < -1)):
        raise ProtocolError("experience: ids must be >= 0 and a predecessor's id smaller (or -1)")


def _check_observation(m: Observation) -> None:
    h, w = m.depth.shape
    if h * w == 0 or h * w > MAX_FRAME_PIXELS:
        raise ProtocolError(f"observation: a depth frame of {h}x{w} pixels")
    if m.max_range <= 0 or np.any(m.depth < 0):
        raise ProtocolError("observation: depth must be >= 0 and max_range > 0")


def _check_command(m: Command) -> None:
    if m.speed < 0:
        raise ProtocolError("command: negative forward speed")
    if not 0 < m.distance_scale <= 1e4:
        raise ProtocolError(f"command: a distance scale of {m.distance_scale:g} m")


def _check_control(m: Control) -> None:
    if m.action not in CONTROL_ACTIONS:
        raise ProtocolError(f"control: unknown action {m.action!r} (known: {', '.join(CONTROL_ACTIONS)})")


def _fraction(kind: str, m: Any, *names: str) -> None:
    for name in names:
        if not 0.0 <= getattr(m, name) <= 1.0:
            raise ProtocolError(f"{kind}: {name} {getattr(m, name)} is not a fraction in [0, 1]")


def _check_stats(m: ActorStats) -> None:
    if m.role not in ("train", "eval"):
        raise ProtocolError(f"stats: role {m.role!r} is neither 'train' nor 'eval'")
    check_scene("stats", m.env)


def _check_status(m: LearnerStatus) -> None:
    _fraction("learner_status", m, "epsilon", "replay_fill")
    check_name("run", m.run)


def _check_eval(m: EvalReport) -> None:
    check_scene("eval", m.env)
    _fraction("eval", m, "success_rate", "collision_rate", "timeout_rate")
    if m.episodes < 1:
        raise ProtocolError("eval: a report of no episodes")


def _check_weights(m: Weights) -> None:
    """Tensors that lie inside their blob, and a config this navctl can build
    networks from (a learner of another navctl version may send keys this one
    does not know), of the algorithm the message names."""
    _check_safetensors(m.tensors)
    try:
        algo = TrainConfig.from_dict(json.loads(m.config)).algo.name
    except (ValueError, TypeError) as e:   # JSONDecodeError is a ValueError; TypeError: a mistyped value
        raise ProtocolError(f"weights: config is not one this navctl reads ({e})") from None
    if algo != m.algo:
        raise ProtocolError(f"weights: config trains {algo}, the message says {m.algo}")
    try:
        if m.scenes and scene_list(m.scenes) != m.scenes.split(","):
            raise ValueError("not written as scene keys")
    except ValueError as e:
        raise ProtocolError(f"weights: scenes {m.scenes[:80]!r}: {e}") from None


def _check_safetensors(data: bytes) -> None:
    """The header of a safetensors blob parses and every tensor lies inside it."""
    if len(data) < 8:
        raise ProtocolError("weights: safetensors blob shorter than its header length")
    n = int.from_bytes(data[:8], "little")
    if n > min(len(data) - 8, 16 * 2 ** 20):
        raise ProtocolError("weights: safetensors header length out of range")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ProtocolError(f"weights: safetensors header is not JSON ({e})") from None
    body = len(data) - 8 - n
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            start, end = info["data_offsets"]
        except (TypeError, KeyError, ValueError):
            raise ProtocolError(f"weights: tensor {name!r} has no data offsets") from None
        if not (isinstance(start, int) and isinstance(end, int) and 0 <= start <= end <= body):
            raise ProtocolError(f"weights: tensor {name!r} lies outside the blob")


_CHECKS: dict[str, Callable[[Any], None]] = {
    "experience": _check_experience, "weights": _check_weights, "observation": _check_observation,
    "command": _check_command, "control": _check_control, "stats": _check_stats, "learner_status": _check_status,
    "eval": _check_eval}
