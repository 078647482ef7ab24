"""The flight recorder: every vehicle message on the bus into an MCAP file
that Foxglove opens, and the offline replay of a pilot on what was recorded.

Channels (JSON messages with JSON schemas, MCAP's well-known encodings):
`/<vehicle>/depth` is a `foxglove.RawImage` (32FC1, metres) so the camera
shows as an image; `/<vehicle>/observation` carries the rest of each
observation (pose, range) and shares the depth frame's MCAP `sequence`
(the observation's seq) and publish time (its stamp); `/<vehicle>/command`, `/control`, `/goal`,
`/telemetry` and `/bridge` are the decoded messages; `/<vehicle>/pose`,
`/path` and `/goal_pose` are the vehicle's pose, the path it flew and its
goal in Foxglove's own schemas, for the 3D panel; `/<vehicle>/rejected`
records what failed to decode and why. Floats survive JSON exactly, so a
replay sees the very numbers the pilot saw.

A recorder that dies without closing its file (a kill, a power cut: the
flights worth reading most) loses only the chunk it was filling, at most
`CHUNK_BYTES` of messages; the reader takes every complete message of such
a file, which has no summary, and says where it was cut.
"""

from __future__ import annotations

import base64
import json
import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from navctl.common.wire import protocol as P

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
RAW_IMAGE_SCHEMA = {
    "type": "object", "title": "foxglove.RawImage",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
                   "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
                   "data": {"type": "string", "contentEncoding": "base64"}}}
_XYZ = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_POSE = {"type": "object", "properties": {"position": _XYZ, "orientation": {
    "type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}}
POSE_SCHEMA = {"type": "object", "title": "foxglove.PoseInFrame",
               "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}}
PATH_SCHEMA = {"type": "object", "title": "foxglove.PosesInFrame",
               "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                              "poses": {"type": "array", "items": _POSE}}}
CHUNK_BYTES = 64 * 1024   # about five 36x64 observations (MCAP's default, 1 MiB: some 80, 8 s at 10 Hz)
_JSON_TYPES = {"int": "integer", "float": "number", "str": "string", "bool": "boolean", "dict": "object",
               "np.ndarray": "array"}


def _schema(cls: type, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    props = {f.name: {"type": _JSON_TYPES[str(f.type)]} for f in fields(cls) if f.name not in skip}
    return {"type": "object", "title": f"navctl.{cls.__name__}", "properties": props}


def _jsonable(msg: Any, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    return {f.name: (v.tolist() if isinstance(v := getattr(msg, f.name), np.ndarray) else v)
            for f in fields(msg) if f.name not in skip}


def _ns(t: float) -> int:
    return int(t * 1e9)


TOPICS = ("observation", "command", "control", "goal", "telemetry", "bridge_state")   # the kinds subscribed to


def channels(vehicle: str) -> dict[str, tuple[str, dict[str, Any]]]:
    """Channel kind -> (topic, JSON schema): one vehicle's channels, the same
    in a recording and on the live Foxglove server."""
    base = f"/{vehicle}"
    out = {"depth": (f"{base}/depth", RAW_IMAGE_SCHEMA),
           "observation": (f"{base}/observation", _schema(P.Observation, ("depth",))),
           "pose": (f"{base}/pose", POSE_SCHEMA), "path": (f"{base}/path", PATH_SCHEMA),
           "goal_pose": (f"{base}/goal_pose", POSE_SCHEMA),
           "rejected": (f"{base}/rejected", {"type": "object", "title": "navctl.Rejected", "properties": {
               "kind": {"type": "string"}, "error": {"type": "string"}, "size": {"type": "integer"}}})}
    for kind in TOPICS[1:]:
        out[kind] = (f"{base}/{'bridge' if kind == 'bridge_state' else kind}", _schema(P.MESSAGES[kind]))
    return out


class Documents:
    """One vehicle's messages as the documents of its channels, each as
    (channel kind, JSON document, stamp in ns, sequence): an observation is
    its depth frame as a `foxglove.RawImage`, the rest of it, and the
    vehicle's pose; a goal, and a command's goal it steers for, are a pose; and
    once a second of flight the path flown so far. Foxglove's 3D panel draws
    the poses and the path in the `world` frame (ENU, metres). Holds the path,
    so one per recording or live server; a sensor that restarts (its seq
    counts from 0 again) starts a new path."""

    PATH_EVERY_S = 1.0     # a path document per second of flight, not per frame
    PATH_STEP_M = 0.25     # a pose on the path per quarter metre flown
    PATH_POSES = 2000      # the last 500 m

    def __init__(self):
        self.path: deque[dict[str, Any]] = deque(maxlen=self.PATH_POSES)
        self.last_seq, self.next_path_ns = -1, 0

    def __call__(self, kind: str, msg: Any) -> list[tuple[str, dict[str, Any], int, int]]:
        stamp = _ns(msg.stamp)
        if kind == "observation":
            return self._observation(msg, stamp)
        seq = getattr(msg, "seq", 0) % 2 ** 32
        out = [(kind, _jsonable(msg), stamp, seq)]
        goal = ((msg.x, msg.y) if kind == "goal" else
                (msg.goal[0], msg.goal[1]) if kind == "command" and msg.reason != "no-goal" else None)
        if goal is not None:   # a goal given, or the one a command steers for
            out.append(("goal_pose", _pose_in_frame(stamp, float(goal[0]), float(goal[1]), 0.0, 0.0), stamp, seq))
        return out

    def _observation(self, msg: P.Observation, stamp: int) -> list[tuple[str, dict[str, Any], int, int]]:
        h, w = msg.depth.shape
        image = {"timestamp": _time(stamp), "frame_id": "camera", "width": w, "height": h, "encoding": "32FC1",
                 "step": 4 * w, "data": base64.b64encode(msg.depth.astype("<f4").tobytes()).decode()}
        x, y, z = (float(v) for v in msg.position)
        pose = _pose_in_frame(stamp, x, y, z, float(msg.yaw))
        out = [("depth", image, stamp, msg.seq), ("observation", _jsonable(msg, ("depth",)), stamp, msg.seq),
               ("pose", pose, stamp, msg.seq)]
        if msg.seq < self.last_seq:
            self.path.clear()
            self.next_path_ns = 0
        self.last_seq = msg.seq
        if not self.path or _distance(self.path[-1], pose["pose"]) >= self.PATH_STEP_M:
            self.path.append(pose["pose"])
        if stamp >= self.next_path_ns:
            self.next_path_ns = stamp + int(self.PATH_EVERY_S * 1e9)
            out.append(("path", {"timestamp": _time(stamp), "frame_id": "world", "poses": list(self.path)},
                        stamp, msg.seq))
        return out


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 10 ** 9, "nsec": ns % 10 ** 9}


def _pose_in_frame(ns: int, x: float, y: float, z: float, yaw: float) -> dict[str, Any]:
    """A `foxglove.PoseInFrame`: heading `yaw` (rad, ENU) as a quaternion about z."""
    return {"timestamp": _time(ns), "frame_id": "world",
            "pose": {"position": {"x": x, "y": y, "z": z},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}}


def _distance(a: dict[str, Any], b: dict[str, Any]) -> float:
    return math.dist([a["position"][k] for k in "xyz"], [b["position"][k] for k in "xyz"])


def refusal(kind: str, error: Exception, size: int) -> dict[str, Any]:
    return {"kind": kind, "error": str(error), "size": size}


class Recorder:
    """Subscribes to one vehicle's keys and writes MCAP until `close`."""

    def __init__(self, session, vehicle: str, out: Path, log: Callable[[str], None] = print):
        from mcap.writer import Writer

        self.vehicle, self.log = vehicle, log
        self.keys = P.VehicleKeys(vehicle)
        out.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(out, "wb")
        self.writer = Writer(self._file, chunk_size=CHUNK_BYTES)
        self.writer.start(profile="", library="navctl")
        self.lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.documents = Documents()
        for kind, (topic, schema) in channels(vehicle).items():
            sid = self.writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self.channels[kind] = self.writer.register_channel(topic, "json", sid)
        keys = self.keys.all()
        self._subs = [session.declare_subscriber(keys[k], lambda s, k=k: self._on(k, s)) for k in TOPICS]

    def _write(self, kind: str, doc: dict, log_ns: int, pub_ns: int, sequence: int = 0) -> None:
        self.writer.add_message(self.channels[kind], log_ns, json.dumps(doc).encode(), pub_ns, sequence)
        self._file.flush()   # a finished chunk reaches the OS now, not when Python's buffer fills
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def _on(self, kind: str, sample) -> None:
        now = _ns(time.time())
        payload = sample.payload.to_bytes()
        try:
            msg = P.decode(payload, kind)
        except P.ProtocolError as e:
            with self.lock:
                self._write("rejected", refusal(kind, e, len(payload)), now, now)
            return
        with self.lock:
            for channel, doc, stamp, sequence in self.documents(kind, msg):
                self._write(channel, doc, now, stamp, sequence)

    def close(self) -> dict[str, int]:
        for s in self._subs:
            s.undeclare()
        with self.lock:
            self.writer.finish()
            self._file.close()
        return dict(self.counts)


# ---------------------------------------------------------------------------
# reading back


def read_flight(path: Path) -> tuple[dict[str, list], str]:
    """Messages of a recorded flight by kind, as navctl messages (observations
    rejoined with their depth frames; rejected ones as dicts), and "" or how
    the file ends early (a recorder that died: every complete message before
    the cut is read). ValueError naming the file for one that is no flight
    record at all or whose messages are not navctl's."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    docs: dict[str, list[tuple[int, int, bytes]]] = {}
    cut = ""
    with open(path, "rb") as f:
        try:   # in file order (log_time_order would read the whole file before the first message)
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                docs.setdefault(channel.topic.rsplit("/", 1)[-1], []).append(
                    (message.sequence, message.publish_time, message.data))
        except (McapError, struct.error, ValueError) as e:   # ValueError: a damaged compressed chunk
            if not docs:
                raise ValueError(f"{path} is not an MCAP flight record ({type(e).__name__}: {e})") from None
            cut = f"cut short after {sum(map(len, docs.values()))} messages ({type(e).__name__}: {e})"
    try:
        return _decode_flight(docs), cut
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path} holds messages that are not navctl's ({type(e).__name__}: {e})") from None


def _decode_flight(raw: dict[str, list[tuple[int, int, bytes]]]) -> dict[str, list]:
    docs = {kind: [((seq, stamp), json.loads(data)) for seq, stamp, data in items] for kind, items in raw.items()}
    # a frame and its observation share seq and stamp; the seq alone repeats
    # when the sensor restarts (it counts from 0 again) within one recording
    depth = {key: doc for key, doc in docs.get("depth", [])}
    out: dict[str, list] = {"rejected": [d for _, d in docs.get("rejected", [])]}
    for kind in TOPICS:
        name = "bridge" if kind == "bridge_state" else kind
        cls = P.MESSAGES[kind]
        arrays = {f.name for f in fields(cls) if str(f.type) == "np.ndarray"}
        msgs = []
        for key, doc in docs.get(name, []):
            if kind == "observation":
                img = depth[key]
                doc["depth"] = np.frombuffer(base64.b64decode(img["data"]), "<f4").reshape(img["height"],
                                                                                           img["width"])
            for a in arrays - {"depth"}:
                doc[a] = np.asarray(doc[a], "<f4" if a == "attention" else "<f8")
            msgs.append(cls(**doc))
        out[kind] = msgs
    return out


@dataclass
class ReplayReport:
    decisions: int = 0          # recorded policy decisions
    compared: int = 0
    missing_observations: int = 0
    differing: int = 0          # decisions whose yaw rate or sub-policy differ
    max_yaw_rate_diff_deg: float = 0.0
    examples: list[dict] = field(default_factory=list)   # the first 20 that differ
    cut: str = ""               # how the file ends early ("": it was closed)

    @property
    def identical(self) -> bool:
        return self.compared == self.decisions and self.differing == 0


def replay(path: Path, policy, scene: str | None = None, tolerance_deg: float = 1e-3) -> ReplayReport:
    """Re-run `policy` (navctl.deploy.pilot.Policy) on the observations each
    recorded decision used, with the recorded goal, window restarts and goal
    distance normalisation (or `scene`'s, where given), and compare."""
    from navctl.deploy.pilot import PilotConfig, PilotCore

    flight, cut = read_flight(path)
    core = None
    obs: dict[int, list[P.Observation]] = {}   # by seq: a restarted sensor repeats them
    for o in flight["observation"]:
        obs.setdefault(o.seq, []).append(o)
    report = ReplayReport(cut=cut)
    last = 0
    for c in flight["command"]:
        if c.hold or c.decision == last:
            continue
        last = c.decision
        report.decisions += 1
        # the pilot flies only on observations fresher than max_obs_age by its
        # clock, so the one a decision used is the nearest in time of its seq
        o = min(obs.get(c.obs_seq, ()), key=lambda o: abs(o.stamp - c.stamp), default=None)
        if o is None:
            report.missing_observations += 1
            continue
        if core is None:
            core = PilotCore(policy, PilotConfig(), scene, None if scene else c.distance_scale)
        elif scene is None:
            core.distance_scale = c.distance_scale
        v = core.decide(o, (float(c.goal[0]), float(c.goal[1])), fresh=c.fresh)
        report.compared += 1
        diff = abs(v.yaw_rate_deg - c.yaw_rate_deg)
        report.max_yaw_rate_diff_deg = max(report.max_yaw_rate_diff_deg, diff)
        if diff > tolerance_deg or v.sub_policy != c.sub_policy:
            report.differing += 1
            if len(report.examples) < 20:
                report.examples.append({"decision": c.decision, "obs_seq": c.obs_seq,
                                         "recorded": [c.yaw_rate_deg, c.sub_policy],
                                         "replayed": [v.yaw_rate_deg, v.sub_policy]})
    return report
