"""`navctl bench deploy`: how fast the field chain answers.

- inference: one pilot decision (window update + master + active
  sub-policy) with torch and with onnxruntime, cpu and paper networks;
- latency: a sensor's observation -> the pilot's command on the bus -> the
  bridge's MAVLink setpoint, all on loopback, pilot and bridge as their own
  processes (`navctl deploy pilot|bridge`), this process the sensor and the
  autopilot. A setpoint is matched to its decision by its yaw rate (each
  random frame gives a distinct one).

Networks have random weights: speed does not depend on training.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from navctl.common import runfolder
from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.agent import Agent
from navctl.common.algorithm.config import preset
from navctl.common.sim.bench import machine_info
from navctl.common.sim.observation import STATE_SIZE
from navctl.common.wire import protocol as P
from navctl.common.wire.bus import free_tcp_endpoint, open_session
from navctl.deploy import mavlink as M
from navctl.deploy.fly import free_udp_port
from navctl.deploy.ground import Ground
from navctl.deploy.onnx_policy import OnnxAgent, export

VEHICLE = "bench"


def _quantiles(xs: list[float]) -> dict[str, float]:
    xs = sorted(xs)
    return {"p50_ms": 1e3 * xs[len(xs) // 2], "p99_ms": 1e3 * xs[min(len(xs) - 1, int(0.99 * len(xs)))],
            "max_ms": 1e3 * xs[-1], "samples": len(xs)}


def _policy(folder: Path, name: str) -> tuple[Path, Path]:
    """A random-weight HTARADrQ checkpoint of a preset and its ONNX export."""
    cfg = preset(name, "htaradrq")
    run = folder / name
    checkpoint.save(run, 1, Agent.fresh(cfg).modules(), {}, {}, cfg,
                    observation=runfolder.normalisation_of("A", cfg))
    export(run, folder / f"{name}.onnx")
    return run, folder / f"{name}.onnx"


def inference(run: Path, onnx: Path, steps: int) -> dict[str, dict]:
    """Per-decision time of each runtime (one thread, as on a small computer:
    `load_agent` sets it for torch, `OnnxAgent` for onnxruntime)."""
    out = {}
    for runtime, agent in (("torch", checkpoint.load_agent(run)), ("onnx", OnnxAgent(onnx))):
        rng = np.random.default_rng(0)
        h, w = agent.window.shape[1:]
        frames = [rng.random((1, h, w), dtype=np.float32) for _ in range(8)]
        agent.reset({"depth": frames[0], "state": np.zeros(STATE_SIZE, np.float32)})
        times = []
        for k in range(steps):
            t = time.perf_counter()
            agent.observe({"depth": frames[k % 8], "state": np.zeros(STATE_SIZE, np.float32)})
            agent.act("eval")
            times.append(time.perf_counter() - t)
        out[runtime] = _quantiles(times[2:])
    return out


class _MavlinkEnd:
    """The autopilot side: heartbeats out, every setpoint in, time-stamped."""

    def __init__(self):
        self.port = free_udp_port()
        self.link = M.connect(f"udpin:127.0.0.1:{self.port}", 1, 1)
        self.setpoints: list[tuple[float, float]] = []   # (arrival time, yaw rate rad/s NED)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self.stop.is_set():
            m = self.link.recv_match(blocking=True, timeout=0.01)
            now = time.time()
            if m is not None and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoints.append((now, m.yaw_rate))
            if now >= next_hb and self.setpoints:
                self.link.mav.heartbeat_send(M.mav.MAV_TYPE_QUADROTOR, M.mav.MAV_AUTOPILOT_PX4, 1, 0, 4)
                next_hb = now + 1.0

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.link.close()


def latency(policy: Path, runtime: str, height: int, width: int, samples: int) -> dict:
    """Observation -> command and -> MAVLink setpoint, one decision per observation."""
    endpoint = free_tcp_endpoint()
    session = open_session("peer", listen=[endpoint])
    mav = _MavlinkEnd()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cli = [sys.executable, "-m", "navctl.cli", "deploy"]
    bus = ["--vehicle", VEHICLE, "--connect", endpoint]
    procs = [subprocess.Popen([*cli, "bridge", *bus, "--mavlink", f"udpout:127.0.0.1:{mav.port}"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
             subprocess.Popen([*cli, "pilot", "-c", str(policy), "--runtime", runtime, *bus, "--goal", "20,20"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    ground = Ground(session, VEHICLE)
    decided: dict[int, tuple[float, float]] = {}   # obs seq -> (time, yaw rate deg/s)

    def on_command(sample) -> None:
        c = P.decode(sample.payload.to_bytes(), "command")
        if not c.hold and c.obs_seq >= 0 and c.obs_seq not in decided:
            decided[c.obs_seq] = (time.time(), c.yaw_rate_deg)

    sub = session.declare_subscriber(P.VehicleKeys(VEHICLE).command, on_command)
    pub = P.publisher(session, P.VehicleKeys(VEHICLE).obs)
    rng = np.random.default_rng(1)
    sent: dict[int, float] = {}
    try:
        seq, resumed, deadline = 0, False, time.time() + 120
        while len(sent) < samples + 4 and time.time() < deadline:
            depth = rng.uniform(0.3, 10.0, (height, width)).astype(np.float32)
            now = time.time()
            pub.put(P.encode(P.Observation(VEHICLE, seq, now, depth, 10.0, np.array([0.0, 0.0, 1.5]), 0.0)))
            if resumed:
                sent[seq] = now
            elif decided and ground.wait_for_listener("control", 0.1):
                ground.send("resume")
                resumed = True
            seq += 1
            time.sleep(max(0.0, now + 0.5 - time.time()))  # one decision per observation (dt = 0.5 s)
        time.sleep(0.5)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(20)
        sub.undeclare()
        ground.close()
        session.close()
        mav.close()
    to_cmd, to_mav = [], []
    setpoints = mav.setpoints
    for s, t_obs in sorted(sent.items())[4:]:     # the first few warm up
        if s not in decided:
            continue
        t_cmd, rate = decided[s]
        to_cmd.append(t_cmd - t_obs)
        want = -math.radians(max(-60.0, min(60.0, rate)))
        match = next((t for t, y in setpoints if t >= t_cmd - 0.05 and abs(y - want) < 1e-6), None)
        if match is not None:
            to_mav.append(match - t_obs)
    return {"obs_to_command": _quantiles(to_cmd) if to_cmd else None,
            "obs_to_mavlink": _quantiles(to_mav) if to_mav else None,
            "observations": len(sent), "decisions_seen": sum(s in decided for s in sent)}


def bench_deploy(samples: int = 40, inference_steps: int = 200, log=print) -> dict:
    report: dict = {"machine": machine_info(), "samples": samples, "results": [],
                    "control_period_ms": 500.0, "setpoint_period_ms": 50.0}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("cpu", "paper"):
            cfg = preset(name, "htaradrq")
            run, onnx = _policy(Path(tmp), name)
            inf = inference(run, onnx, inference_steps if name == "cpu" else inference_steps // 4)
            for runtime, policy in (("torch", run), ("onnx", onnx)):
                log(f"{name} network, {runtime}: measuring {samples} decisions on loopback ...")
                row = {"preset": name, "runtime": runtime, "frames": f"{cfg.height}x{cfg.width}",
                       "inference": inf[runtime], **latency(policy, runtime, cfg.height, cfg.width, samples)}
                report["results"].append(row)
    p99 = [r["obs_to_mavlink"]["p99_ms"] for r in report["results"] if r["obs_to_mavlink"]]
    report["goal_met"] = bool(p99) and len(p99) == len(report["results"]) and max(p99) < report["control_period_ms"]
    return report


def summary(r: dict) -> str:
    inf, cmd, mav = r["inference"], r["obs_to_command"], r["obs_to_mavlink"]
    fmt = lambda q: "-" if q is None else f"p50 {q['p50_ms']:.1f} / p99 {q['p99_ms']:.1f} ms"  # noqa: E731
    return (f"{r['preset']:<6}{r['runtime']:<6} inference {inf['p50_ms']:.2f} ms (p99 {inf['p99_ms']:.2f}); "
            f"obs->command {fmt(cmd)}; obs->MAVLink {fmt(mav)} ({r['decisions_seen']}/{r['observations']} decided)")
