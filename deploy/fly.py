"""`navctl deploy fly`: the whole field chain on one machine, as separate
processes on a loopback bus, for a demo and for the end-to-end test:

    sim-vehicle (sensors + MAVLink autopilot) --obs--> pilot --cmd--> bridge
         ^                                                              |
         +------------------------- MAVLink (UDP) ----------------------+

This process is the bus's listening peer and the ground station: it sends
the goal, arms, switches to offboard, resumes the bridge, waits for the
simulated vehicle's outcome, lands, and reports.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from navctl.common.sim.env import UAVNavEnv
from navctl.common.wire.bus import free_tcp_endpoint, open_session
from navctl.deploy.ground import Ground

VEHICLE = "sim"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Process:
    """A child `navctl deploy ...` whose output lines are kept (and JSON lines parsed)."""

    def __init__(self, name: str, args: list[str], log: Callable[[str], None]):
        self.name, self.lines, self.records = name, [], []
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, "-m", "navctl.cli", "deploy", *args], stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env)
        self.new_record = threading.Event()
        threading.Thread(target=self._read, args=(log,), daemon=True).start()

    def _read(self, log: Callable[[str], None]) -> None:
        for line in self.proc.stdout:
            line = line.rstrip()
            self.lines.append(line)
            if line.startswith("{"):
                try:
                    self.records.append(json.loads(line))
                    self.new_record.set()
                except json.JSONDecodeError:
                    pass
            log(f"[{self.name}] {line}")

    def record(self, event: str, timeout_s: float) -> dict | None:
        """The latest JSON line with this event, waiting for one up to the timeout."""
        deadline = time.time() + timeout_s
        while True:
            found = [r for r in self.records if r.get("event") == event]
            if found or time.time() >= deadline or self.proc.poll() is not None:
                return found[-1] if found else None
            self.new_record.wait(0.1)
            self.new_record.clear()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(2)  # SIGINT: a clean stop
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()


def fly(checkpoint: Path, env: str = "B", seed: int = 0, autopilot: str = "px4", runtime: str = "torch",
        record: Path | None = None, height: int = 36, width: int = 64, verbose: bool = False,
        log: Callable[[str], None] = print) -> dict:
    """Fly one episode of scene `env` (start and goal from `seed`); returns the report."""
    scene_env = UAVNavEnv(env, height=height, width=width)
    _, info = scene_env.reset(seed=seed)
    start, yaw, goal = info["position"], info["yaw"], info["goal"]
    limit_s = scene_env.max_steps * scene_env.cfg.dt
    scene_env.close()
    endpoint, port = free_tcp_endpoint(), free_udp_port()
    session = open_session("peer", listen=[endpoint])
    ground = Ground(session, VEHICLE)
    recorder = None
    if record is not None:
        from navctl.deploy.recorder import Recorder

        recorder = Recorder(session, VEHICLE, record, log)
    child_log = log if verbose else (lambda line: None)
    bus = ["--vehicle", VEHICLE, "--connect", endpoint]
    procs = [
        Process("sim-vehicle", ["sim-vehicle", "--env", env, *bus, "--mavlink", f"udpin:127.0.0.1:{port}",
                                "--autopilot", autopilot, "--start", f"{start[0]},{start[1]}", "--yaw", str(yaw),
                                "--goal", f"{goal[0]},{goal[1]}", "--height", str(height), "--width", str(width),
                                "--timeout", str(limit_s)], child_log),
        Process("bridge", ["bridge", *bus, "--mavlink", f"udpout:127.0.0.1:{port}"], child_log),
        Process("pilot", ["pilot", "--checkpoint", str(checkpoint), "--runtime", runtime, "--env", env, *bus],
                child_log),
    ]
    sim = procs[0]
    report: dict = {"env": env, "seed": seed, "autopilot": autopilot, "runtime": runtime, "checkpoint": str(checkpoint),
                    "start": list(start), "goal": list(goal)}
    try:
        if not ground.wait(lambda g: g.telemetry is not None and g.telemetry.autopilot != "unknown", 60):
            raise RuntimeError("the bridge never reported the autopilot's telemetry")
        if not ground.goal(*goal, timeout_s=60):
            raise RuntimeError("the pilot never took the goal")
        ground.send("arm")
        if not ground.wait(lambda g: g.telemetry.armed, 10):
            raise RuntimeError("the autopilot did not arm")
        ground.send("offboard")
        if not ground.wait(lambda g: g.telemetry.mode in ("OFFBOARD", "GUIDED"), 10):
            raise RuntimeError(f"the autopilot did not enter offboard/guided (mode {ground.telemetry.mode})")
        ground.send("resume")
        log(f"flying {env} from ({start[0]:.1f}, {start[1]:.1f}) to ({goal[0]:.1f}, {goal[1]:.1f}), "
            f"limit {limit_s:.0f} s")
        outcome = sim.record("outcome", limit_s + 30)
        report.update(outcome or {"outcome": "no-outcome"})
        ground.send("land")
        report["landed"] = ground.wait(lambda g: not g.telemetry.armed, 20)
        if ground.bridge is not None:
            report.update(setpoints=ground.bridge.setpoints, rejected=ground.bridge.rejected,
                          rejects=ground.bridge.rejects)
        report.update(modes=list(ground.modes), bridge_events=list(ground.events))
    finally:
        report["exit_codes"] = {p.name: p.stop() for p in procs}
        if recorder is not None:
            report["recorded"] = recorder.close()
        ground.close()
        session.close()
    return report
