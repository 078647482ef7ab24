"""`navctl deploy watch`: a live terminal view of one vehicle on the bus.

It subscribes to every key of the vehicle (observations, the pilot's
commands, the ground's goals and orders, the autopilot's telemetry, the
bridge's safety state) and redraws a dashboard: the vehicle's mode, pose
and battery; the goal's distance and bearing; the command stream with each
decision's sub-policy and attention over the frame window; the bridge's
state (waiting, active, hold, failsafe), its command age against the
deadman and its refusals by reason; the rate of each stream; and what this
watcher itself could not decode. Reading only: it publishes nothing.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from navctl.common.rate import RecentRate
from navctl.common.wire import protocol as P

STREAMS = ("observation", "command", "telemetry", "bridge_state", "goal", "control")
BARS = " ▁▂▃▄▅▆▇█"


@dataclass
class Stream:
    latest: object | None = None
    count: int = 0
    rate: RecentRate = field(default_factory=lambda: RecentRate(window_s=5.0))


class Watch:
    """The newest message of each of one vehicle's streams, their rates, the
    recent commands and path, and the messages that failed to decode."""

    def __init__(self, session, vehicle: str, clock=time.monotonic):
        self.vehicle, self.clock = vehicle, clock
        keys = P.VehicleKeys(vehicle).all()
        self.lock = threading.Lock()
        self.streams = {kind: Stream() for kind in STREAMS}
        self.commands: deque[P.Command] = deque(maxlen=6)
        self.path: deque[tuple[float, float]] = deque(maxlen=2000)
        self.refused = P.Rejections(lambda _: None)
        self.bridge_events: deque[str] = deque(maxlen=3)   # the bridge's last state changes
        self._subs = [session.declare_subscriber(keys[k], lambda s, k=k, t=keys[k]: self._on(k, t, s))
                      for k in STREAMS]

    def _on(self, kind: str, topic: P.Topic, sample) -> None:
        try:
            msg = P.decode_sample(sample, topic)
        except P.ProtocolError as e:
            with self.lock:
                self.refused.add(e)
            return
        with self.lock:
            st = self.streams[kind]
            st.latest, st.count = msg, st.count + 1
            st.rate.add(self.clock(), st.count)
            if kind == "command" and not msg.hold and (not self.commands or
                                                       self.commands[-1].decision != msg.decision):
                self.commands.append(msg)
            if kind == "bridge_state" and msg.event:
                self.bridge_events.append(msg.event)
            if kind == "telemetry":
                self.path.append((float(msg.position[0]), float(msg.position[1])))

    def latest(self, kind: str):
        return self.streams[kind].latest

    def render(self, width: int = 100) -> str:
        """The dashboard as text (what the terminal shows)."""
        with self.lock:
            return "\n".join(line[:width] for line in self._lines(self.clock()))

    def _lines(self, now: float) -> list[str]:
        tel, obs, cmd = self.latest("telemetry"), self.latest("observation"), self.latest("command")
        bridge, goal = self.latest("bridge_state"), self.latest("goal")
        out = [f"navctl deploy watch - vehicle {self.vehicle} - {time.strftime('%H:%M:%S')}"]
        pos = tel.position if tel is not None else obs.position if obs is not None else None
        yaw = tel.attitude[2] if tel is not None else obs.yaw if obs is not None else None
        if tel is not None:
            speed = float(np.hypot(*tel.velocity[:2]))
            battery = "?" if tel.battery < 0 else f"{tel.battery:.0%}"
            out.append(f"vehicle   {tel.autopilot} {tel.mode} {'ARMED' if tel.armed else 'disarmed'}  "
                       f"battery {battery}  speed {speed:.2f} m/s")
        else:
            out.append("vehicle   no telemetry yet")
        if pos is not None:
            out.append(f"pose      ({pos[0]:.2f}, {pos[1]:.2f}, {pos[2]:.2f}) m ENU  heading {math.degrees(yaw):.0f} deg"
                       f"  path {self._path_m():.1f} m")
        target = (goal.x, goal.y) if goal is not None else tuple(cmd.goal) if cmd is not None else None
        if target is not None and pos is not None:
            dx, dy = target[0] - pos[0], target[1] - pos[1]
            bearing = math.degrees(math.atan2(math.sin(math.atan2(dy, dx) - yaw), math.cos(math.atan2(dy, dx) - yaw)))
            side = "left" if bearing > 0 else "right"
            out.append(f"goal      ({target[0]:.2f}, {target[1]:.2f})  {math.hypot(dx, dy):.2f} m away, "
                       f"{abs(bearing):.0f} deg {side}")
        else:
            out.append("goal      none")
        if cmd is not None:
            what = f"HOLD ({cmd.reason})" if cmd.hold else \
                f"yaw rate {cmd.yaw_rate_deg:+6.1f} deg/s  speed {cmd.speed:.2f} m/s  sub-policy {cmd.sub_policy}"
            out.append(f"pilot     {what}  decision {cmd.decision}  policy step {cmd.policy_step}")
            if cmd.attention.size:
                out.append(f"attention {self._bars(cmd.attention)}  " + " ".join(f"{a:.2f}" for a in cmd.attention)
                           + "  (oldest ... newest frame)")
        else:
            out.append("pilot     no commands yet")
        if bridge is not None:
            # waiting (not resumed), active, hold (deadman or ground), failsafe (mode requested)
            age = "none yet" if bridge.command_age < 0 else f"{bridge.command_age:.2f} s"
            rejects = ", ".join(f"{k} {v}" for k, v in sorted(bridge.rejects.items())) or "none"
            out.append(f"bridge    {bridge.state.upper()}  command age {age}  setpoints {bridge.setpoints}"
                       f"  mode request {bridge.mode_request or '-'}  last events: "
                       + (", ".join(self.bridge_events) or "-"))
            out.append(f"refused   by the bridge: {rejects}")
        else:
            out.append("bridge    no state yet")
        # over the last 5 s up to now: a stream that stopped decays to 0/s
        out.append("rates     " + "  ".join(f"{k.replace('_state', '')} {st.rate.add(now, st.count):.1f}/s"
                                            for k, st in self.streams.items() if k not in ("goal", "control")))
        undecoded = ", ".join(f"{k} {v}" for k, v in sorted(self.refused.by_reason.items())) or "none"
        out.append(f"undecoded {undecoded}")
        if self.commands:
            out.append("decisions (newest last)")
            out += [f"  #{c.decision:<6} sub-policy {c.sub_policy}  {c.yaw_rate_deg:+6.1f} deg/s"
                    + ("  window restarted" if c.fresh else "") for c in self.commands]
        return out

    def _path_m(self) -> float:
        if len(self.path) < 2:
            return 0.0
        return float(np.hypot(*np.diff(np.array(self.path), axis=0).T).sum())

    @staticmethod
    def _bars(weights: np.ndarray) -> str:
        top = float(weights.max()) or 1.0
        return "".join(BARS[int(round(w / top * (len(BARS) - 1)))] for w in weights)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
