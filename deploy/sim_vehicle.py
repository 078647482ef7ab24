"""A simulated vehicle that looks like a real one from the bus: a pybullet
scene, the env's kinematics (forward speed and yaw rate through the same
first-order lag) integrated in real time, its depth camera and pose published
as observations.

It takes its velocity and yaw rate from one of two inputs:
- `BusInput`: the pilot's commands straight from the bus (no bridge);
- `MavlinkAutopilot`: a small MAVLink autopilot (PX4 or ArduPilot
  conventions): heartbeat, arming, mode changes, body-frame velocity +
  yaw-rate setpoints obeyed only when armed in OFFBOARD / GUIDED, streams
  LOCAL_POSITION_NED, ATTITUDE and SYS_STATUS, and holds when setpoints stop
  (then falls back to LOITER, as PX4's offboard-loss failsafe does).

Simplifications: the airframe starts hovering at the scene's flight
altitude (no take-off), stays level, and LAND descends at 0.5 m/s and
disarms on the ground.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from navctl.common.sim.env import UAVNavEnv, fly
from navctl.common.wire import protocol as P
from navctl.deploy import mavlink as M

LAND_SPEED = 0.5   # m/s
SPEED_TAU = 0.3    # s, first-order lag of the forward speed


@dataclass
class Setpoint:
    speed: float = 0.0       # m/s forward
    yaw_rate: float = 0.0    # rad/s, ENU (+ = left)
    climb: float = 0.0       # m/s up


class BusInput:
    """The pilot's commands from the bus, checked (schema, vehicle, order,
    age) and dropped to a stop when none arrived for `deadman_s`."""

    def __init__(self, session, vehicle: str, deadman_s: float = 0.5, max_age_s: float = 0.3,
                 log: Callable[[str], None] = print):
        self.vehicle, self.deadman_s, self.max_age_s = vehicle, deadman_s, max_age_s
        self.latest: P.Command | None = None
        self.received = -math.inf
        self.rejections = P.Rejections(lambda m: log(f"sim-vehicle: {m}"))
        self.topic = P.VehicleKeys(vehicle).command
        self._sub = session.declare_subscriber(self.topic, self._on_command)

    def _on_command(self, sample) -> None:
        try:
            c = P.decode_sample(sample, self.topic)
            last = self.latest
            if c.vehicle != self.vehicle or (last and last.pilot == c.pilot and c.seq <= last.seq):
                raise P.ProtocolError(f"command {c.seq} of {c.vehicle!r} out of order or not ours")
            if time.time() - c.stamp > self.max_age_s:
                raise P.ProtocolError("stale command")
        except P.ProtocolError as e:
            self.rejections.add(e)
            return
        self.latest, self.received = c, time.time()

    def setpoint(self, now: float, on_ground: bool) -> Setpoint:
        c = self.latest
        if c is None or c.hold or now - self.received > self.deadman_s:
            return Setpoint()
        return Setpoint(max(0.0, c.speed), math.radians(c.yaw_rate_deg))

    def report(self, now: float, sim: "SimVehicle") -> None:
        """Nothing to report: without MAVLink the bus carries no telemetry."""

    def close(self) -> None:
        self._sub.undeclare()


class MavlinkAutopilot:
    """The autopilot end of a MAVLink link (system 1, component 1)."""

    def __init__(self, link, dialect: M.Dialect, loss_s: float = 0.5, failsafe_after_s: float = 2.0,
                 log: Callable[[str], None] = print):
        self.link, self.dialect, self.loss_s, self.failsafe_after_s, self.log = link, dialect, loss_s, \
            failsafe_after_s, log
        self.armed, self.mode, self.mode_since = False, "LOITER", time.time()
        self.target = Setpoint()
        self.target_time = -math.inf
        self.ignored = 0            # setpoints with another frame or type mask
        self.t0 = time.time()
        self.next_heartbeat = self.next_stream = self.next_status = 0.0
        self.battery = 1.0

    @property
    def offboard(self) -> str:
        return self.dialect.modes["offboard"]

    def _ack(self, command: int, ok: bool, result: int | None = None) -> None:
        self.link.mav.command_ack_send(command, result if result is not None else
                                       M.mav.MAV_RESULT_ACCEPTED if ok else M.mav.MAV_RESULT_DENIED)

    def _set_mode(self, mode: str, why: str, now: float) -> None:
        if mode != self.mode:
            self.log(f"autopilot: mode {self.mode} -> {mode} ({why})")
            self.mode, self.mode_since = mode, now

    def _poll(self, now: float, on_ground: bool) -> None:
        while (m := self.link.recv_match(blocking=False)) is not None:
            kind = m.get_type()
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                if m.coordinate_frame != M.BODY_NED or m.type_mask != M.VELOCITY_YAW_RATE:
                    self.ignored += 1
                    continue
                # body NED: vx forward, vz down, + yaw rate = right turn
                self.target = Setpoint(float(m.vx), -float(m.yaw_rate), -float(m.vz))
                self.target_time = now
            elif kind == "COMMAND_LONG" and m.command == M.mav.MAV_CMD_COMPONENT_ARM_DISARM:
                force = m.param2 == M.FORCE_DISARM   # unused params may be NaN (MAVSDK sends them so)
                ok = m.param1 == 1.0 or on_ground or force  # no disarm in flight unless forced (kill)
                if ok:
                    self.armed = m.param1 == 1.0
                    self.log(f"autopilot: {'armed' if self.armed else 'disarmed'}{' (kill)' if force else ''}")
                self._ack(m.command, ok)
            elif kind == "COMMAND_LONG" and m.command == M.mav.MAV_CMD_DO_SET_MODE:
                mode = self.dialect.mode_from_params(m.param2, m.param3)
                # PX4 enters offboard only while setpoints already stream
                ok = mode is not None and not (mode == self.offboard and self.dialect.name == "px4"
                                               and now - self.target_time > self.loss_s)
                if ok:
                    self._set_mode(mode, "requested", now)
                self._ack(m.command, ok)
            elif kind == "COMMAND_LONG" and m.command == M.mav.MAV_CMD_NAV_LAND:   # MAVSDK's action.land()
                if self.armed:
                    self._set_mode(self.dialect.modes["land"], "requested", now)
                self._ack(m.command, self.armed)
            elif kind == "COMMAND_LONG" and m.command == M.mav.MAV_CMD_REQUEST_MESSAGE \
                    and m.param1 == M.mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(m.command, True)
                self.link.mav.autopilot_version_send(
                    M.mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | M.mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)
            elif kind == "COMMAND_LONG":   # answered, so a ground station does not wait out its timeout
                self._ack(m.command, False, M.mav.MAV_RESULT_UNSUPPORTED)

    def setpoint(self, now: float, on_ground: bool) -> Setpoint:
        """Read the link, then what the airframe should do now."""
        self._poll(now, on_ground)
        if not self.armed:
            return Setpoint()
        if self.mode == self.dialect.modes["land"]:
            return Setpoint(climb=-LAND_SPEED)
        if self.mode != self.offboard:
            return Setpoint()       # LOITER and the rest: hold position
        lost = now - max(self.target_time, self.mode_since)  # setpoints lost since entering the mode
        if lost > self.loss_s + self.failsafe_after_s:
            self._set_mode(self.dialect.modes["loiter"], "offboard setpoints lost", now)
        if lost > self.loss_s:
            return Setpoint()
        return self.target

    def report(self, now: float, sim: "SimVehicle") -> None:
        """Heartbeat and SYS_STATUS at 1 Hz, position and attitude at 20 Hz."""
        if sim.z <= 0.0 and self.armed and self.mode == self.dialect.modes["land"]:
            self.armed = False
            self.log("autopilot: landed, disarmed")
        boot_ms = int((now - self.t0) * 1000) & 0xFFFFFFFF
        if now >= self.next_heartbeat:
            base = M.mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self.link.mav.heartbeat_send(M.mav.MAV_TYPE_QUADROTOR, self.dialect.autopilot, base,
                                         self.dialect.custom_mode(self.mode),
                                         M.mav.MAV_STATE_ACTIVE if self.armed else M.mav.MAV_STATE_STANDBY)
            self.battery = max(0.0, 1.0 - (now - self.t0) / 3600.0)  # an hour of flight
            self.link.mav.sys_status_send(0, 0, 0, 0, 12600, -1, int(self.battery * 100), 0, 0, 0, 0, 0, 0)
            landed = (M.mav.MAV_LANDED_STATE_ON_GROUND if sim.z <= 0.0 or not self.armed
                      else M.mav.MAV_LANDED_STATE_LANDING if self.mode == self.dialect.modes["land"]
                      else M.mav.MAV_LANDED_STATE_IN_AIR)
            self.link.mav.extended_sys_state_send(M.mav.MAV_VTOL_STATE_MC, landed)
            self.next_heartbeat = now + 1.0
        if now >= self.next_stream:
            v = sim.velocity()
            self.link.mav.local_position_ned_send(boot_ms, *M.enu_to_ned(np.array([sim.x, sim.y, sim.z])),
                                                  *M.enu_to_ned(v))
            self.link.mav.attitude_send(boot_ms, 0.0, 0.0, M.yaw_enu_to_ned(sim.yaw), 0.0, 0.0, -sim.omega)
            self.next_stream = now + 0.05

    def close(self) -> None:
        self.link.close()


class SimVehicle:
    """The airframe in its scene: integrate, detect crash and arrival, and
    publish the camera and pose."""

    def __init__(self, session, vehicle: str, env: UAVNavEnv, start: tuple[float, float], yaw: float,
                 goal: tuple[float, float], obs_hz: float = 10.0):
        self.vehicle, self.env, self.goal, self.obs_hz = vehicle, env, goal, obs_hz
        self.x, self.y = start
        self.yaw, self.omega, self.speed = yaw, 0.0, 0.0
        self.z = env.cfg.altitude
        self.seq = 0
        self.outcome = "running"
        self.path_m = 0.0
        self.keys = P.VehicleKeys(vehicle)
        self._pub = P.publisher(session, self.keys.obs)

    def velocity(self) -> np.ndarray:
        return np.array([self.speed * math.cos(self.yaw), self.speed * math.sin(self.yaw), 0.0])

    def step(self, sp: Setpoint, h: float) -> None:
        if self.outcome == "crash":
            return
        self.speed = sp.speed + (self.speed - sp.speed) * math.exp(-h / SPEED_TAU)
        x0, y0 = self.x, self.y
        self.x, self.y, self.yaw, self.omega = fly(self.x, self.y, self.yaw, self.omega, sp.yaw_rate, self.speed,
                                                   h, self.env.cfg.yaw_lag_tau)
        self.z = max(0.0, self.z + sp.climb * h)
        self.path_m += math.hypot(self.x - x0, self.y - y0)
        if self.outcome != "running":
            return
        if self.env.world.collides(self.x, self.y):
            self.outcome, self.z = "crash", 0.0  # down where it hit
        elif math.hypot(self.goal[0] - self.x, self.goal[1] - self.y) <= self.env.cfg.arrival_radius:
            self.outcome = "arrival"

    def publish(self, now: float) -> None:
        depth = self.env.world.depth(self.x, self.y, self.yaw)
        obs = P.Observation(self.vehicle, self.seq, now, depth.astype(np.float32), float(self.env.cfg.far),
                            np.array([self.x, self.y, self.z]), self.yaw)
        self._pub.put(P.encode(obs))
        self.seq += 1

    def run(self, source: BusInput | MavlinkAutopilot, stop, physics_hz: float = 50.0,
            timeout_s: float | None = None, on_outcome: Callable[["SimVehicle", float], None] = lambda s, t: None,
            exit_on_outcome: bool = False) -> None:
        """Real time until `stop` (an Event), the timeout, or an outcome."""
        h = 1.0 / physics_hz
        t0 = time.time()
        next_step, next_obs = t0, t0
        while not stop.is_set():
            now = time.time()
            if now >= next_step:
                was = self.outcome
                self.step(source.setpoint(now, on_ground=self.z <= 0.0), h)
                next_step = max(next_step + h, now - 0.1)  # a stall is skipped, not replayed
                if timeout_s is not None and self.outcome == "running" and now - t0 > timeout_s:
                    self.outcome = "timeout"
                if was == "running" and self.outcome != "running":
                    on_outcome(self, now - t0)
                    if exit_on_outcome:
                        return
            source.report(now, self)
            if now >= next_obs:
                self.publish(now)
                next_obs = max(next_obs + 1.0 / self.obs_hz, now)
            time.sleep(max(0.0, min(next_step, next_obs) - time.time()))

    def close(self) -> None:
        self._pub.undeclare()
