"""Field deployment: pilot, bridge, simulated autopilot, ONNX, recorder.

Real parts throughout: MAVLink bytes made and parsed by pymavlink over UDP
loopback, Zenoh sessions (in-process, or separate `navctl deploy ...`
processes on a loopback endpoint), pybullet scenes. The safety logic
(deadman, failsafe, clamps, fence, rejects) is driven with explicit clock
values so its bounds are checked exactly, not by racing a noisy machine.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from test_cli import NAVCTL

from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.agent import Agent
from navctl.common.algorithm.config import preset
from navctl.common.sim.observation import Normalisation
from navctl.common.wire import protocol as P
from navctl.common.wire.bus import free_tcp_endpoint, open_session
from navctl.deploy import mavlink as M
from navctl.deploy.bridge import Bridge, BridgeConfig
from navctl.deploy.fly import free_udp_port
from navctl.deploy.pilot import Pilot, PilotConfig, PilotCore, load_policy
from navctl.deploy.sim_vehicle import MavlinkAutopilot

VEHICLE = "uav-1"
MODEL = Path(__file__).resolve().parent.parent / "models" / "htaradrq-A-cpu"


@pytest.fixture(scope="module")
def fresh_checkpoint(tmp_path_factory) -> Path:
    """A cpu-preset HTARADrQ policy with random weights (fast to load)."""
    cfg = preset("cpu", "htaradrq")
    agent = Agent.fresh(cfg, seed=3)
    run = tmp_path_factory.mktemp("policy")
    checkpoint.save(run, 7, agent.modules(), {}, {}, cfg, observation=_norm(cfg))
    return run


def _norm(cfg, env: str = "A") -> Normalisation:
    from navctl.common import runfolder

    return runfolder.normalisation_of(env, cfg)


@pytest.fixture()
def session():
    s = open_session("peer")
    yield s
    s.close()


class Autopilot:
    """The autopilot's end of a MAVLink link, as the test sees it."""

    def __init__(self, autopilot: int = M.mav.MAV_AUTOPILOT_PX4):
        self.port = free_udp_port()
        self.link = M.connect(f"udpin:127.0.0.1:{self.port}", 1, 1)
        self.autopilot = autopilot

    def bridge_link(self):
        return M.connect(f"udpout:127.0.0.1:{self.port}", 1, 191)

    def heartbeat(self, custom_mode: int = 0) -> None:
        self.link.mav.heartbeat_send(M.mav.MAV_TYPE_QUADROTOR, self.autopilot, 1, custom_mode, 4)

    def position(self, x_ned: float, y_ned: float, z_ned: float = -1.5) -> None:
        self.link.mav.local_position_ned_send(0, x_ned, y_ned, z_ned, 0.0, 0.0, 0.0)

    def messages(self, kind: str, timeout_s: float = 2.0, count: int = 1) -> list:
        """Up to `count` messages of a type within the timeout."""
        got, deadline = [], time.time() + timeout_s
        while len(got) < count and time.time() < deadline:
            m = self.link.recv_match(type=kind, blocking=True, timeout=0.05)
            if m is not None:
                got.append(m)
        return got

    def drain(self) -> None:
        while self.link.recv_match(blocking=False) is not None:
            pass

    def latest_setpoint(self):
        sp = None
        while (m := self.link.recv_match(type="SET_POSITION_TARGET_LOCAL_NED", blocking=False)) is not None:
            sp = m
        return sp

    def close(self) -> None:
        self.link.close()


@pytest.fixture()
def autopilot():
    ap = Autopilot()
    yield ap
    ap.close()


def cmd(seq: int, stamp: float, yaw_rate: float = 20.0, speed: float = 1.0, pilot: str = "p1", hold: bool = False,
        vehicle: str = VEHICLE) -> bytes:
    return P.encode(P.Command(vehicle, pilot, seq, stamp, yaw_rate, speed, hold, "", 1, 0, np.zeros(4, np.float32),
                              seq, seq, False, np.zeros(2), 33.9))


def ctl(action: str, stamp: float, seq: int | None = None) -> bytes:
    return P.encode(P.Control(VEHICLE, seq if seq is not None else time.time_ns(), stamp, action))


def make_bridge(session, autopilot, **cfg) -> Bridge:
    b = Bridge(session, VEHICLE, autopilot.bridge_link(), BridgeConfig(**cfg), log=lambda m: None)
    b.tick(time.time())          # the first heartbeat: the autopilot end learns the bridge's address
    autopilot.messages("HEARTBEAT")
    autopilot.heartbeat()
    autopilot.drain()
    return b


# -- bridge: setpoints, deadman, failsafe, clamps, fence, rejects -------------


def test_setpoint_has_body_frame_velocity_yaw_rate_mask_units_and_sign(session, autopilot):
    b = make_bridge(session, autopilot)
    now = time.time()
    b.tick(now)
    hold = autopilot.messages("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert (hold.vx, hold.yaw_rate) == (0.0, 0.0), "the bridge starts in hold"
    assert b.handle("control", ctl("resume", now), now)
    assert b.handle("command", cmd(0, now, yaw_rate=30.0, speed=0.8), now)  # ENU +30 deg/s = turn left
    sp = autopilot.messages("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert sp.coordinate_frame == M.mav.MAV_FRAME_BODY_NED == 8
    assert sp.type_mask == 1479
    assert sp.vx == pytest.approx(0.8) and sp.vy == 0.0 and sp.vz == 0.0
    assert sp.yaw_rate == pytest.approx(-math.radians(30.0), rel=1e-6)  # rad/s, NED: left is negative
    assert (sp.target_system, sp.target_component) == (1, 1)


def test_deadman_holds_within_its_bound_then_requests_the_failsafe_mode(session, autopilot):
    b = make_bridge(session, autopilot, deadman_s=0.5, failsafe_after_s=1.0, failsafe_mode="land")
    t = time.time()
    b.handle("control", ctl("resume", t), t)
    b.handle("command", cmd(0, t), t)
    b.tick(t + 0.49)
    assert b.state == "active" and b.setpoint() == (1.0, 20.0)
    b.tick(t + 0.51)
    assert (b.state, b.hold_reason) == ("hold", "deadman") and b.setpoint() == (0.0, 0.0)
    autopilot.drain()
    b.tick(t + 1.4)
    assert b.state == "hold" and not autopilot.messages("COMMAND_LONG", 0.3)
    b.tick(t + 1.52)
    asked = autopilot.messages("COMMAND_LONG")[0]
    assert asked.command == M.mav.MAV_CMD_DO_SET_MODE and (asked.param2, asked.param3) == (4.0, 6.0)  # PX4 LAND
    assert b.state == "failsafe" and b.mode_request == "LAND"
    # the pilot's stream comes back: nothing moves until the ground resumes
    t2 = time.time()
    assert b.handle("command", cmd(1, t2), t2)
    b.tick(t2)
    assert b.setpoint() == (0.0, 0.0)
    b.handle("control", ctl("resume", t2), t2)
    assert b.state == "active" and b.setpoint() == (1.0, 20.0)


def test_commands_are_clamped(session, autopilot):
    b = make_bridge(session, autopilot, max_speed=1.5, max_yaw_rate_deg=45.0)
    t = time.time()
    b.handle("control", ctl("resume", t), t)
    b.handle("command", cmd(0, t, yaw_rate=200.0, speed=9.0), t)
    sp = autopilot.messages("SET_POSITION_TARGET_LOCAL_NED")[0]
    assert sp.vx == pytest.approx(1.5) and sp.yaw_rate == pytest.approx(-math.radians(45.0), rel=1e-6)
    b.handle("command", cmd(1, t, yaw_rate=-200.0, speed=0.5), t)
    assert b.setpoint() == (0.5, -45.0) and b.clamped == 2


def test_geofence_from_position_telemetry(session, autopilot):
    b = make_bridge(session, autopilot, fence_radius=20.0, failsafe_after_s=0.5)
    autopilot.position(0.0, 0.0)             # home
    time.sleep(0.05)
    t = time.time()
    b.tick(t)
    b.handle("control", ctl("resume", t), t)
    b.handle("command", cmd(0, t), t)
    autopilot.position(10.0, 12.0)            # 15.6 m out: inside
    time.sleep(0.05)
    b.tick(t + 0.1)
    assert b.state == "active"
    b.handle("command", cmd(1, t + 0.1), t + 0.1)
    autopilot.position(15.0, 16.0)            # 21.9 m: outside
    time.sleep(0.05)
    b.tick(t + 0.2)
    assert (b.state, b.hold_reason) == ("hold", "fence") and b.setpoint() == (0.0, 0.0)
    np.testing.assert_allclose(b.position[:2], [16.0, 15.0])  # ENU: east, north
    autopilot.drain()
    b.tick(t + 0.75)
    assert autopilot.messages("COMMAND_LONG")[0].param2 == 4.0 and b.mode_request == "LOITER"


def test_every_bad_command_is_refused_and_counted_and_the_bridge_goes_on(session, autopilot):
    b = make_bridge(session, autopilot, max_command_age_s=0.3)
    t = time.time()
    b.handle("control", ctl("resume", t), t)
    assert b.handle("command", cmd(5, t), t)
    good = msgpack.unpackb(cmd(6, t), raw=False)
    bad = {
        "malformed": b"\xc1garbage",
        "oversized": b"\x00" * (P.MAX_MESSAGE_BYTES + 1),
        "version": msgpack.packb({**good, "v": 99}, use_bin_type=True),
        "non-finite": msgpack.packb({**good, "yaw_rate_deg": float("nan")}, use_bin_type=True),
        "vehicle": cmd(6, t, vehicle="uav-2"),
        "replay": cmd(5, t),
        "out-of-order": cmd(3, t),
        "stale": cmd(6, t - 1.0),
        "future": cmd(6, t + 5.0),
        "seq-jump": cmd(2 ** 63 - 1, t),                      # once adopted: every later command "out of order"
        "other-pilot": cmd(6, t, pilot="intruder"),          # a new pilot id took over the bridge for good
    }
    for reason, payload in bad.items():
        assert not b.handle("command", payload, t), reason
    assert b.handle("command", cmd(6, t), t)                  # the flying pilot goes on
    # a control seq 2^63-1 (the sender's clock in ns) made every later ground order a replay
    assert not b.handle("control", ctl("handover", t, seq=2 ** 63 - 1), t)
    assert b.handle("control", ctl("handover", t), t)         # with the ground's consent...
    assert b.handle("command", cmd(0, t, pilot="p2"), t)      # ...a restarted pilot takes over, its own sequence
    assert not b.handle("command", cmd(9, t, pilot="p1"), t)  # and the old one is retired
    assert not b.handle("command", cmd(1, t, pilot="p3"), t)  # one handover, one takeover
    assert dict(b.rejects) == ({k: 1 for k in bad} | {"retired-pilot": 1, "control-stale": 1}
                               | {"other-pilot": 2})
    assert b.state == "active" and b.handle("command", cmd(7, t, pilot="p2", yaw_rate=-10.0), t)
    b.tick(t + 0.05)
    assert autopilot.latest_setpoint().yaw_rate == pytest.approx(math.radians(10.0), rel=1e-6)


def test_control_only_from_the_control_key(session, autopilot):
    b = make_bridge(session, autopilot)
    stop = threading.Event()
    runner = threading.Thread(target=b.run, args=(stop,))
    runner.start()
    keys = P.VehicleKeys(VEHICLE)
    try:
        session.put(keys.command, ctl("arm", time.time()))        # an order on the pilot's key
        time.sleep(0.3)
        assert not autopilot.messages("COMMAND_LONG", 0.3)
        assert b.rejects["malformed"] == 1
        seq = time.time_ns()
        session.put(keys.control, ctl("arm", time.time(), seq))
        arm = autopilot.messages("COMMAND_LONG")[0]
        assert arm.command == M.mav.MAV_CMD_COMPONENT_ARM_DISARM and arm.param1 == 1.0
        session.put(keys.control, ctl("arm", time.time(), seq))   # the same order again: a replay
        session.put(keys.control, ctl("kill", time.time()))
        kill = autopilot.messages("COMMAND_LONG")[0]
        assert kill.param1 == 0.0 and kill.param2 == M.FORCE_DISARM
        assert b.rejects["control-replay"] == 1
        session.put(keys.control, ctl("land", time.time() - 60))  # too old
        time.sleep(0.3)
        assert b.rejects["control-stale"] == 1 and not autopilot.messages("COMMAND_LONG", 0.2)
    finally:
        stop.set()
        runner.join(5)
        b.close()


# -- the simulated autopilot -------------------------------------------------


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_sim_autopilot_arms_switches_mode_obeys_setpoints_and_holds_when_they_stop(name):
    port = free_udp_port()
    ap = MavlinkAutopilot(M.connect(f"udpin:127.0.0.1:{port}", 1, 1), M.DIALECTS[name], loss_s=0.5,
                          failsafe_after_s=1.0, log=lambda m: None)
    gcs = M.connect(f"udpout:127.0.0.1:{port}", 1, 191)
    d = M.DIALECTS[name]

    def send_and_poll(send, now):
        send()
        time.sleep(0.05)
        return ap.setpoint(now, on_ground=False)

    def setpoint():
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, M.BODY_NED, M.VELOCITY_YAW_RATE, 0, 0, 0, 0.7, 0, 0,
                                                   0, 0, 0, 0, math.radians(-20))

    try:
        t = time.time()
        assert send_and_poll(lambda: gcs.mav.command_long_send(1, 1, M.mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                                               0, 0, 0, 0, 0, 0), t).speed == 0.0
        assert ap.armed and ap.mode == "LOITER"
        offboard = d.set_mode_params("offboard")
        ask = lambda: gcs.mav.command_long_send(1, 1, M.mav.MAV_CMD_DO_SET_MODE, 0, *offboard, 0, 0, 0, 0)  # noqa
        send_and_poll(ask, t)
        if name == "px4":
            assert ap.mode == "LOITER", "PX4 enters offboard only while setpoints stream"
            send_and_poll(setpoint, t)
            send_and_poll(ask, t)
        assert ap.mode == d.modes["offboard"]
        sp = send_and_poll(setpoint, t)
        assert sp.speed == pytest.approx(0.7) and sp.yaw_rate == pytest.approx(math.radians(20))  # ENU left
        wrong = lambda: gcs.mav.set_position_target_local_ned_send(0, 1, 1, M.mav.MAV_FRAME_LOCAL_NED, 3527, 0, 0,  # noqa
                                                                   0, 5, 0, 0, 0, 0, 0, 0, 0)
        send_and_poll(wrong, t)
        assert ap.ignored == 1
        last = ap.target_time
        assert ap.setpoint(last + 0.4, False).speed == pytest.approx(0.7)
        assert ap.setpoint(last + 0.6, False).speed == 0.0 and ap.mode == d.modes["offboard"]
        ap.setpoint(last + 1.6, False)
        assert ap.mode == d.modes["loiter"]
        disarm = lambda: gcs.mav.command_long_send(1, 1, M.mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)  # noqa
        send_and_poll(disarm, t)
        assert ap.armed, "no disarm in flight without force"
    finally:
        gcs.close()
        ap.close()


def test_mavsdk_flies_the_sim_vehicle_as_it_would_px4():
    """An independent MAVLink stack (MAVSDK, the C++ library behind its
    native Python binding) drives `deploy sim-vehicle --mavlink` as it would
    PX4: connect, arm, offboard with body-frame velocity and yaw-rate
    setpoints, fly, hold, land, disarmed on the ground."""
    from mavsdk import Autopilot, ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, VelocityBodyYawspeed
    from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry

    def until(cond, timeout_s: float = 10.0) -> bool:
        deadline = time.time() + timeout_s
        while not cond():
            if time.time() > deadline:
                return False
            time.sleep(0.05)
        return True

    port = free_udp_port()
    sim = _deploy("sim-vehicle", "--env", "open", "--vehicle", VEHICLE, "--listen", free_tcp_endpoint(),
                  "--mavlink", f"udpin:127.0.0.1:{port}", "--autopilot", "px4", "--start", "0,0", "--yaw", "1.5708",
                  "--timeout", "120")
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}") == ConnectionResult.SUCCESS
        system = mavsdk.first_autopilot(60.0)
        assert system is not None and system.autopilot_type() == Autopilot.PX4
        tel, action, offboard = Telemetry(system), Action(system), Offboard(system)
        assert until(lambda: tel.landed_state() == LandedState.ON_GROUND)
        action.arm()
        assert until(tel.armed)
        offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))   # PX4: stream first, then start
        offboard.start()
        assert until(lambda: tel.flight_mode() == FlightMode.OFFBOARD)
        p0, yaw0 = tel.position_velocity_ned().position, tel.attitude_euler().yaw_deg
        assert abs(yaw0) < 1.0   # ENU 90 deg = north = NED 0 deg
        offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 20.0))  # forward, turning right
        time.sleep(3.0)
        p1, yaw1 = tel.position_velocity_ned().position, tel.attitude_euler().yaw_deg
        turned = (yaw1 - yaw0 + 180.0) % 360.0 - 180.0
        moved = math.hypot(p1.north_m - p0.north_m, p1.east_m - p0.east_m)
        print(f"offboard 3 s at 1 m/s, 20 deg/s right: turned {turned:.1f} deg, moved {moved:.2f} m")
        assert 30.0 < turned < 62.0 and 1.8 < moved < 3.2 and p1.east_m > p0.east_m   # clockwise: towards east
        assert tel.in_air()
        action.hold()
        assert until(lambda: tel.flight_mode() == FlightMode.HOLD)
        assert until(lambda: math.hypot(tel.position_velocity_ned().velocity.north_m_s,
                                        tel.position_velocity_ned().velocity.east_m_s) < 0.1, 5.0)
        action.land()
        assert until(lambda: tel.landed_state() == LandedState.ON_GROUND and not tel.armed(), 20.0)
        assert tel.position_velocity_ned().position.down_m > -0.05
    finally:
        mavsdk.destroy()
        _stop(sim)
    assert sim.returncode == 0


def test_dialects_map_modes_both_ways():
    for d in M.DIALECTS.values():
        for mode, name in d.modes.items():
            p1, p2, p3 = d.set_mode_params(mode)
            assert p1 == M.mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert d.mode_from_params(p2, p3) == name and d.mode_name(d.custom_mode(name)) == name
    assert M.DIALECTS["ardupilot"].modes["offboard"] == "GUIDED" and M.dialect_of(3).name == "ardupilot"
    assert M.yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)   # north is ENU's +90 degrees
    np.testing.assert_allclose(M.ned_to_enu((1.0, 2.0, -3.0)), [2.0, 1.0, 3.0])


# -- the pilot -----------------------------------------------------------------


def obs_msg(seq: int, stamp: float, position=(0.0, 0.0), yaw=0.0, depth=None) -> bytes:
    d = np.full((36, 64), 8.0, np.float32) if depth is None else depth
    return P.encode(P.Observation(VEHICLE, seq, stamp, d, 10.0, np.array([*position, 1.5]), yaw))


def test_pilot_flies_as_in_evaluation_and_holds_on_bad_observations(session, fresh_checkpoint):
    policy = load_policy(fresh_checkpoint)
    core = PilotCore(policy, PilotConfig(rate_hz=10.0, dt=0.5))
    pilot = Pilot(session, VEHICLE, core, policy.step, log=lambda m: None)
    got: list[P.Command] = []
    session.declare_subscriber(P.VehicleKeys(VEHICLE).command,
                               lambda s: got.append(P.decode(s.payload.to_bytes(), "command")))
    keys = P.VehicleKeys(VEHICLE)
    rng = np.random.default_rng(0)

    clock = [time.time()]  # the pilot's clock, stepped by the test: 0.5 s per observation

    def feed(payload: bytes, advance: float = 0.5) -> P.Command:
        clock[0] += advance
        session.put(keys.obs, payload)
        time.sleep(0.05)
        n = len(got)
        assert pilot.step(clock[0])
        deadline = time.time() + 2
        while len(got) == n and time.time() < deadline:
            time.sleep(0.01)
        return got[-1]

    def now() -> float:
        return clock[0] + 0.5

    assert feed(obs_msg(0, now())).reason == "no-goal"
    # a goal whose seq (its sender's ns clock) is 2^63-1 would make every later goal "old": refused
    session.put(keys.goal, P.encode(P.Goal(VEHICLE, 2 ** 63 - 1, now(), 1.0, 1.0)))
    session.put(keys.goal, P.encode(P.Goal(VEHICLE, time.time_ns(), now(), 30.0, 5.0)))
    time.sleep(0.1)
    # good observations, one per decision: the same decisions as an Agent acting in evaluation
    twin = checkpoint.load_agent(fresh_checkpoint)
    frames = [rng.uniform(0.5, 10.0, (36, 64)).astype(np.float32) for _ in range(12)]
    for k, f in enumerate(frames):
        c = feed(obs_msg(k + 1, now(), position=(0.1 * k, 0.0), depth=f))
        o = core.observation(P.decode(obs_msg(k + 1, 0.0, position=(0.1 * k, 0.0), depth=f), "observation"),
                             (30.0, 5.0))
        (twin.reset if k == 0 else twin.observe)(o)
        d = twin.act("eval")
        assert not c.hold and c.speed == 1.0 and c.decision == k + 1 and c.fresh == (k == 0)
        assert c.yaw_rate_deg == pytest.approx(float(d.action[0]) * 60.0, abs=1e-4)
        assert c.sub_policy == d.sub_policy and c.attention.shape == (4,)
        assert c.policy_step == 7 and c.obs_seq == k + 1
    # stale, malformed and non-finite observations: hold, never a guess
    stamp = clock[0] + 0.1                            # newer than the last, but late: 2 s on the pilot's clock
    assert feed(obs_msg(20, stamp), advance=2.0).reason == "stale-observation"
    assert feed(b"\x00not an observation").reason == "bad-observation"
    nan = np.full((36, 64), 5.0, np.float32)
    nan[0, 0] = np.nan
    held = feed(obs_msg(21, now(), depth=nan))
    assert held.hold and held.speed == 0.0 and held.yaw_rate_deg == 0.0 and held.reason == "bad-observation"
    # back to good frames: the window restarts
    back = feed(obs_msg(22, now()))
    assert not back.hold and back.fresh
    assert not feed(obs_msg(0, now())).hold            # a restarted sensor counts from 0: still newer
    assert feed(obs_msg(30, clock[0] - 1.0), advance=0.2).reason == "bad-observation"  # an old one replayed
    assert feed(obs_msg(23, now(), position=(29.5, 5.0))).reason == "arrived"
    assert pilot.rejections.count == 4
    seqs = [c.seq for c in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    pilot.close()


def test_master_switches_sub_policy_only_every_n_decisions():
    cfg = (policy := load_policy(MODEL)).cfg  # a trained master: it does use its sub-policies
    core = PilotCore(policy, PilotConfig())
    rng = np.random.default_rng(1)
    picks = []
    for k in range(40):
        o = P.Observation(VEHICLE, k, 0.0, rng.uniform(0, 10, (36, 64)).astype(np.float32), 10.0,
                          np.array([rng.uniform(-9, 9), rng.uniform(-9, 9), 1.5]), rng.uniform(-3, 3))
        picks.append(core.decide(o, (0.0, 0.0), fresh=k == 0).sub_policy)
    for k in range(40):
        if k % cfg.sub_steps:
            assert picks[k] == picks[k - 1], k
    assert len(set(picks)) > 1, "the master should pick different sub-policies over random scenes"


def test_a_model_flies_with_the_normalisation_it_was_trained_with(tmp_path):
    """The B-trained model, flown by the pilot with no --env, decides as
    `navctl eval --env B` does on the same episode (a pilot that normalised
    the goal distance by scene A's size, the old default, does not)."""
    from navctl.common.algorithm.acting import AgentPolicy
    from navctl.common.sim.env import UAVNavEnv

    policy = load_policy(MODEL.parent / "htaradrq-B-cpu")
    assert policy.observation.scenes == "B"
    pilot, wrong = PilotCore(policy, PilotConfig()), PilotCore(load_policy(MODEL.parent / "htaradrq-B-cpu"),
                                                             PilotConfig(), "A")
    env = UAVNavEnv("B", **policy.cfg.env_options())
    twin = AgentPolicy(checkpoint.load_agent(MODEL.parent / "htaradrq-B-cpu"))
    obs, _ = env.reset(seed=3)
    twin.reset()
    same = differ = 0
    for k in range(40):
        action = twin.act(obs)
        raw = P.Observation(VEHICLE, k, 0.0, env.world.depth(env.x, env.y, env.yaw).astype(np.float32),
                            float(env.cfg.far), np.array([env.x, env.y, 1.5]), env.yaw)
        goal = (float(env.goal[0]), float(env.goal[1]))
        v, w = pilot.decide(raw, goal, fresh=k == 0), wrong.decide(raw, goal, fresh=k == 0)
        assert v.yaw_rate_deg == pytest.approx(float(action[0]) * 60.0, abs=1e-3), k
        same += 1
        differ += abs(w.yaw_rate_deg - v.yaw_rate_deg) > 1e-3
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    env.close()
    assert same >= 10 and differ > 0, (same, differ)


def test_the_pilot_gives_a_model_the_goal_distance_as_it_was_trained(tmp_path):
    """A model trained with distance_input=sqrt carries it in its record; the
    pilot builds the state the env built in training (sqrt(d / scale)), and a
    record that disagrees with the model's config is refused."""
    from navctl.common import runfolder
    from navctl.common.sim.env import UAVNavEnv

    cfg = preset("cpu", "htaradrq", distance_input="sqrt")
    run = tmp_path / "run"
    runfolder.create(run, cfg, "C", 0, "serial")
    checkpoint.save(run, 5, Agent.fresh(cfg).modules(), {}, {}, cfg)
    checkpoint.save_policy(run, tmp_path / "shipped")
    policy = load_policy(tmp_path / "shipped")
    assert policy.observation.distance_input == "sqrt"
    core, env = PilotCore(policy, PilotConfig()), UAVNavEnv("C", **cfg.env_options())
    obs, _ = env.reset(seed=2)
    raw = P.Observation(VEHICLE, 0, 0.0, env.world.depth(env.x, env.y, env.yaw).astype(np.float32),
                        float(env.cfg.far), np.array([env.x, env.y, 1.5]), env.yaw)
    state = core.observation(raw, (float(env.goal[0]), float(env.goal[1])))["state"]
    env.close()
    assert state == pytest.approx(obs["state"], abs=1e-6) and state[0] > 0.2   # sqrt: far above d / 56.6
    linear = runfolder.normalisation_of("C", preset("cpu", "htaradrq"))
    with pytest.raises(ValueError, match="linear distance. does not match its networks .* sqrt distance"):
        PilotCore(dataclasses.replace(policy, observation=linear), PilotConfig())


def test_a_checkpoint_says_how_to_fly_it_or_is_refused(tmp_path):
    """A policy exported from a run carries the run's normalisation; a
    checkpoint of an older navctl gets it from its run.json, and one with
    neither is refused, naming what is missing."""
    from navctl.common import runfolder

    cfg = preset("cpu", "htaradrq")
    run = tmp_path / "run"
    runfolder.create(run, cfg, "C", 0, "serial")
    checkpoint.save(run, 5, Agent.fresh(cfg).modules(), {}, {}, cfg)
    assert checkpoint.normalisation(run) == _norm(cfg, "C")
    checkpoint.save_policy(run, tmp_path / "shipped")
    assert load_policy(tmp_path / "shipped").observation == _norm(cfg, "C")
    old = tmp_path / "old"
    checkpoint.save(old, 5, Agent.fresh(cfg).modules(), {}, {}, cfg)   # no run.json, no record
    with pytest.raises(checkpoint.CheckpointError, match="does not record the observation normalisation"):
        load_policy(old)
    (old / "run.json").write_text(json.dumps({"algo": "htaradrq", "env": "B", "seed": 0}))   # an older run's
    assert load_policy(old).observation == _norm(cfg, "B")
    several = tmp_path / "joint"
    runfolder.create(several, cfg, "A,B,C", 0, "distributed", "j")
    checkpoint.save(several, 5, Agent.fresh(cfg).modules(), {}, {}, cfg)
    with pytest.raises(ValueError, match="trained on A,B,C: name the scene"):
        PilotCore(load_policy(several), PilotConfig())
    assert PilotCore(load_policy(several), PilotConfig(), "b").distance_scale == _norm(cfg, "B").distance_scale["B"]


# -- ONNX ----------------------------------------------------------------------


@pytest.mark.parametrize("algo", ["htaradrq", "drq"])
def test_onnx_policy_equals_torch(tmp_path, algo):
    from navctl.deploy.onnx_policy import OnnxAgent, export

    cfg = preset("cpu", algo)
    agent = Agent.fresh(cfg, seed=5)
    checkpoint.save(tmp_path / "run", 3, agent.modules(), {}, {}, cfg, observation=_norm(cfg, "C"))
    meta = export(tmp_path / "run", tmp_path / "p.onnx")
    assert meta["step"] == 3 and OnnxAgent(tmp_path / "p.onnx").observation == _norm(cfg, "C")
    torch_agent, onnx_agent = checkpoint.load_agent(tmp_path / "run"), OnnxAgent(tmp_path / "p.onnx")
    rng = np.random.default_rng(2)
    worst = 0.0
    for k in range(25):
        o = {"depth": rng.random((1, 36, 64), dtype=np.float32), "state": rng.uniform(-1, 1, 3).astype(np.float32)}
        for a in (torch_agent, onnx_agent):
            (a.reset if k == 0 else a.observe)(o)
        dt, do = torch_agent.act("eval"), onnx_agent.act("eval")
        assert dt.sub_policy == do.sub_policy
        worst = max(worst, float(np.abs(dt.action - do.action).max()))
        if dt.attention is not None:
            worst = max(worst, float(np.abs(dt.attention - do.attention).max()))
        else:
            assert do.attention is None
    assert worst < 1e-4


def test_onnx_pilot_runs_without_torch(tmp_path, fresh_checkpoint):
    onnx = tmp_path / "p.onnx"
    subprocess.run([NAVCTL, "export", "-c", str(fresh_checkpoint), "--onnx", str(onnx)], check=True,
                   capture_output=True, timeout=120)
    code = f"""
import sys
sys.modules["torch"] = None  # any torch import now fails
import numpy as np
from navctl.common.wire import protocol as P
from navctl.deploy.pilot import PilotConfig, PilotCore, load_policy
policy = load_policy({str(onnx)!r}, "onnx")
core = PilotCore(policy, PilotConfig())
o = P.Observation("v", 0, 0.0, np.full((72, 128), 4.0, np.float32), 10.0, np.zeros(3), 0.0)
v = core.decide(o, (5.0, 5.0), fresh=True)
print(policy.step, -60 <= v.yaw_rate_deg <= 60, v.attention.shape)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["7", "True", "(4,)"]


# -- whole chains, as separate processes -----------------------------------------


def _deploy(*args: str) -> subprocess.Popen:
    return subprocess.Popen([NAVCTL, "deploy", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()


def _sense(session, stop: threading.Event, vehicle: str = VEHICLE) -> None:
    """A depth sensor and pose at 10 Hz: open space ahead, standing still."""
    pub = session.declare_publisher(P.VehicleKeys(vehicle).obs)
    seq = 0
    while not stop.is_set():
        pub.put(obs_msg(seq, time.time()))
        seq += 1
        stop.wait(0.1)


def test_killing_the_pilot_holds_within_the_deadman_then_requests_loiter(fresh_checkpoint):
    endpoint = free_tcp_endpoint()
    session = open_session("peer", listen=[endpoint])
    ap = Autopilot(M.mav.MAV_AUTOPILOT_ARDUPILOTMEGA)     # the bridge should use ArduPilot's modes
    bridge = _deploy("bridge", "--vehicle", VEHICLE, "--connect", endpoint, "--mavlink",
                     f"udpout:127.0.0.1:{ap.port}", "--failsafe-after", "1.0")
    pilot = _deploy("pilot", "-c", str(fresh_checkpoint), "--vehicle", VEHICLE, "--connect", endpoint,
                    "--goal", "30,5")
    stop = threading.Event()
    sensor = threading.Thread(target=_sense, args=(session, stop))
    sensor.start()
    from navctl.deploy.ground import Ground

    ground = Ground(session, VEHICLE)
    commands: list[float] = []    # when each pilot command went by on the bus
    session.declare_subscriber(P.VehicleKeys(VEHICLE).command, lambda _: commands.append(time.time()))
    try:
        assert ap.messages("HEARTBEAT", 60), "the bridge never started"
        for _ in range(3):
            ap.heartbeat()
        assert ground.wait_for_listener("control", 30)
        assert ground.wait(lambda g: g.bridge is not None and g.bridge.command_age >= 0, 60), "no pilot commands"
        resume = subprocess.run([NAVCTL, "deploy", "control", "resume", "--vehicle", VEHICLE, "--connect", endpoint],
                                capture_output=True, text=True, timeout=60)
        assert resume.returncode == 0 and "acknowledged by the bridge" in resume.stdout, resume.stdout
        flying = None
        deadline = time.time() + 20
        while flying is None and time.time() < deadline:
            sp = ap.messages("SET_POSITION_TARGET_LOCAL_NED", 0.5)
            flying = sp[0] if sp and sp[0].vx > 0 else None
        assert flying is not None and flying.vx == pytest.approx(1.0), "the pilot's commands never reached MAVLink"
        pilot.kill()
        killed = time.time()
        ap.drain()
        stream, hold_at = [], None
        while time.time() - killed < 1.2:
            for m in ap.messages("SET_POSITION_TARGET_LOCAL_NED", 0.05, 50):
                stream.append(time.time())
                if hold_at is None and m.vx == 0.0 and m.yaw_rate == 0.0:
                    hold_at = time.time()
        assert hold_at is not None
        # The deadman (0.5 s) counts from the last command, which a pilot
        # starved of CPU may have sent well before the kill: the hold is timed
        # from that command (seen here on the bus), with a margin for a busy
        # machine; the exact bound is test_deadman_holds_within_its_bound_...
        last = max(t for t in commands if t < hold_at)
        print(f"hold setpoints {hold_at - last:.3f} s after the last command, {hold_at - killed:.3f} s after SIGKILL")
        assert 0.35 < hold_at - last < 1.0 and hold_at - killed < 1.0
        assert len(stream) >= 10, "setpoints must keep streaming at >= 10 Hz without commands"
        asked = [m for m in ap.messages("COMMAND_LONG", 3.0, 5) if m.command == M.mav.MAV_CMD_DO_SET_MODE]
        assert asked and (asked[0].param2, asked[0].param3) == (5.0, 0.0), "ArduPilot LOITER is mode 5"
        assert ground.wait(lambda g: g.bridge.state == "failsafe", 5)
    finally:
        stop.set()
        sensor.join()
        _stop(pilot, bridge)
        ground.close()
        ap.close()
        session.close()
    assert bridge.returncode == 0


def _record_sensing(tmp_path, seconds: float, end) -> tuple[Path, subprocess.Popen, str]:
    """`deploy record` of a sensor at 10 Hz for `seconds`, then `end(recorder)`,
    which stops it and returns the rest of its output."""
    endpoint = free_tcp_endpoint()
    session = open_session("peer", listen=[endpoint])
    flight = tmp_path / "flight.mcap"
    recorder = _deploy("record", "--vehicle", VEHICLE, "--out", str(flight), "--connect", endpoint)
    stop = threading.Event()
    sensor = threading.Thread(target=_sense, args=(session, stop), daemon=True)
    try:
        for line in recorder.stdout:   # it has subscribed
            if line.startswith("recording"):
                break
        sensor.start()
        time.sleep(seconds)
        out = end(recorder)
    finally:
        stop.set()
        if sensor.is_alive():
            sensor.join()
        _stop(recorder)
        session.close()
    return flight, recorder, out


def test_a_recorder_killed_mid_flight_leaves_every_complete_message_readable(tmp_path):
    """SIGKILL: no MCAP summary is written. The reader takes what the file
    holds up to the cut (all but the chunk being filled) and says so; a file
    that is no MCAP at all is refused by name."""
    from navctl.deploy.recorder import read_flight

    def kill(recorder: subprocess.Popen) -> str:
        recorder.kill()
        recorder.wait(20)
        return ""

    # 50 observations of about 13 KB each in JSON: several CHUNK_BYTES chunks
    flight, _, _ = _record_sensing(tmp_path, 5.0, kill)
    got, cut = read_flight(flight)
    assert cut.startswith("cut short after"), "a killed recorder writes no summary"
    seqs = [o.seq for o in got["observation"]]
    print(f"observations {seqs[:1]}-{seqs[-1:]} read back after the SIGKILL; {cut}")
    assert len(seqs) >= 5 and seqs == list(range(seqs[0], seqs[0] + len(seqs))), "complete messages, in order"
    assert got["observation"][0].depth.shape == (36, 64)
    sensors_only = subprocess.run([NAVCTL, "deploy", "replay", str(flight), "-c", str(MODEL)], capture_output=True,
                                  text=True, timeout=120)   # "all of no decisions replay" is no pass
    assert sensors_only.returncode == 2 and "holds no pilot commands" in sensors_only.stderr
    (tmp_path / "junk.mcap").write_bytes(b"not a flight" * 100)
    with pytest.raises(ValueError, match="junk.mcap is not an MCAP flight record"):
        read_flight(tmp_path / "junk.mcap")


def test_a_recorder_stopped_by_sigterm_closes_its_file_whichever_thread_takes_the_signal(tmp_path):
    """`deploy record` without --seconds runs until SIGTERM (a service
    manager's stop); the kernel may hand it to a zenoh thread, and the
    recorder must still write its summary and exit 0."""
    import signal

    from conftest import signal_another_thread

    from navctl.deploy.recorder import read_flight

    def terminate(recorder: subprocess.Popen) -> str:
        signal_another_thread(recorder.pid, signal.SIGTERM)
        return recorder.communicate(timeout=15)[0]

    flight, recorder, out = _record_sensing(tmp_path, 1.5, terminate)
    assert recorder.returncode == 0 and f"wrote {flight}" in out, out
    got, cut = read_flight(flight)
    assert cut == "" and len(got["observation"]) >= 5


def test_sim_vehicle_obeys_an_onnx_pilot_straight_from_the_bus_twice_and_both_flights_replay(tmp_path):
    """No bridge: the simulated vehicle takes the pilot's commands from the bus;
    the pilot runs the exported ONNX policy and takes its goal from the bus.
    The vehicle flies, stops and starts again under the same pilot (its
    sensor counts from 0 again), and the recording of both flights replays
    decision for decision."""
    from navctl.deploy.recorder import Recorder, read_flight

    onnx = tmp_path / "policy.onnx"
    subprocess.run([NAVCTL, "export", "-c", str(MODEL), "--onnx", str(onnx)], check=True, capture_output=True,
                   timeout=120)
    endpoint = free_tcp_endpoint()
    session = open_session("peer", listen=[endpoint])
    flight = tmp_path / "two-flights.mcap"
    recorder = Recorder(session, VEHICLE, flight, log=lambda _: None)
    bus = ["--vehicle", VEHICLE, "--connect", endpoint]
    pilot = _deploy("pilot", "-c", str(onnx), "--runtime", "onnx", "--env", "open", *bus)
    sim = None
    try:
        for _ in range(2):
            sim = _deploy("sim-vehicle", "--env", "open", *bus, "--seed", "2", "--timeout", "60")
            records = (json.loads(line) for line in sim.stdout if line.startswith("{"))  # its JSON lines
            start = next(records)
            assert start["event"] == "start" and start["input"] == "bus"
            goal = subprocess.run([NAVCTL, "deploy", "goal", f"{start['goal'][0]},{start['goal'][1]}", "--vehicle",
                                   VEHICLE, "--connect", endpoint, "--timeout", "60"], capture_output=True,
                                  text=True, timeout=90)
            assert goal.returncode == 0 and "the pilot steers for it" in goal.stdout, goal.stdout + goal.stderr
            outcome = next(records)
            assert outcome["outcome"] == "arrival", outcome
            _stop(sim)
    finally:
        _stop(pilot, *([sim] if sim else []))
        recorded = recorder.close()
        session.close()
    assert recorded["observation"] > 100 and recorded["command"] > 40
    flying = [c for c in read_flight(flight)[0]["command"] if not c.hold]
    trained_steps = int(checkpoint.read_state(MODEL)["step"])  # the exported policy's version
    assert flying and all(c.policy_step == trained_steps and c.attention.shape == (4,) for c in flying)
    rep = subprocess.run([NAVCTL, "deploy", "replay", str(flight), "-c", str(onnx), "--runtime", "onnx", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    back = json.loads(rep.stdout)
    assert back["identical"] and back["decisions"] >= 20 and back["missing_observations"] == 0, back


def test_deploy_commands_refuse_bad_arguments(tmp_path):
    for args, words in ((["control", "selfdestruct", "--vehicle", "v"], "unknown action"),
                        (["control", "arm", "--vehicle", "a/b"], "must be 1-64"),
                        (["goal", "1;2", "--vehicle", "v"], "X,Y"),
                        (["pilot", "-c", str(tmp_path), "--vehicle", "v"], "no checkpoint"),
                        (["pilot", "-c", str(tmp_path / "x.onnx"), "--runtime", "onnx", "--vehicle", "v"],
                         "not a navctl ONNX policy"),
                        (["bridge", "--vehicle", "v", "--mavlink", "udpout:127.0.0.1:1", "--failsafe-mode", "rtl"],
                         "loiter or land"),
                        (["bridge", "--vehicle", "v", "--mavlink", "udpout:127.0.0.1:1", "--max-yaw-rate", "90"],
                         "(0, 60]"),
                        (["sim-vehicle", "--env", "Z", "--vehicle", "v"], "unknown scene")):
        out = subprocess.run([NAVCTL, "deploy", *args], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and words in out.stderr, (args, out.stderr)


def test_a_flights_pose_path_and_goal_reach_foxglove_in_its_own_schemas():
    """Beside the navctl messages, Foxglove's 3D panel needs the pose
    (`foxglove.PoseInFrame`), the path flown (`foxglove.PosesInFrame`) and
    the goal: the pose per frame with the heading as a quaternion, the path
    once a second with a pose per quarter metre, begun again when the sensor
    restarts, and no goal drawn for a pilot that has none."""
    from navctl.deploy.recorder import Documents, channels

    docs, out = Documents(), []
    depth = np.full((36, 64), 4.0, np.float32)
    for k in range(30):   # 10 Hz, 0.1 m a frame along y, heading north (yaw pi/2 in ENU)
        out += docs("observation", P.Observation(VEHICLE, k, 100.0 + 0.1 * k, depth, 10.0,
                                                 np.array([0.0, 0.1 * k, 1.5]), math.pi / 2))
    schemas = {kind: schema["title"] for kind, (_, schema) in channels(VEHICLE).items()}
    assert schemas["pose"] == schemas["goal_pose"] == "foxglove.PoseInFrame"
    assert schemas["path"] == "foxglove.PosesInFrame"
    poses = [d for kind, d, _, _ in out if kind == "pose"]
    assert len(poses) == 30 and poses[7]["frame_id"] == "world"
    assert poses[7]["pose"]["position"] == {"x": 0.0, "y": pytest.approx(0.7), "z": 1.5}
    q = poses[7]["pose"]["orientation"]
    assert (q["z"], q["w"]) == (pytest.approx(math.sqrt(0.5)), pytest.approx(math.sqrt(0.5)))
    paths = [(stamp, d["poses"]) for kind, d, stamp, _ in out if kind == "path"]
    assert [s for s, _ in paths] == [100_000_000_000, 101_000_000_000, 102_000_000_000]   # once a second
    ys = [p["position"]["y"] for p in paths[-1][1]]
    assert ys[0] == 0.0 and all(0.25 <= b - a < 0.35 for a, b in zip(ys, ys[1:])) and ys[-1] > 1.7
    # the sensor restarts: its seq counts from 0 again, and so does the path
    again = docs("observation", P.Observation(VEHICLE, 0, 200.0, depth, 10.0, np.array([5.0, 5.0, 1.5]), 0.0))
    assert [d["poses"] for kind, d, _, _ in again if kind == "path"] == [[
        {"position": {"x": 5.0, "y": 5.0, "z": 1.5}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}]]
    goal = docs("goal", P.Goal(VEHICLE, 1, 201.0, 3.0, -4.0))
    assert [d["pose"]["position"] for kind, d, _, _ in goal if kind == "goal_pose"] == [{"x": 3.0, "y": -4.0, "z": 0.0}]
    command = P.decode(cmd(1, 202.0), "command")
    none = P.Command(**{**command.__dict__, "hold": True, "reason": "no-goal"})
    assert "goal_pose" in [k for k, *_ in docs("command", command)]
    assert "goal_pose" not in [k for k, *_ in docs("command", none)]
