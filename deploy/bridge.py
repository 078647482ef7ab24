"""The vehicle bridge (on the companion computer): pilot commands from the bus
become MAVLink setpoints, behind a safety layer.

- Every valid command becomes SET_POSITION_TARGET_LOCAL_NED in
  MAV_FRAME_BODY_NED with the velocity + yaw-rate mask; setpoints stream at
  `setpoint_hz` whatever the commands do (PX4 leaves offboard when they stop
  for COM_OF_LOSS_T, ArduPilot's guided velocity times out after ~3 s), with a
  heartbeat once a second.
- States: `hold` (zero-velocity setpoints), `active` (the pilot's commands)
  and `failsafe` (a LOITER or LAND mode request was sent). The bridge starts
  in hold; only a ground `resume` makes it active. In active, no valid command
  for `deadman_s`, or leaving the geofence, falls back to hold, and after
  `failsafe_after_s` more to failsafe; a resumed command stream changes
  nothing until the ground says `resume` again.
- Commands are refused and counted when malformed, of another schema version,
  non-finite, for another vehicle, out of order, replayed, more than
  `SEQ_WINDOW` ahead of their pilot's sequence (refused, never adopted),
  older than `max_command_age_s` or from the future, from a retired pilot,
  or from a pilot other than the one flying without the ground station's
  `handover` first (the first pilot heard is adopted; a new one takes over
  only with consent); accepted ones are clamped to +-max_yaw_rate_deg and
  [0, max_speed].
- Arming, mode changes, hold, resume, land, kill and handover come only from
  control messages on the control key (the ground station), never from the
  pilot; their sequence is the sender's clock in nanoseconds and must lie
  within `max_control_age_s` of the bridge's (a far-future one would make
  every later order a replay).
- Telemetry from MAVLink (position, velocity, attitude, mode, armed, battery)
  and the bridge's state (command age, state, rejects, events) go to the bus.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from navctl.common.limits import within
from navctl.common.wire import protocol as P
from navctl.deploy import mavlink as M
from navctl.deploy.safety import BRIDGE_LIMITS

SEQ_WINDOW = 10_000  # commands a pilot's sequence may skip at once (17 min at 10 Hz)


@dataclass(frozen=True)
class BridgeConfig:
    deadman_s: float = 0.5           # no valid command this long (while active) -> hold
    failsafe_after_s: float = 3.0    # in a deadman/fence hold this long -> failsafe mode request
    failsafe_mode: str = "loiter"    # "loiter" or "land"
    setpoint_hz: float = 20.0
    max_yaw_rate_deg: float = 60.0
    max_speed: float = 1.0           # m/s
    max_command_age_s: float = 0.3
    max_clock_skew_s: float = 0.1    # a command this far in the future is refused
    max_control_age_s: float = 2.0
    fence_radius: float = 50.0       # m around the fence centre (home = first position fix)
    fence_max_alt: float = 10.0      # m above home
    autopilot: str = "auto"          # px4, ardupilot, or auto: from the autopilot's heartbeat
    telemetry_hz: float = 5.0
    system: int = 1                  # MAVLink ids: the vehicle's system, the onboard-computer component
    component: int = 191

    def validate(self) -> None:
        """Every limit finite and inside its hard range (`BRIDGE_LIMITS`): no flag can
        switch the deadman, the clamps or the fence off."""
        if self.failsafe_mode not in ("loiter", "land"):
            raise ValueError(f"failsafe mode must be loiter or land, got {self.failsafe_mode!r}")
        if self.autopilot not in ("auto", *M.DIALECTS):
            raise ValueError(f"autopilot must be auto, px4 or ardupilot, got {self.autopilot!r}")
        for name, (lo, hi, lo_open) in BRIDGE_LIMITS.items():
            within(name, getattr(self, name), lo, hi, lo_open)


class Bridge:
    """One vehicle's bridge: `run` until stopped; `tick` and `handle` are the
    steps (tests drive them directly)."""

    def __init__(self, session, vehicle: str, link, cfg: BridgeConfig = BridgeConfig(),
                 log: Callable[[str], None] = print):
        cfg.validate()
        self.keys = P.VehicleKeys(vehicle)
        self.vehicle, self.link, self.cfg, self.log = vehicle, link, cfg, log
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=1024)
        self.rejects: Counter[str] = Counter()
        self.rejections = P.Rejections(lambda m: log(f"bridge: {m}"))
        self.state, self.hold_reason, self.hold_since = "hold", "start", time.time()
        self.failsafe_armed = False          # this hold ends in a mode request
        self.mode_request = ""
        self.command: P.Command | None = None
        self.last_valid = -math.inf          # local time of the last valid command
        self.pilot, self.last_seq, self.recent = "", -1, deque(maxlen=512)
        self.retired: set[str] = set()
        self.handover = False                # the ground station lets a new pilot take over
        self.last_control = 0
        self.clamped = 0
        self.setpoints = 0
        self.t0 = time.time()
        self.next_heartbeat = self.next_telemetry = self.next_status = 0.0
        # telemetry (ENU)
        self.dialect: M.Dialect | None = M.DIALECTS.get(cfg.autopilot)
        self.target = (1, 1)
        self.position = self.velocity = self.attitude = None
        self.home: np.ndarray | None = None
        self.mode, self.armed, self.battery = "unknown", False, -1.0
        self._pubs = {t.kind: P.publisher(session, t) for t in (self.keys.telemetry, self.keys.bridge)}
        self._subs = [session.declare_subscriber(self.keys.command, lambda s: self._enqueue("command", s)),
                      session.declare_subscriber(self.keys.control, lambda s: self._enqueue("control", s))]

    def _enqueue(self, kind: str, sample) -> None:
        try:
            self.inbox.put_nowait((kind, sample.payload.to_bytes()))
        except queue.Full:
            self.rejects["overflow"] += 1

    # -- incoming bus messages ----------------------------------------------

    def _refuse(self, reason: str, error: Exception | str) -> None:
        self.rejects[reason] += 1
        self.rejections.add(error if isinstance(error, Exception) else P.ProtocolError(error))

    def handle(self, kind: str, payload: bytes, now: float) -> bool:
        """A command or control message; True if accepted."""
        try:
            msg = P.decode(payload, kind)
        except P.ProtocolError as e:
            self._refuse(reason_of(kind, e), e)
            return False
        if msg.vehicle != self.vehicle:
            self._refuse("vehicle", f"{kind} for vehicle {msg.vehicle!r}")
            return False
        return self._command(msg, now) if kind == "command" else self._control(msg, now)

    def _command(self, c: P.Command, now: float) -> bool:
        if c.pilot in self.retired:
            self._refuse("retired-pilot", f"command from retired pilot {c.pilot}")
            return False
        if c.pilot == self.pilot and (c.pilot, c.seq) in self.recent:
            self._refuse("replay", f"command {c.seq} seen before")
            return False
        if c.pilot == self.pilot and c.seq <= self.last_seq:
            self._refuse("out-of-order", f"command {c.seq} after {self.last_seq}")
            return False
        if c.pilot == self.pilot and c.seq > self.last_seq + SEQ_WINDOW:
            self._refuse("seq-jump", f"command {c.seq} leaps from {self.last_seq}")
            return False
        if self.pilot and c.pilot != self.pilot and not self.handover:
            self._refuse("other-pilot", f"pilot {c.pilot} without a handover from the ground (flying: {self.pilot})")
            return False
        if now - c.stamp > self.cfg.max_command_age_s:
            self._refuse("stale", f"command {now - c.stamp:.3f} s old")
            return False
        if c.stamp - now > self.cfg.max_clock_skew_s:
            self._refuse("future", f"command stamped {c.stamp - now:.3f} s ahead")
            return False
        if c.pilot != self.pilot:
            if self.pilot:
                self.retired.add(self.pilot)
                self._event(f"new-pilot {c.pilot}")
            self.pilot, self.handover = c.pilot, False
        self.last_seq = c.seq
        self.recent.append((c.pilot, c.seq))
        self.command, self.last_valid = c, now
        if self.state == "active":
            self._send_setpoint(now)  # at once: a new command should not wait for the next tick
        return True

    def _control(self, c: P.Control, now: float) -> bool:
        if c.seq <= self.last_control:
            self._refuse("control-replay", f"control seq {c.seq} not after {self.last_control}")
            return False
        if abs(now - c.stamp) > self.cfg.max_control_age_s or abs(now - c.seq / 1e9) > self.cfg.max_control_age_s:
            self._refuse("control-stale", f"control {now - c.stamp:.1f} s (seq {now - c.seq / 1e9:.3g} s) off "
                                          "the bridge's clock")
            return False
        self.last_control = c.seq
        a = c.action
        self._event(f"control {a}")
        if a in ("arm", "disarm", "kill"):
            self._send_command(M.mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if a == "arm" else 0.0,
                               float(M.FORCE_DISARM) if a == "kill" else 0.0)
            if a == "kill":
                self._to_hold("kill", failsafe=False, now=now)
        elif a == "offboard":
            self._request_mode("offboard")
        elif a == "hold":
            self._to_hold("ground", failsafe=False, now=now)
        elif a == "resume":
            self.state, self.hold_reason, self.failsafe_armed = "active", "", False
            self._event("active")
        elif a == "land":
            self._request_mode("land")
            self.state, self.hold_reason = "failsafe", "land"
        elif a == "handover":
            self.handover = True  # the next new pilot's first valid command takes over
        return True

    # -- the safety state machine -------------------------------------------

    def _to_hold(self, reason: str, failsafe: bool, now: float) -> None:
        self.state, self.hold_reason, self.hold_since, self.failsafe_armed = "hold", reason, now, failsafe
        self._event(f"hold {reason}")

    def _fence_breached(self) -> str:
        if self.position is None or self.home is None:
            return ""
        d = float(np.hypot(*(self.position[:2] - self.home[:2])))
        if d > self.cfg.fence_radius:
            return f"fence: {d:.1f} m from home (radius {self.cfg.fence_radius:g} m)"
        if self.position[2] - self.home[2] > self.cfg.fence_max_alt:
            return f"fence: {self.position[2] - self.home[2]:.1f} m above home"
        return ""

    def tick(self, now: float) -> None:
        """Read MAVLink, apply deadman / fence / failsafe, stream one setpoint,
        and the periodic heartbeat, telemetry and state reports."""
        self._read_mavlink()
        if self.state == "active":
            if now - self.last_valid > self.cfg.deadman_s:
                self._to_hold("deadman", failsafe=True, now=now)
            elif breach := self._fence_breached():
                self.log(f"bridge: {breach}")
                self._to_hold("fence", failsafe=True, now=now)
        if self.state == "hold" and self.failsafe_armed and now - self.hold_since >= self.cfg.failsafe_after_s:
            self._request_mode(self.cfg.failsafe_mode)
            self.state, self.failsafe_armed = "failsafe", False
        self._send_setpoint(now)
        if now >= self.next_heartbeat:
            self.link.mav.heartbeat_send(M.mav.MAV_TYPE_ONBOARD_CONTROLLER, M.mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                         M.mav.MAV_STATE_ACTIVE)
            self.next_heartbeat = now + 1.0
        if now >= self.next_telemetry:
            self._publish_telemetry(now)
            self.next_telemetry = now + 1.0 / self.cfg.telemetry_hz
        if now >= self.next_status:
            self._publish_state(now, "")
            self.next_status = now + 1.0

    def setpoint(self) -> tuple[float, float]:
        """(forward speed m/s, yaw rate deg/s ENU) the bridge commands now."""
        c = self.command
        if self.state != "active" or c is None or c.hold:
            return 0.0, 0.0
        speed = min(max(c.speed, 0.0), self.cfg.max_speed)
        rate = min(max(c.yaw_rate_deg, -self.cfg.max_yaw_rate_deg), self.cfg.max_yaw_rate_deg)
        return speed, rate

    def _send_setpoint(self, now: float) -> None:
        speed, rate = self.setpoint()
        c = self.command
        if self.state == "active" and c is not None and not c.hold and (speed, rate) != (c.speed, c.yaw_rate_deg):
            self.clamped += 1
        # body NED: x forward; a positive yaw rate turns right, ENU's positive turns left
        self.link.mav.set_position_target_local_ned_send(
            int((now - self.t0) * 1000) & 0xFFFFFFFF, *self.target, M.BODY_NED, M.VELOCITY_YAW_RATE,
            0.0, 0.0, 0.0, speed, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -math.radians(rate))
        self.setpoints += 1

    # -- MAVLink ------------------------------------------------------------

    def _dialect(self) -> M.Dialect:
        if self.dialect is None:
            self.log("bridge: no autopilot heartbeat yet; using PX4 conventions")
            return M.DIALECTS["px4"]
        return self.dialect

    def _request_mode(self, mode: str) -> None:
        d = self._dialect()
        self.mode_request = d.modes[mode]
        self._send_command(M.mav.MAV_CMD_DO_SET_MODE, *d.set_mode_params(mode))
        self._event(f"mode-request {self.mode_request}")

    def _send_command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.link.mav.command_long_send(*self.target, command, 0, *p)

    def _read_mavlink(self) -> None:
        while (m := self.link.recv_match(blocking=False)) is not None:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.autopilot != M.mav.MAV_AUTOPILOT_INVALID:
                if self.cfg.autopilot == "auto" and self.dialect is None:
                    self.dialect = M.dialect_of(m.autopilot) or M.DIALECTS["px4"]
                    self.log(f"bridge: autopilot speaks {self.dialect.name}")
                self.target = (m.get_srcSystem(), m.get_srcComponent())
                self.armed = bool(m.base_mode & M.mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = self._dialect().mode_name(m.custom_mode)
            elif kind == "LOCAL_POSITION_NED":
                self.position = M.ned_to_enu((m.x, m.y, m.z))
                self.velocity = M.ned_to_enu((m.vx, m.vy, m.vz))
                if self.home is None:
                    self.home = self.position.copy()
            elif kind == "ATTITUDE":
                self.attitude = np.array([m.roll, m.pitch, M.yaw_ned_to_enu(m.yaw)])
            elif kind == "SYS_STATUS":
                self.battery = -1.0 if m.battery_remaining < 0 else m.battery_remaining / 100.0
            elif kind == "COMMAND_ACK":
                self._event(f"ack {m.command} result {m.result}")

    # -- reports --------------------------------------------------------------

    def _publish_telemetry(self, now: float) -> None:
        zero = np.zeros(3)
        t = P.Telemetry(self.vehicle, now, zero if self.position is None else self.position,
                        zero if self.velocity is None else self.velocity,
                        zero if self.attitude is None else self.attitude, self.mode, self.armed, self.battery,
                        self.dialect.name if self.dialect else "unknown")
        self._pubs["telemetry"].put(P.encode(t))

    def _publish_state(self, now: float, event: str) -> None:
        age = -1.0 if self.last_valid == -math.inf else now - self.last_valid
        s = P.BridgeState(self.vehicle, now, self.state, event, age, self.setpoints, sum(self.rejects.values()),
                          dict(self.rejects), self.mode_request)
        self._pubs["bridge_state"].put(P.encode(s))

    def _event(self, event: str) -> None:
        self.log(f"bridge: {event}")
        self._publish_state(time.time(), event)

    # -- the loop -------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.cfg.setpoint_hz
        next_tick = time.time()
        while not stop.is_set():
            try:
                kind, payload = self.inbox.get(timeout=max(0.0, next_tick - time.time()))
                self.handle(kind, payload, time.time())
            except queue.Empty:
                pass
            now = time.time()
            if now >= next_tick:
                self.tick(now)
                next_tick = max(next_tick + period, now + 0.2 * period)
        self._to_hold("bridge-stopped", failsafe=False, now=time.time())
        self._send_setpoint(time.time())

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for p in self._pubs.values():
            p.undeclare()


def reason_of(kind: str, error: P.ProtocolError) -> str:
    """The reject counter a decoding error goes to."""
    text = str(error)
    reason = next((r for r, marker in (("version", "schema version"), ("non-finite", "non-finite"),
                                       ("oversized", "more than the")) if marker in text), "malformed")
    return reason if kind == "command" else f"control-{reason}"
