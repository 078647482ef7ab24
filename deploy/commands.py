"""`navctl deploy ...`: the field-deployment commands (pilot, bridge,
sim-vehicle, control, goal, fly, record, watch, foxglove, replay)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from navctl.clikit import (ConnectOpt, InsecureOpt, JsonOpt, OutOpt, ZenohConfigOpt, bounded, command_group,
                           default_connect, fail, give_result, or_fail, progress, stop_on_signals)
from navctl.common.limits import within
from navctl.deploy.safety import BRIDGE_LIMITS as LIMITS
from navctl.deploy.safety import PILOT_RATE_HZ

deploy_app = command_group("Fly a trained policy: pilot, MAVLink bridge, simulated vehicle, ground control, "
                           "flight recorder.")
VehicleOpt = typer.Option(..., "--vehicle", help="the vehicle's id on the bus")
ListenOpt = typer.Option([], "--listen", help="Zenoh endpoint(s) to listen on as well")


def _session(connect: list[str], listen: list[str], zenoh_config: Optional[Path], insecure: bool, exposes: str):
    """The command's session; refused (one line, exit 2) where it would leave
    loopback unauthenticated without --insecure (`exposes`: what anyone could
    then do)."""
    import zenoh

    from navctl.common.wire.bus import Exposed, open_session

    try:
        return open_session("peer", listen, default_connect(connect, zenoh_config) if not listen else connect,
                            zenoh_config, insecure=insecure, exposes=exposes)
    except Exposed as e:
        fail(str(e))
    except zenoh.ZError as e:
        fail(f"cannot open the bus: {e}")


def _xy(text: str, what: str) -> tuple[float, float]:
    try:
        x, y = (within(what, float(v), -10_000.0, 10_000.0) for v in text.split(","))
    except ValueError:
        fail(f"{what} must be X,Y in metres (finite, within 10 km), got {text!r}")
    return x, y


def _check_vehicle(vehicle: str) -> None:
    from navctl.common.wire import protocol as P

    try:
        P.check_name("vehicle", vehicle)
    except P.ProtocolError as e:
        fail(str(e))


@deploy_app.command()
def pilot(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c",
                                               help="a run / checkpoint folder, or an exported .onnx file"),
          vehicle: str = VehicleOpt, goal: Optional[str] = typer.Option(None, help="X,Y (m); else from the bus"),
          runtime: str = typer.Option("torch", help="torch, or onnx (onnxruntime, no torch import)"),
          env: Optional[str] = typer.Option(None, "--env", help="a simulated scene to fly in, whose size then "
                                            "normalises the goal distance (default: as the model was trained)"),
          rate: float = bounded(10.0, PILOT_RATE_HZ, help="commands per second"),
          connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt,
          zenoh_config: Optional[Path] = ZenohConfigOpt, insecure: bool = InsecureOpt) -> None:
    """Fly the policy on the vehicle's observations; publish commands."""
    from navctl.deploy.pilot import Pilot, PilotConfig, PilotCore, load_policy

    _check_vehicle(vehicle)
    try:
        policy = load_policy(checkpoint_path, runtime)
        core = PilotCore(policy, PilotConfig(rate_hz=rate), env)
    except ValueError as e:   # CheckpointError included
        fail(str(e))
    stop = stop_on_signals()
    session = _session(connect, listen, zenoh_config, insecure, "feed this pilot observations and goals "
                       "(steering the vehicle) and read its commands")
    p = Pilot(session, vehicle, core, policy.step, _xy(goal, "--goal") if goal else None, log=typer.echo)
    typer.echo(f"pilot: {policy.cfg.algo.name} step {policy.step} ({runtime}, trained on "
               f"{policy.observation.scenes}) flying vehicle {vehicle!r}, {rate:g} commands/s; goal distance "
               f"normalised by {core.distance_scale:.2f} m ({core.scene})")
    p.run(stop)
    typer.echo(f"pilot: stopped after {core.decisions} decisions, {p.sent} commands, "
               f"{p.rejections.count} observations/goals refused")
    p.close()
    session.close()


@deploy_app.command()
def bridge(vehicle: str = VehicleOpt,
           mavlink: str = typer.Option(..., help="udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial "
                                                 "device (/dev/ttyACM0)"),
           baud: int = typer.Option(57600, help="serial links only"),
           autopilot: str = typer.Option("auto", help="px4, ardupilot, or auto (from its heartbeat)"),
           deadman: float = bounded(0.5, LIMITS["deadman_s"], help="s without a valid command before hold"),
           failsafe_after: float = bounded(3.0, LIMITS["failsafe_after_s"],
                                           help="s of deadman/fence hold before the mode request"),
           failsafe_mode: str = typer.Option("loiter", help="loiter or land"),
           max_speed: float = bounded(1.0, LIMITS["max_speed"], help="m/s"),
           max_yaw_rate: float = bounded(60.0, LIMITS["max_yaw_rate_deg"], help="deg/s"),
           fence_radius: float = bounded(50.0, LIMITS["fence_radius"], help="m from home (the first fix)"),
           fence_alt: float = bounded(10.0, LIMITS["fence_max_alt"], help="m above home"),
           setpoint_hz: float = bounded(20.0, LIMITS["setpoint_hz"], help="setpoint stream rate"),
           connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt,
           zenoh_config: Optional[Path] = ZenohConfigOpt, insecure: bool = InsecureOpt) -> None:
    """Pilot commands -> MAVLink setpoints, behind the deadman, clamps and
    geofence; ground control -> arming and modes; MAVLink -> telemetry."""
    from navctl.deploy import mavlink as M
    from navctl.deploy.bridge import Bridge, BridgeConfig

    _check_vehicle(vehicle)
    cfg = BridgeConfig(deadman_s=deadman, failsafe_after_s=failsafe_after, failsafe_mode=failsafe_mode,
                       setpoint_hz=setpoint_hz, max_yaw_rate_deg=max_yaw_rate, max_speed=max_speed,
                       fence_radius=fence_radius, fence_max_alt=fence_alt, autopilot=autopilot)
    try:
        cfg.validate()   # the hard limits again, for what the flags do not set
        link = M.connect(mavlink, cfg.system, cfg.component, baud)
    except (ValueError, OSError) as e:
        fail(str(e))
    stop = stop_on_signals()
    session = _session(connect, listen, zenoh_config, insecure, "command this vehicle: fly it, arm, disarm, "
                       "kill it")
    b = Bridge(session, vehicle, link, cfg, log=typer.echo)
    typer.echo(f"bridge: vehicle {vehicle!r} <-> {mavlink}, deadman {deadman:g} s, setpoints {setpoint_hz:g} Hz")
    b.run(stop)
    typer.echo(f"bridge: stopped; {b.setpoints} setpoints sent, {b.clamped} clamped, "
               f"rejected {dict(b.rejects) or 'nothing'}")
    b.close()
    link.close()
    session.close()


@deploy_app.command("sim-vehicle")
def sim_vehicle(env: str = typer.Option("B", "--env", help="scene: A, B, C or open"), vehicle: str = VehicleOpt,
                mavlink: Optional[str] = typer.Option(None, help="be a MAVLink autopilot on this link "
                                                                 "(e.g. udpin:127.0.0.1:14540); else obey the bus"),
                autopilot: str = typer.Option("px4", help="px4 or ardupilot conventions"),
                seed: int = typer.Option(0, help="start and goal as the env's episode of this seed"),
                start: Optional[str] = typer.Option(None, help="X,Y (m) instead"),
                yaw: Optional[float] = bounded(None, (-4.0, 4.0), help="start heading (rad, ENU)"),
                goal: Optional[str] = typer.Option(None, help="X,Y (m): for the outcome report"),
                height: int = bounded(36, (8, 1024)), width: int = bounded(64, (8, 1024)),
                obs_hz: float = bounded(10.0, (0.0, 100.0, True), help="observations per second"),
                timeout: Optional[float] = bounded(None, (0.0, 86_400.0, True),
                                                   help="s until the outcome is a timeout"),
                connect: list[str] = ConnectOpt, listen: list[str] = ListenOpt,
                zenoh_config: Optional[Path] = ZenohConfigOpt, insecure: bool = InsecureOpt) -> None:
    """A pybullet vehicle publishing observations like a real one; prints
    JSON lines (start, outcome) on stdout."""
    from navctl.common.sim.env import UAVNavEnv
    from navctl.deploy import mavlink as M
    from navctl.deploy.sim_vehicle import BusInput, MavlinkAutopilot, SimVehicle

    _check_vehicle(vehicle)
    if autopilot not in M.DIALECTS:
        fail(f"--autopilot must be px4 or ardupilot, got {autopilot!r}")
    try:
        if mavlink:
            M.check_url(mavlink)
        scene = UAVNavEnv(env, height=height, width=width)
        options = {k: v for k, v in (("start", start and _xy(start, "--start")), ("goal", goal and _xy(goal, "--goal")),
                                     ("yaw", yaw)) if v is not None}
        _, info = scene.reset(seed=seed, options=options)
    except ValueError as e:
        fail(str(e))
    stop = stop_on_signals()
    session = _session(connect, listen, zenoh_config, insecure, "command this simulated vehicle and read what "
                       "it sees")
    source = (MavlinkAutopilot(M.connect(mavlink, 1, 1), M.DIALECTS[autopilot], log=typer.echo) if mavlink
              else BusInput(session, vehicle, log=typer.echo))
    sim = SimVehicle(session, vehicle, scene, info["position"], info["yaw"], info["goal"], obs_hz)
    typer.echo(json.dumps({"event": "start", "env": scene.scene.key, "start": list(info["position"]),
                           "yaw": info["yaw"], "goal": list(info["goal"]), "input": mavlink or "bus"}))

    def outcome(s: SimVehicle, t: float) -> None:
        typer.echo(json.dumps({"event": "outcome", "outcome": s.outcome, "time_s": round(t, 2),
                               "path_m": round(s.path_m, 2), "position": [s.x, s.y]}))

    sim.run(source, stop, timeout_s=timeout, on_outcome=outcome)
    sim.close()
    source.close()
    session.close()


@deploy_app.command()
def control(action: str = typer.Argument(..., help="arm, disarm, offboard, hold, resume, land, kill or "
                                                  "handover (the next new pilot may take over)"),
            vehicle: str = VehicleOpt, connect: list[str] = ConnectOpt,
            zenoh_config: Optional[Path] = ZenohConfigOpt, insecure: bool = InsecureOpt) -> None:
    """Send one ground-control order to the vehicle's bridge."""
    from navctl.common.wire import protocol as P
    from navctl.deploy.ground import Ground

    _check_vehicle(vehicle)
    if action not in P.CONTROL_ACTIONS:
        fail(f"unknown action {action!r}; one of {', '.join(P.CONTROL_ACTIONS)}")
    session = _session(connect, [], zenoh_config, insecure, "forge ground orders for this vehicle")
    g = Ground(session, vehicle)
    reached = g.wait_for_listener("control")
    g.send(action)
    if reached:
        g.wait(lambda gr: gr.bridge is not None and f"control {action}" in gr.events, 2.0)
    typer.echo(f"{action} -> {vehicle}: " + ("acknowledged by the bridge" if f"control {action}" in g.events
                                             else "sent" if reached else "sent, but no bridge is listening"))
    g.close()
    session.close()
    if f"control {action}" not in g.events:
        raise typer.Exit(1)


@deploy_app.command("goal")
def goal_cmd(xy: str = typer.Argument(..., help="X,Y in metres (ENU, the vehicle's local frame)"),
             vehicle: str = VehicleOpt, timeout_s: float = bounded(10.0, (0.0, 3600.0, True), "--timeout"),
             connect: list[str] = ConnectOpt, zenoh_config: Optional[Path] = ZenohConfigOpt,
             insecure: bool = InsecureOpt) -> None:
    """Give the pilot a new goal (re-sent until its commands carry it)."""
    from navctl.deploy.ground import Ground

    _check_vehicle(vehicle)
    x, y = _xy(xy, "the goal")
    session = _session(connect, [], zenoh_config, insecure, "forge goals for this vehicle")
    g = Ground(session, vehicle)
    taken = g.goal(x, y, timeout_s)
    typer.echo(f"goal ({x:g}, {y:g}) -> {vehicle}: " + ("the pilot steers for it" if taken
                                                       else "no pilot confirmed it"))
    g.close()
    session.close()
    if not taken:
        raise typer.Exit(1)


@deploy_app.command()
def fly(env: str = typer.Option("B", "--env"), checkpoint_path: Optional[Path] = typer.Option(
            None, "--checkpoint", "-c", help="default: the scene's best-tested shipped model (else scene A's; `navctl models`)"),
        seed: int = typer.Option(0, help="the episode (start and goal) to fly"),
        autopilot: str = typer.Option("px4", help="px4 or ardupilot conventions for the simulated autopilot"),
        runtime: str = typer.Option("torch", help="torch, or onnx (pass the .onnx file as --checkpoint)"),
        record: Optional[Path] = typer.Option(None, help="also record the flight to this MCAP file"),
        verbose: bool = typer.Option(False, help="show every process's output"),
        as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """The whole chain on this machine: simulated sensors -> bus -> pilot ->
    bus -> bridge -> MAVLink -> simulated autopilot; prints the outcome."""
    from navctl.common.sim.scenes import scene_spec
    from navctl.deploy.fly import fly as run
    from navctl.deploy.pilot import load_policy

    try:
        key = scene_spec(env).key
    except ValueError as e:
        fail(str(e))
    if checkpoint_path is None:
        from navctl.deploy.models import ENV_VAR, for_scene

        checkpoint_path = for_scene(key)
        if checkpoint_path is None:
            fail(f"no shipped model found (in ${ENV_VAR} or the package's models/): pass --checkpoint RUN")
    try:
        cfg = load_policy(checkpoint_path, runtime).cfg
    except ValueError as e:
        fail(str(e))
    report = run(checkpoint_path, key, seed, autopilot, runtime, record, cfg.height, cfg.width, verbose,
                 progress(as_json))
    give_result(report, as_json, out, lambda: typer.echo(
        f"outcome: {report.get('outcome')} after {report.get('time_s', '?')} s, {report.get('path_m', '?')} m "
        f"flown; landed: {report.get('landed')}; {report.get('setpoints', 0)} setpoints, "
        f"{report.get('rejected', 0)} commands refused; modes {' -> '.join(report.get('modes', []))}"))
    if report.get("outcome") != "arrival":
        raise typer.Exit(1)


@deploy_app.command("record")
def record_cmd(vehicle: str = VehicleOpt, out: Path = typer.Option(..., "--out", "-o", help="flight.mcap"),
               seconds: Optional[float] = bounded(None, (0.0, 7 * 86_400.0, True),
                                                  help="stop after this long (default: Ctrl-C)"),
               connect: list[str] = ConnectOpt, zenoh_config: Optional[Path] = ZenohConfigOpt,
               insecure: bool = InsecureOpt) -> None:
    """Record the vehicle's observations, commands, control, telemetry and
    bridge events to MCAP (Foxglove opens it)."""
    from navctl.deploy.recorder import Recorder

    _check_vehicle(vehicle)
    stop = stop_on_signals()
    session = _session(connect, [], zenoh_config, insecure, "forge what this recorder logs")
    rec = Recorder(session, vehicle, out, typer.echo)
    typer.echo(f"recording vehicle {vehicle!r} to {out}")
    stop.wait(seconds)
    counts = rec.close()
    session.close()
    typer.echo(f"wrote {out}: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))


@deploy_app.command()
def watch(vehicle: str = VehicleOpt,
          every: float = bounded(0.5, (0.05, 10.0), help="seconds between redraws"),
          seconds: Optional[float] = bounded(None, (0.0, 7 * 86_400.0, True),
                                             help="stop after this long (default: Ctrl-C)"),
          connect: list[str] = ConnectOpt, zenoh_config: Optional[Path] = ZenohConfigOpt,
          insecure: bool = InsecureOpt) -> None:
    """A live terminal view of the vehicle: mode, pose, goal, the pilot's
    commands with sub-policy and attention, the bridge's safety state and
    refusals, stream rates; redrawn in place on a terminal, printed frame
    after frame otherwise."""
    import shutil
    import sys

    from navctl.deploy.watch import Watch

    _check_vehicle(vehicle)
    stop = stop_on_signals()
    session = _session(connect, [], zenoh_config, insecure, "forge what this view shows")
    view = Watch(session, vehicle)
    tty = sys.stdout.isatty()
    deadline = None if seconds is None else time.monotonic() + seconds
    try:
        while not stop.is_set():
            frame = view.render(shutil.get_terminal_size((100, 40)).columns)
            typer.echo(("\x1b[H\x1b[2J" if tty else "") + frame + ("" if tty else "\n"))
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                break
            stop.wait(every if left is None else min(every, left))
    finally:
        view.close()
        session.close()


@deploy_app.command()
def foxglove(vehicle: str = VehicleOpt,
             port: int = bounded(8765, (0, 65535), help="the WebSocket port (0: a free one, printed)"),
             host: str = typer.Option("127.0.0.1", help="the interface to serve on (0.0.0.0: every one)"),
             seconds: Optional[float] = bounded(None, (0.0, 7 * 86_400.0, True),
                                                help="stop after this long (default: Ctrl-C)"),
             connect: list[str] = ConnectOpt, zenoh_config: Optional[Path] = ZenohConfigOpt,
             insecure: bool = InsecureOpt) -> None:
    """The vehicle live in Foxglove: a WebSocket server with the flight
    recorder's channels and schemas (depth image, pose, goal, commands with
    attention, telemetry, bridge state)."""
    from navctl.deploy.live import LiveServer

    _check_vehicle(vehicle)
    if host not in ("127.0.0.1", "localhost", "::1") and not insecure:
        fail(f"--host {host} serves the vehicle's camera, pose and commands without authentication to anyone "
             "who can reach it (the Foxglove server has none): pass --insecure on a network you trust, or keep "
             "127.0.0.1 and tunnel (ssh -L 8765:127.0.0.1:8765)")
    stop = stop_on_signals()
    session = _session(connect, [], zenoh_config, insecure, "forge what this live view shows")
    live = or_fail(LiveServer, session, vehicle, host, port, typer.echo)
    stop.wait(seconds)
    counts = live.close()
    session.close()
    typer.echo("served " + (", ".join(f"{n} {k}" for k, n in sorted(counts.items())) or "nothing"))


@deploy_app.command()
def replay(flight: Path = typer.Argument(..., help="an MCAP file from `navctl deploy record`"),
           checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c"),
           runtime: str = typer.Option("torch"),
           env: Optional[str] = typer.Option(None, "--env", help="normalise the goal distance by this scene's "
                                             "size instead of what the recorded pilot used"),
           as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Re-run a pilot on the recorded observations and report where its
    decisions differ from the recorded commands."""
    from dataclasses import asdict

    from navctl.deploy.pilot import load_policy
    from navctl.deploy.recorder import replay as run

    try:
        report = run(flight, load_policy(checkpoint_path, runtime), env)
    except (ValueError, OSError) as e:   # CheckpointError included
        fail(str(e))
    if report.decisions == 0:   # "all of none replay" would pass for any file
        fail(f"{flight} holds no pilot commands to replay")
    if report.cut:
        typer.echo(f"warning: {flight} was not closed by its recorder: {report.cut}", err=True)

    def summary() -> None:
        typer.echo(f"{report.decisions} recorded decisions, {report.compared} replayed "
                   f"({report.missing_observations} without their observation): {report.differing} differ, "
                   f"max yaw-rate difference {report.max_yaw_rate_diff_deg:.2e} deg/s")
        for ex in report.examples[:5]:
            typer.echo(f"  decision {ex['decision']} (obs {ex['obs_seq']}): recorded {ex['recorded']}, "
                       f"replayed {ex['replayed']}")

    give_result({**asdict(report), "identical": report.identical}, as_json, out, summary)
    if not report.identical:
        raise typer.Exit(1)


def bench_deploy(samples: int = typer.Option(40, min=5, help="decisions timed per network and runtime"),
                 as_json: bool = JsonOpt, out: Optional[Path] = OutOpt) -> None:
    """Observation -> command -> MAVLink latency on loopback (p50, p99), cpu
    and paper networks, torch and onnxruntime pilots; and inference per step."""
    from navctl.deploy.bench import bench_deploy as run
    from navctl.deploy.bench import summary as line

    report = run(samples, log=progress(as_json))

    def summary() -> None:
        for r in report["results"]:
            typer.echo(line(r))
        typer.echo(f"goal: p99 observation -> MAVLink below one control period ({report['control_period_ms']:.0f} ms): "
                   f"{'met' if report['goal_met'] else 'NOT met'}")

    give_result(report, as_json, out, summary)


def models_cmd(as_json: bool = JsonOpt) -> None:
    """The shipped policies (in $NAVCTL_MODELS, then the package's models/)
    with the test figures of their EVAL.json."""
    from navctl.deploy.models import folders, shipped

    rows = shipped()

    def summary() -> None:
        w = max([len("model")] + [len(r["name"]) for r in rows]) + 2   # a variant's name is long
        typer.echo(f"{'model':<{w}}{'algo':<10}{'scene':<7}{'episodes':>9}{'success':>9}{'collision':>10}"
                   f"{'unseen layouts':>16}  folder")
        for r in rows:
            if "error" in r:
                typer.echo(f"{r['name']:<{w}}{r['error']}")
                continue
            far = r.get("unseen_layouts")
            unseen = f"{far['success_rate']:.0%}" if far else "-"
            typer.echo(f"{r['name']:<{w}}{r['algo']:<10}{r['env']:<7}{r['episodes']:>9}{r['success_rate']:>9.0%}"
                       f"{r['collision_rate']:>10.0%}{unseen:>16}  {r['path']}")
        if not rows:
            typer.echo(f"no models in {', '.join(map(str, folders()))}")

    give_result({"folders": [str(f) for f in folders()], "models": rows}, as_json, None, summary)


def export(checkpoint_path: Path = typer.Option(..., "--checkpoint", "-c", help="a run or checkpoint folder"),
           onnx: Optional[Path] = typer.Option(None, "--onnx", help="write one ONNX graph here"),
           policy: Optional[Path] = typer.Option(None, "--policy", help="write a policy-only checkpoint folder "
                                                                        "here (what models/ ships)")) -> None:
    """The acting networks alone: as one ONNX graph (config in its metadata)
    for `navctl deploy pilot --runtime onnx` on a computer without torch,
    and/or as a small checkpoint folder."""
    from navctl.common.algorithm import checkpoint
    from navctl.deploy.onnx_policy import export as run

    if onnx is None and policy is None:
        fail("say what to write: --onnx FILE and/or --policy DIR")
    try:
        if onnx is not None:
            meta = run(checkpoint_path, onnx)
            typer.echo(f"wrote {onnx} ({onnx.stat().st_size / 1e6:.1f} MB): {meta['config']['algo_name']} "
                       f"step {meta['step']}")
        if policy is not None:
            ck = checkpoint.save_policy(checkpoint_path, policy)
            size = sum(f.stat().st_size for f in ck.iterdir())
            typer.echo(f"wrote {policy} ({size / 1e6:.1f} MB)")
    except checkpoint.CheckpointError as e:
        fail(str(e))
