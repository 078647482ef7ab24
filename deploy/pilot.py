"""The pilot: a trained policy flying a vehicle over the bus.

It subscribes to the vehicle's observations (depth frame + pose) and goals,
keeps the T-frame window, runs the master and sub-policies exactly as in
evaluation (`Acting.act("eval")`: a master choice every N decisions, the
active sub-policy's mean action), and streams commands at `rate_hz`.

Two clocks: a *decision* every `dt` seconds of observation time (the env
step the policy was trained at, so the window's frames are as far apart as
in training), and a *command* every 1/rate_hz seconds that repeats the
current decision with a new sequence number, so the bridge's deadman sees a
live pilot. An observation that is stale, malformed or non-finite, no goal,
or arrival makes the pilot publish hold (zero speed), never a guess; after a
hold the window restarts from the next good frame.

`PilotCore` is the decision logic without a bus: the pilot runs it on live
observations and `navctl deploy replay` on recorded ones.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from navctl.common.algorithm.acting import Acting
from navctl.common.algorithm.config import TrainConfig
from navctl.common.limits import within
from navctl.common.sim.envconfig import EnvConfig
from navctl.common.sim.observation import Normalisation, state_vector
from navctl.common.wire import protocol as P
from navctl.deploy.mavlink import wrap
from navctl.deploy.safety import PILOT_RATE_HZ

_ENV = EnvConfig()
GOAL_CLOCK_S = 60.0  # a goal's sequence (its sender's clock) may differ from ours by this much


@dataclass(frozen=True)
class PilotConfig:
    """The flight the policy was trained for (EnvConfig) and the stream; what
    its observations are normalised by comes with the model (Normalisation)."""

    rate_hz: float = 10.0                   # commands per second (the bridge's deadman needs > 2)
    dt: float = _ENV.dt                     # s of observation time between decisions
    speed: float = _ENV.speed               # m/s forward while flying
    yaw_rate_max_deg: float = _ENV.yaw_rate_max_deg
    arrival_radius: float = _ENV.arrival_radius
    max_obs_age: float = 0.3                # s: an older observation is stale
    window_gap: float = 1.5                 # s: a longer gap between decisions restarts the window

    def validate(self) -> None:
        """A command stream the bridge's deadman accepts (it holds after 0.5 s
        by default) and no flood."""
        within("the pilot's rate (Hz)", self.rate_hz, *PILOT_RATE_HZ)


@dataclass(frozen=True)
class Policy:
    """A model ready to fly: the acting agent, its config, the training step
    it was saved at, and the observation normalisation it was trained with."""

    agent: Acting
    cfg: TrainConfig
    step: int
    observation: Normalisation


def load_policy(path: Path, runtime: str = "torch") -> Policy:
    """A checkpoint (torch) or an exported .onnx file (onnxruntime, no torch
    import); ValueError (CheckpointError) for one that does not say how its
    observations were normalised."""
    if runtime == "onnx":
        from navctl.deploy.onnx_policy import OnnxAgent

        agent = OnnxAgent(path)
        return Policy(agent, agent.cfg, agent.step, agent.observation)
    if runtime != "torch":
        raise ValueError(f"runtime must be torch or onnx, got {runtime!r}")
    from navctl.common.algorithm import checkpoint

    observation = checkpoint.normalisation(path)
    agent = checkpoint.load_agent(path)
    return Policy(agent, agent.cfg, int(checkpoint.read_state(path)["step"]), observation)


def resize_nearest(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """A sensor's frame at the network's resolution (same field of view assumed)."""
    h, w = depth.shape
    if (h, w) == (height, width):
        return depth
    rows = (np.arange(height) * h // height)[:, None]
    cols = (np.arange(width) * w // width)[None, :]
    return depth[rows, cols]


@dataclass
class Verdict:
    """What the pilot commands now."""

    yaw_rate_deg: float = 0.0
    speed: float = 0.0
    hold: bool = True
    reason: str = "starting"
    sub_policy: int = 0
    attention: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    obs_seq: int = -1
    decision: int = 0
    fresh: bool = False


class PilotCore:
    """Observation + goal -> decision, the same online and in replay.

    The goal distance is normalised as the model was trained: by its own
    scene's size (`scene` None), by `scene`'s (the model flown in another
    simulated scene, as `navctl eval --env` flies it), or by an explicit
    `distance_scale` (a replay, with what the recorded pilot used)."""

    def __init__(self, policy: Policy, pilot: PilotConfig, scene: str | None = None,
                 distance_scale: float | None = None):
        pilot.validate()
        norm, cfg = policy.observation, policy.cfg
        if (norm.height, norm.width, norm.frames, norm.distance_input) != (cfg.height, cfg.width, cfg.net.frames,
                                                                         cfg.distance_input):
            raise ValueError(f"the model's normalisation ({norm.height}x{norm.width}, {norm.frames} frames, "
                             f"{norm.distance_input} distance) does not match its networks ({cfg.height}x{cfg.width}, "
                             f"{cfg.net.frames} frames, {cfg.distance_input} distance)")
        self.agent, self.cfg, self.p = policy.agent, cfg, pilot
        if distance_scale is None:
            self.scene, self.distance_scale = norm.scale_for(scene)
        else:
            self.scene, self.distance_scale = "given", within("distance scale (m)", distance_scale, 1e-3, 1e4)
        self.max_range, self.distance_input = norm.max_range, norm.distance_input
        self.decisions = 0
        self.window_open = False

    def observation(self, obs: P.Observation, goal: tuple[float, float]) -> dict[str, np.ndarray]:
        """A bus observation as the env's observation dict (depth in [0, 1],
        the state of navctl.common.sim.envconfig.state_vector)."""
        depth = np.where(obs.depth >= obs.max_range, self.max_range, obs.depth)
        depth = resize_nearest(np.clip(depth / self.max_range, 0.0, 1.0), self.cfg.height, self.cfg.width)
        dx, dy = goal[0] - obs.position[0], goal[1] - obs.position[1]
        beta = wrap(math.atan2(dy, dx) - obs.yaw)
        state = state_vector(math.hypot(dx, dy), wrap(obs.yaw), beta, self.distance_scale, self.distance_input)
        return {"depth": depth.astype(np.float32)[None], "state": state}

    def decide(self, obs: P.Observation, goal: tuple[float, float], fresh: bool) -> Verdict:
        """One policy step on `obs`; `fresh` restarts the window with this frame."""
        o = self.observation(obs, goal)
        if fresh or not self.window_open:
            self.agent.reset(o)
            self.window_open, fresh = True, True
        else:
            self.agent.observe(o)
        d = self.agent.act("eval")
        self.decisions += 1
        att = d.attention if d.attention is not None else np.zeros(0, np.float32)
        return Verdict(float(d.action[0]) * self.p.yaw_rate_max_deg, self.p.speed, False, "", d.sub_policy,
                       att.astype(np.float32), obs.seq, self.decisions, fresh)

    def arrived(self, obs: P.Observation, goal: tuple[float, float]) -> bool:
        return math.hypot(goal[0] - obs.position[0], goal[1] - obs.position[1]) <= self.p.arrival_radius


class Pilot:
    """PilotCore on the bus: observations and goals in, commands out."""

    def __init__(self, session, vehicle: str, core: PilotCore, step: int, goal: tuple[float, float] | None = None,
                 log: Callable[[str], None] = print):
        self.keys = P.VehicleKeys(vehicle)
        self.vehicle, self.core, self.policy_step, self.log = vehicle, core, step, log
        self.goal = goal
        self.goal_seq = -1
        self.latest: P.Observation | None = None
        self.bad_since_good = ""        # why the newest observation message was refused
        self.rejections = P.Rejections(lambda m: log(f"pilot: {m}"))
        self.wake = threading.Condition()
        self.verdict = Verdict()
        self.last_decision_stamp = -math.inf
        self.seq = 0
        self.sent = 0
        self._last_sent = -math.inf
        self.incarnation = f"p{time.time_ns() % 10 ** 12:x}"
        self._pub = P.publisher(session, self.keys.command)
        self._subs = [session.declare_subscriber(self.keys.obs, self._on_obs),
                      session.declare_subscriber(self.keys.goal, self._on_goal)]

    # callbacks: decode, check, hand over
    def _on_obs(self, sample) -> None:
        try:
            obs = P.decode_sample(sample, self.keys.obs)
            if obs.vehicle != self.vehicle:
                raise P.ProtocolError(f"observation of vehicle {obs.vehicle!r}")
            # ordered by stamp, not seq: a restarted sensor counts from 0 again
            if self.latest is not None and obs.stamp <= self.latest.stamp:
                raise P.ProtocolError(f"observation {obs.seq} is not newer than observation {self.latest.seq}")
        except P.ProtocolError as e:
            self.rejections.add(e)
            with self.wake:
                self.bad_since_good = "bad-observation"
                self.wake.notify()
            return
        with self.wake:
            self.latest, self.bad_since_good = obs, ""
            self.wake.notify()

    def _on_goal(self, sample) -> None:
        try:
            g = P.decode_sample(sample, self.keys.goal)
            if g.vehicle != self.vehicle or g.seq <= self.goal_seq:
                raise P.ProtocolError(f"goal {g.seq} of {g.vehicle!r} is not a new goal for {self.vehicle!r}")
            # the seq is the sender's clock (ns): a far-future one would make every later goal "old"
            if abs(g.seq / 1e9 - time.time()) > GOAL_CLOCK_S or max(abs(g.x), abs(g.y)) > 10_000:
                raise P.ProtocolError(f"goal {g.seq} at ({g.x:g}, {g.y:g}): off this clock or beyond 10 km")
        except P.ProtocolError as e:
            self.rejections.add(e)
            return
        with self.wake:
            self.goal, self.goal_seq = (g.x, g.y), g.seq
            self.log(f"pilot: new goal ({g.x:.2f}, {g.y:.2f})")
            self.wake.notify()

    def _hold_reason(self, obs: P.Observation | None, now: float) -> str:
        if self.goal is None:
            return "no-goal"
        if self.bad_since_good:
            return self.bad_since_good
        if obs is None:
            return "no-observation"
        if now - obs.stamp > self.core.p.max_obs_age:
            return "stale-observation"
        if self.core.arrived(obs, self.goal):
            return "arrived"
        return ""

    def step(self, now: float) -> bool:
        """Decide if a decision is due, then publish one command if a new
        decision was made or the stream period has passed; True if sent."""
        with self.wake:
            obs, goal = self.latest, self.goal
            reason = self._hold_reason(obs, now)
        v = self.verdict
        decided = False
        if reason:
            if not v.hold or v.reason != reason:
                self.log(f"pilot: hold ({reason})")
            self.verdict = Verdict(reason=reason, decision=v.decision, obs_seq=-1)
        elif v.hold or obs.stamp - self.last_decision_stamp >= self.core.p.dt - 0.5 / self.core.p.rate_hz:
            gap = obs.stamp - self.last_decision_stamp > self.core.p.window_gap
            self.verdict = self.core.decide(obs, goal, fresh=v.hold or gap)
            self.last_decision_stamp = obs.stamp
            decided = True
        if decided or now - self._last_sent >= 1.0 / self.core.p.rate_hz:
            self._publish(now)
            return True
        return False

    def _publish(self, now: float) -> None:
        v = self.verdict
        msg = P.Command(self.vehicle, self.incarnation, self.seq, time.time(), v.yaw_rate_deg, v.speed, v.hold, v.reason,
                        self.policy_step, v.sub_policy, v.attention, v.obs_seq, v.decision, v.fresh,
                        np.array(self.goal if self.goal is not None else (0.0, 0.0), np.float64),
                        self.core.distance_scale)
        self._pub.put(P.encode(msg))
        self.seq += 1
        self.sent += 1
        self._last_sent = now

    def run(self, stop: threading.Event) -> None:
        """Until `stop`: wake on each observation or at the stream period."""
        period = 1.0 / self.core.p.rate_hz
        while not stop.is_set():
            self.step(time.time())
            with self.wake:
                self.wake.wait(timeout=max(0.0, self._last_sent + period - time.time()))
        self.verdict = Verdict(reason="pilot-stopped", decision=self.verdict.decision)
        self._publish(time.time())  # a last hold: the bridge need not wait for its deadman

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._pub.undeclare()
