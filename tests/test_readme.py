"""Every command of the README, executed: the fast ones as written, the long
ones with small budgets (fewer steps and episodes, tiny networks), the ones
that name a real vehicle's hardware or the default port with a loopback
stand-in. `AS_RUN` says, for each README line, what runs; a README line it
does not know fails the first test, so an example cannot rot unnoticed."""

from __future__ import annotations

import asyncio
import json
import os
import re
import shlex
import signal
import struct
import subprocess
import time
from pathlib import Path

from test_cli import NAVCTL

from navctl.common.algorithm import checkpoint
from navctl.common.threads import decide
from navctl.common.wire.bus import free_tcp_endpoint
from navctl.deploy.fly import free_udp_port

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"

TINY = ("--set height=16 --set width=24 --set batch_size=8 --set net.filters=8 --set net.lstm_hidden=16 "
        "--set net.hidden=32 --set net.master_hidden=32 --set net.strides=[2,1,1,1]")
SMALL = f"--set seed_steps=100 --set eval_every=200 --set eval_episodes=2 {TINY}"
EP, PORT, MAVLINK = "{ep}", "{port}", "{mavlink}"   # filled in per test: free loopback endpoints

# README line -> what the test runs (None: not run here, with the reason)
AS_RUN: dict[str, str | None] = {
    "make run": None,    # the main job: test_readme_main_job runs its command with a small budget
    "make test": None,   # this suite
    "navctl env list": "navctl env list",
    "navctl env show --env B --out b.png": "navctl env show --env B --out b.png",
    "navctl env rollout --env A --policy greedy --episodes 100 --json":
        "navctl env rollout --env A --policy greedy --episodes 5 --json",
    "navctl train --algo htaradrq --env B --out runs/h-B":
        f"navctl train --algo htaradrq --env B --out runs/h-B --steps 300 {SMALL}",
    "navctl train --serial --algo drq --env A --steps 30000 --out runs/d-A":
        f"navctl train --serial --algo drq --env A --steps 300 --out runs/d-A {SMALL}",
    "navctl train --resume --out runs/h-B": "navctl train --resume --out runs/h-B --steps 400",
    "navctl eval --checkpoint runs/h-B --env B --episodes 100": "navctl eval --checkpoint runs/h-B --env B --episodes 3",
    "navctl plot curves runs/h-B runs/d-A --out curves.png": "navctl plot curves runs/h-B runs/d-A --out curves.png",
    "navctl zenoh-config --deployment bus/ --router-host ROUTER-HOST":
        f"navctl zenoh-config --deployment bus/ --router-host 127.0.0.1 --listen-host 127.0.0.1 --port {PORT}",
    "navctl router --zenoh-config bus/router.json5": "navctl router --zenoh-config bus/router.json5",
    "navctl learner up --run exp1 --env A,B,C --out runs/exp1 --zenoh-config bus/learner.json5 [--device cuda]":
        f"navctl learner up --run exp1 --env A,B,C --out runs/exp1 --zenoh-config bus/learner.json5 --steps 800 "
        f"--local-actors 3 {SMALL}",
    "navctl actors --n 8 --run exp1 --env A,B,C --zenoh-config bus/actor.json5":
        "navctl actors --n 3 --run exp1 --env A,B,C --zenoh-config bus/actor.json5",
    "navctl status --run exp1 --zenoh-config bus/learner.json5":
        "navctl status --run exp1 --zenoh-config bus/learner.json5 --json --wait 2",
    "navctl deploy fly --env A": "navctl deploy fly --env A --record flight.mcap --out fly.json",
    "navctl models": "navctl models",
    "navctl deploy pilot --vehicle uav1 --checkpoint models/htaradrq-B-cpu":
        f"navctl deploy pilot --vehicle uav1 --checkpoint models/htaradrq-B-cpu --connect {EP}",
    "navctl deploy bridge --vehicle uav1 --mavlink /dev/ttyACM0 --baud 921600":
        f"navctl deploy bridge --vehicle uav1 --mavlink {MAVLINK} --connect {EP}",
    "navctl deploy control --vehicle uav1 arm": f"navctl deploy control --vehicle uav1 arm --connect {EP}",
    "navctl deploy watch --vehicle uav1": f"navctl deploy watch --vehicle uav1 --connect {EP} --seconds 3",
    "navctl deploy foxglove --vehicle uav1": f"navctl deploy foxglove --vehicle uav1 --connect {EP} --port 0",
    "navctl export --checkpoint models/htaradrq-B-cpu --onnx policy.onnx":
        "navctl export --checkpoint models/htaradrq-B-cpu --onnx policy.onnx",
}


def readme_commands() -> list[str]:
    """The command lines of the README's bash blocks, comments cut."""
    lines, inside = [], False
    for line in README.read_text().splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```bash"
            continue
        if inside and (cmd := line.split("#", 1)[0].strip()):
            lines.append(" ".join(cmd.split()))
    return lines


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


class Shell:
    """README commands in one working folder (models/ reachable as in the
    repository), `navctl` the installed one, each with the loopback
    endpoints filled in."""

    def __init__(self, cwd: Path, **slots: str):
        self.cwd, self.slots = cwd, slots
        (cwd / "models").symlink_to(ROOT / "models")
        self.env = {**os.environ, "PATH": f"{Path(NAVCTL).parent}:{os.environ['PATH']}", "COLUMNS": "120"}
        self.background: list[subprocess.Popen] = []

    def argv(self, readme_line: str) -> list[str]:
        run = AS_RUN[readme_line]
        assert run is not None
        return shlex.split(run.format(**self.slots))

    def run(self, readme_line: str, timeout_s: float = 240, codes: tuple[int, ...] = (0,)
            ) -> subprocess.CompletedProcess:
        proc = subprocess.run(self.argv(readme_line), cwd=self.cwd, env=self.env, capture_output=True, text=True,
                              timeout=timeout_s)
        assert proc.returncode in codes, f"{readme_line}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        return proc

    def start(self, readme_line: str | list[str]) -> subprocess.Popen:
        argv = self.argv(readme_line) if isinstance(readme_line, str) else readme_line
        p = subprocess.Popen(argv, cwd=self.cwd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, start_new_session=True)  # a group of its own: stop() reaches its children
        self.background.append(p)
        return p

    def stop(self) -> None:
        """Ctrl-C to each command, as a user stops it; then SIGKILL to each
        one's process group, so nothing it started outlives the test."""
        for p in reversed(self.background):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in self.background:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:  # the group is gone: everything in it ended
                pass
            p.wait()


async def foxglove_client(port: int, seconds: float) -> dict:
    """A Foxglove WebSocket client (the protocol Foxglove itself speaks):
    subscribes to every advertised channel and counts what arrives."""
    import websockets

    advertised, ids, messages, sample = {}, {}, {}, {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        deadline = time.time() + seconds
        while (left := deadline - time.time()) > 0:
            try:
                m = await asyncio.wait_for(ws.recv(), left)
            except asyncio.TimeoutError:
                break
            if isinstance(m, str):
                doc = json.loads(m)
                if doc["op"] == "advertise":
                    for c in doc["channels"]:
                        advertised[c["topic"]], ids[c["id"]] = json.loads(c["schema"]), c["topic"]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": cid, "channelId": cid} for cid in ids]}))
            elif m[0] == 1:   # message data: opcode, subscription id, log time, payload
                topic = ids[struct.unpack_from("<I", m, 1)[0]]
                messages[topic] = messages.get(topic, 0) + 1
                sample[topic] = json.loads(m[13:])
    return {"advertised": advertised, "messages": messages, "sample": sample}


def test_every_readme_command_is_run_by_a_test():
    """A command added to the README, or changed there, must be added here."""
    lines = readme_commands()
    assert len(lines) >= 20
    assert set(lines) == set(AS_RUN), (sorted(set(lines) - set(AS_RUN)), sorted(set(AS_RUN) - set(lines)))
    # each run is the README's command with budgets and endpoints changed, never another command
    for line, run in AS_RUN.items():
        if run is not None:
            assert run.split()[:2] == line.split()[:2], line


def make_run(run_dir: Path, *variables: str) -> tuple[list[str], list[str]]:
    """`make run`'s two commands, for a new run and a resume, as make expands
    them (`make -n`, which runs nothing) with `variables` on its command line."""
    env = {k: v for k, v in os.environ.items()   # as on a fresh shell: no variables from a `make test` around us
           if k not in ("VARIANT", "REPLAY_RATIO", "ACTORS", "RUN_DIR", "MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    shown = subprocess.run(["make", "-n", "-s", "run", f"RUN_DIR={run_dir}", *variables], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=60, check=True).stdout
    fresh = re.search(r"else \\\n\s+\S+/bin/(navctl train .*?); \\\n\s*fi", shown, re.S).group(1)
    resume = re.search(r"then \\\n\s+\S+/bin/(navctl train --resume .*?); \\", shown).group(1)
    return shlex.split(fresh.replace("\\\n", " ")), shlex.split(resume)


def test_readme_main_job_runs_as_make_run_would(tmp_path):
    """`make run`'s command (as make expands it) with a small budget: a
    learner and two actor processes (plus an evaluator) on a loopback bus
    train, evaluate and checkpoint; then `make run`'s resume command
    continues the run, and `make run VARIANT=paper`'s refuses to resume it
    as the paper's form."""
    run, env = tmp_path / "main", Shell(tmp_path).env
    fresh, resume = make_run(run)
    first = fresh + ["--steps", "500", *shlex.split(SMALL.replace("eval_every=200", "eval_every=300"))]
    assert first[:2] == ["navctl", "train"] and "--variant" in first and "replay_ratio=0.25" in first
    proc = subprocess.run(first, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "with 2 actor process(es)" in proc.stdout and "checkpoint at step" in proc.stdout
    # the learner leaves the 2 actors and the evaluator their cores, and splits the rest
    # between its sub-policies' and its master's update threads
    plan = decide("learner", others=3, elsewhere=0)
    assert re.search(rf"learner: \d+ torch thread\(s\) for each of its 2 update threads \({plan.cores} core\(s\) "
                     r"less 3 busy process\(es\) beside it", proc.stdout) and "replay ratio 0.25" in proc.stdout
    c = checkpoint.read_state(run)["state"]["counters"]
    assert c["env_steps"] >= 500 and c["episodes"] > 0 and c["master_updates"] > 0
    # the samples-per-insert limiter: a quarter of an update per env step after the
    # seed phase (100), within its slack of 500 transitions
    assert 0 < sum(c["sub_updates"]) <= 0.25 * (c["env_steps"] - 100 + 500)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any(r["kind"] == "eval" and r["episodes"] == 2 for r in records)
    assert re.search(r"eval @ \d+ on A: success \d+%", proc.stdout), "the log names each evaluation's scene"
    assert any(r["kind"] == "train" and r["lost_batches"] == 0 for r in records)
    # the serial loop's episode records and progress fields, rebuilt from the actors' stream
    episodes = [r for r in records if r["kind"] == "episode"]
    assert episodes and all(r["outcome"] in ("arrival", "crash", "timeout") and r["length"] > 0
                            and r["actor"].startswith("actor-") for r in episodes), episodes[:3]
    assert len(episodes) + records[-1]["partial_episodes"] >= 0.8 * c["episodes"]
    assert re.search(r"ep +\d+  success +(\d+%|-)  crash +(\d+%|-)  return +([-+][\d.]+|-) .* eta ", proc.stdout)
    assert json.loads((run / "run.json").read_text())["mode"] == "distributed"
    # resumed to a larger budget: the new evaluator's catch-up at once repeats the
    # 300-step boundary the first run evaluated, and that repeat is not logged
    before = {r["step"] // 300 for r in records if r["kind"] == "eval"}
    refused = subprocess.run(make_run(run, "VARIANT=paper", "REPLAY_RATIO=1")[1], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "trains with the fast variant: --resume keeps it (--variant paper refused" \
        in refused.stderr, refused.stderr
    proc = subprocess.run(resume + ["--steps", str(c["env_steps"] + 400)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "resumed" in proc.stdout and "checkpoint at step" in proc.stdout
    evals = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [r for r in evals if r["kind"] == "eval"]
    assert all(r["env"] == "A" for r in evals) and max(r["step"] for r in evals) > c["env_steps"], "evaluated after"
    boundaries = [r["step"] // 300 for r in evals]
    assert len(boundaries) == len(set(boundaries)), f"one evaluation per boundary: {[r['step'] for r in evals]}"
    repeats = re.findall(r"eval @ (\d+) on A: a repeat of the one logged at this 300-step boundary", proc.stdout)
    assert all(int(step) // 300 in before for step in repeats), "only boundaries evaluated before are repeats"


def test_readme_environments(tmp_path):
    sh = Shell(tmp_path)
    listing = sh.run("navctl env list").stdout
    assert all(name in listing for name in ("A", "B", "C", "open"))
    sh.run("navctl env show --env B --out b.png")
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"
    rollout = json.loads(sh.run("navctl env rollout --env A --policy greedy --episodes 100 --json").stdout)
    assert rollout["episodes"] == 5 and 0 <= rollout["success_rate"] <= 1
    for block in python_blocks():
        proc = subprocess.run([str(Path(NAVCTL).with_name("python")), "-c", block], cwd=tmp_path,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, block + proc.stderr[-2000:]


def test_readme_training(tmp_path):
    sh = Shell(tmp_path)
    sh.run("navctl train --algo htaradrq --env B --out runs/h-B")
    sh.run("navctl train --serial --algo drq --env A --steps 30000 --out runs/d-A")
    resumed = sh.run("navctl train --resume --out runs/h-B").stdout   # the run is at its (tiny) budget
    assert "is at its budget" in resumed and "nothing to do" in resumed
    result = sh.run("navctl eval --checkpoint runs/h-B --env B --episodes 100").stdout
    assert "success" in result and "3 episodes" in result
    sh.run("navctl plot curves runs/h-B runs/d-A --out curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"


def test_readme_distributed_across_machines_on_loopback(tmp_path):
    """The secured set: router, learner, three actor processes on A, B and C,
    status from outside; the learner reaches its budget."""
    sh = Shell(tmp_path, port=free_tcp_endpoint().rsplit(":", 1)[1])
    try:
        sh.run("navctl zenoh-config --deployment bus/ --router-host ROUTER-HOST")
        router = sh.start("navctl router --zenoh-config bus/router.json5")
        assert "listening on" in router.stdout.readline()
        learner = sh.start("navctl learner up --run exp1 --env A,B,C --out runs/exp1 --zenoh-config bus/learner.json5 "
                           "[--device cuda]")
        sh.start("navctl actors --n 8 --run exp1 --env A,B,C --zenoh-config bus/actor.json5")
        deadline, versions, envs = time.time() + 120, [], set()
        while time.time() < deadline and learner.poll() is None \
                and not (versions and max(versions) > 0 and envs >= {"A", "B", "C"}):
            proc = subprocess.run(sh.argv("navctl status --run exp1 --zenoh-config bus/learner.json5"),
                                  cwd=tmp_path, env=sh.env, capture_output=True, text=True, timeout=60)
            doc = json.loads(proc.stdout) if proc.returncode == 0 else {}
            versions += [doc["learner"]["version"]] if doc.get("learner") else []
            envs |= {a["env"] for a in doc.get("actors", []) if a.get("role") == "train"}
        assert versions and max(versions) > 0 and envs >= {"A", "B", "C"}, (versions, envs)
        assert learner.wait(240) == 0
    finally:
        sh.stop()
    assert (tmp_path / "runs" / "exp1" / "checkpoints" / "latest").is_file()


def test_readme_flying(tmp_path):
    """The whole chain; the shipped policies; pilot, bridge and ground
    control as on a real vehicle's bus (a simulated autopilot on loopback
    MAVLink instead of /dev/ttyACM0, a free port instead of 7447); export."""
    port = free_udp_port()
    sh = Shell(tmp_path, ep=free_tcp_endpoint(), mavlink=f"udpout:127.0.0.1:{port}")
    # sim sensors -> bus -> pilot -> bus -> bridge -> MAVLink -> sim autopilot, each its own
    # process; exit 1 would say the vehicle crashed (a policy's miss, on a busy machine's real-time chain)
    fly = sh.run("navctl deploy fly --env A", codes=(0, 1)).stdout
    assert re.search(r"outcome: (arrival|crash|timeout) after", fly) and "landed: True" in fly
    r = json.loads((tmp_path / "fly.json").read_text())
    assert r["outcome"] in ("arrival", "crash") and r["landed"] is True
    assert r["modes"][-2:] == ["OFFBOARD", "LAND"] and r["rejected"] == 0
    assert all(code == 0 for code in r["exit_codes"].values()), r["exit_codes"]
    assert r["recorded"]["observation"] > 30 and r["recorded"]["command"] > 30
    assert {"control arm", "control offboard", "control resume", "active", "control land"} <= set(r["bridge_events"])
    from mcap.reader import make_reader

    with open(tmp_path / "flight.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert "foxglove.RawImage" in {s.name for s in summary.schemas.values()}
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    # the recording holds the pilot's normalisation (A's size): replayed with no --env, decision for decision
    model = ["-c", str(ROOT / "models" / "htaradrq-A-cpu")]
    rep = subprocess.run([NAVCTL, "deploy", "replay", "flight.mcap", *model, "--json"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    back = json.loads(rep.stdout)
    assert back["identical"] and back["decisions"] >= 10 and back["missing_observations"] == 0
    # the same policy normalised as in another scene does differ, and says where
    other = subprocess.run([NAVCTL, "deploy", "replay", "flight.mcap", *model, "--env", "B"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
    assert other.returncode == 1 and "differ" in other.stdout
    assert "htaradrq-B-cpu" in sh.run("navctl models").stdout
    try:
        sh.start([NAVCTL, "deploy", "sim-vehicle", "--env", "B", "--vehicle", "uav1", "--listen", sh.slots["ep"],
                  "--mavlink", f"udpin:127.0.0.1:{port}"])   # the vehicle: its sensors and autopilot
        sh.start("navctl deploy pilot --vehicle uav1 --checkpoint models/htaradrq-B-cpu")
        sh.start("navctl deploy bridge --vehicle uav1 --mavlink /dev/ttyACM0 --baud 921600")
        deadline = time.time() + 90
        while True:
            proc = subprocess.run(sh.argv("navctl deploy control --vehicle uav1 arm"), cwd=tmp_path, env=sh.env,
                                  capture_output=True, text=True, timeout=60)
            if "acknowledged by the bridge" in proc.stdout or time.time() > deadline:
                break
        assert proc.returncode == 0 and "acknowledged by the bridge" in proc.stdout, proc.stdout + proc.stderr
        bus = ["--vehicle", "uav1", "--connect", sh.slots["ep"]]
        for order in (["goal", "1.0,2.5"], ["control", "offboard"], ["control", "resume"]):   # B's seed-0 goal
            done = subprocess.run([NAVCTL, "deploy", *order, *bus], capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, done.stdout + done.stderr
        live = sh.start("navctl deploy foxglove --vehicle uav1")
        port_line = live.stdout.readline()
        received = asyncio.run(foxglove_client(int(port_line.split("ws://127.0.0.1:")[1].split()[0]), 4.0))
        frames = sh.run("navctl deploy watch --vehicle uav1").stdout.split("navctl deploy watch - vehicle uav1")
        print(frames[-1])
        last = frames[-1]
        assert len(frames) >= 5 and "vehicle   px4 OFFBOARD ARMED" in last and "bridge    ACTIVE" in last
        # the pilot flies toward the goal; by the last frame it may have reached it and hold there
        flies = r"pilot     yaw rate +[-+]\d+\.\d deg/s  speed 1\.00 m/s  sub-policy \d"
        flying = [f for f in frames if re.search(flies, f)]
        assert flying and re.search(r"attention .{4}  (\d\.\d\d ){4}", flying[-1]), last
        assert re.search(r"pilot     (yaw rate|HOLD \(arrived\))", last) and "goal      (1.00, 2.50)" in last, last
        assert float(re.search(r"observation (\d+\.\d)/s", last).group(1)) > 5 and "decisions (newest last)" in last
        # Foxglove: the recorder's channels and schemas, and live messages on each stream of a flight
        from navctl.deploy.recorder import channels

        assert received["advertised"] == {topic: schema for topic, schema in channels("uav1").values()}
        counts = received["messages"]
        print("foxglove messages received in 4 s:", counts)
        assert all(counts.get(f"/uav1/{c}", 0) > 0 for c in ("depth", "observation", "command", "telemetry", "bridge",
                                                              "pose", "path", "goal_pose"))
        depth = received["sample"]["/uav1/depth"]
        assert depth["encoding"] == "32FC1" and (depth["height"], depth["width"]) == (36, 64)
        command = received["sample"]["/uav1/command"]
        assert len(command["attention"]) == 4 and command["goal"] == [1.0, 2.5]
    finally:
        sh.stop()
    sh.run("navctl export --checkpoint models/htaradrq-B-cpu --onnx policy.onnx")
    assert (tmp_path / "policy.onnx").stat().st_size > 100_000
