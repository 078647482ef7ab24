"""The secured bus: a `navctl router` with user/password authentication and
navctl's access-control rules, real clients on loopback."""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
import zenoh
from test_cli import NAVCTL

from navctl.common.wire import protocol as P
from navctl.common.wire.bus import free_tcp_endpoint, open_session, secure_config

USERS = {"learner": "l-secret", "actor": "a-secret", "pilot": "p-secret", "ground": "g-secret",
         "vehicle": "v-secret"}


def client(tmp_path, endpoint: str, user: str | None, password: str | None = None) -> zenoh.Session:
    return open_session("client", connect=[endpoint], config_file=client_file(tmp_path, endpoint, user, password))


def client_file(tmp_path, endpoint: str, user: str | None, password: str | None = None):
    """A client config file for a user (None: without credentials)."""
    role = user if user in ("learner", "actor", "pilot", "ground", "vehicle") else "actor"
    cfg = secure_config(role, "usrpwd", endpoints=[endpoint], user=user or "", password=password or "")
    if user is None:
        del cfg["transport"]
    path = tmp_path / f"{user}-{time.monotonic_ns()}.json5"
    path.write_text(json.dumps(cfg))
    return path


def collect(session: zenoh.Session, key: str) -> list[bytes]:
    got: list[bytes] = []
    session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got


@pytest.fixture()
def router(tmp_path):
    endpoint = free_tcp_endpoint()
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    cfg = tmp_path / "router.json5"
    cfg.write_text(json.dumps(secure_config("router", "usrpwd", endpoints=[endpoint], dictionary_file=str(users))))
    proc = subprocess.Popen([NAVCTL, "router", "--listen", endpoint, "--zenoh-config", str(cfg)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "listening on" in proc.stdout.readline()
    yield endpoint
    proc.terminate()
    proc.wait(timeout=20)


def test_acl_lets_each_role_do_its_part_only(tmp_path, router):
    keys = P.Keys("sec")
    learner = client(tmp_path, router, "learner", USERS["learner"])
    actor = client(tmp_path, router, "actor", USERS["actor"])
    other_actor = client(tmp_path, router, "actor", USERS["actor"])  # a session sees its own puts: use another
    pilot = client(tmp_path, router, "pilot", USERS["pilot"])
    vehicle = client(tmp_path, router, "pilot", USERS["pilot"])
    # publishers declared (with navctl's QoS) before anyone subscribes, as
    # processes do in any order: they must still hear of the subscribers
    exp_pub = P.publisher(actor, keys.experience("a-0"))
    forged_pub = P.publisher(actor, keys.weights)
    weights_pub = learner.declare_publisher(keys.weights)
    time.sleep(0.5)
    learner_exp, learner_weights = collect(learner, keys.experience_all), collect(learner, keys.weights)
    actor_weights = collect(other_actor, keys.weights)
    vehicle_cmds = collect(vehicle, f"{P.VEHICLE_ROOT}/v1/cmd")
    actor_cmds = collect(other_actor, f"{P.VEHICLE_ROOT}/v1/cmd")
    time.sleep(1.0)
    exp_pub.put(b"exp")                                 # allowed
    forged_pub.put(b"forged weights")                   # only the learner publishes weights
    weights_pub.put(b"real weights")                    # allowed
    for s in (actor, learner):                          # vehicle keys are closed to both
        s.put(f"{P.VEHICLE_ROOT}/v1/cmd", b"forged command")
    pilot.put(f"{P.VEHICLE_ROOT}/v1/cmd", b"pilot command")  # the vehicle side may
    deadline = time.time() + 5
    while time.time() < deadline and not (learner_exp and actor_weights and vehicle_cmds):
        time.sleep(0.05)
    time.sleep(0.5)  # anything forged would have arrived by now
    assert learner_exp == [b"exp"]
    assert actor_weights == [b"real weights"]
    assert learner_weights == [b"real weights"]
    assert vehicle_cmds == [b"pilot command"]
    assert actor_cmds == []  # actors cannot even listen to vehicle keys
    for s in (learner, actor, other_actor, pilot, vehicle):
        s.close()


def test_without_credentials_nothing_gets_in_or_out(tmp_path, router):
    keys = P.Keys("sec")
    for user, password in ((None, None), ("actor", "wrong")):
        with pytest.raises(zenoh.ZError):  # a client is refused at the door
            client(tmp_path, router, user, password)
    learner = client(tmp_path, router, "learner", USERS["learner"])
    got_exp = collect(learner, keys.experience_all)
    # a peer without credentials opens (peers do not need a link to start), but the router never lets it in
    stranger = open_session("peer", connect=[router])
    got_weights = collect(stranger, keys.weights)
    time.sleep(1.5)
    stranger.put(keys.experience("intruder"), b"junk")
    learner.put(keys.weights, b"real weights")
    time.sleep(1.5)
    assert got_exp == [] and got_weights == []
    stranger.close()
    learner.close()


def _openssl(*args: str, cwd) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _issue(d, ca: str, name: str) -> None:
    """A key and certificate for `name` (its common name, and SAN localhost) signed by `ca`."""
    ext = d / f"{name}.ext"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}-key.pem", "-out", f"{name}.csr",
             "-subj", f"/CN={name}", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}-key.pem",
             "-CAcreateserial", "-days", "2", "-out", f"{name}.pem", "-extfile", ext.name, cwd=d)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificates")
def test_mtls_router_admits_certified_roles_only(tmp_path):
    d = tmp_path
    for ca in ("ca", "rogue-ca"):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}-key.pem", "-out", f"{ca}.pem",
                 "-days", "2", "-subj", f"/CN={ca}", cwd=d)
    for name in ("router", "learner", "actor"):
        _issue(d, "ca", name)
    _issue(d, "rogue-ca", "intruder")
    port = free_tcp_endpoint().rsplit(":", 1)[1]
    files = {}
    for role, name, ca in (("router", "router", "ca"), ("learner", "learner", "ca"), ("actor", "actor", "ca"),
                           ("actor", "intruder", "ca")):
        ep = f"tls/127.0.0.1:{port}" if role == "router" else f"tls/localhost:{port}"
        cfg = secure_config(role, "mtls", endpoints=[ep], ca=str(d / f"{ca}.pem"), cert=str(d / f"{name}.pem"),
                            key=str(d / f"{name}-key.pem"))
        files[name] = d / f"{name}.json5"
        files[name].write_text(json.dumps(cfg))
    proc = subprocess.Popen([NAVCTL, "router", "--zenoh-config", str(files["router"])], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        keys = P.Keys("tls")
        learner = open_session(config_file=files["learner"])
        actor = open_session(config_file=files["actor"])
        other = open_session(config_file=files["actor"])
        with pytest.raises(zenoh.ZError):  # a certificate from another CA is refused at the door
            open_session(config_file=files["intruder"])
        weights, experience = collect(other, keys.weights), collect(learner, keys.experience_all)
        time.sleep(1.0)
        actor.put(keys.weights, b"forged weights")
        actor.put(keys.experience("a-0"), b"exp")
        learner.put(keys.weights, b"real weights")
        deadline = time.time() + 5
        while time.time() < deadline and not (weights and experience):
            time.sleep(0.05)
        time.sleep(0.5)
        assert weights == [b"real weights"] and experience == [b"exp"]
        for s in (learner, actor, other):
            s.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_only_the_authenticated_pilot_commands_the_bridge(tmp_path, router):
    """A bridge (as user `vehicle`) on the secured bus, its MAVLink output
    watched: commands from anyone but the pilot never reach it, control from
    anyone but the ground station neither."""
    from test_deploy import VEHICLE, Autopilot, cmd, ctl

    ap = Autopilot()
    bridge = subprocess.Popen([NAVCTL, "deploy", "bridge", "--vehicle", VEHICLE, "--mavlink",
                               f"udpout:127.0.0.1:{ap.port}", "--zenoh-config",
                               str(client_file(tmp_path, router, "vehicle", USERS["vehicle"]))],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    keys = P.VehicleKeys(VEHICLE)
    sessions = {u: client(tmp_path, router, u, USERS[u]) for u in ("pilot", "ground", "actor", "learner")}
    stranger = open_session("peer", connect=[router])   # no credentials: never let in
    try:
        assert ap.messages("HEARTBEAT", 60), "the bridge never started"
        ap.heartbeat()
        bridge_states = collect(sessions["ground"], keys.bridge)
        deadline = time.time() + 20
        while not bridge_states and time.time() < deadline:
            time.sleep(0.05)
        assert bridge_states, "the ground station hears the bridge"
        sessions["actor"].put(keys.control, ctl("resume", time.time()))     # not the ground station
        time.sleep(0.5)
        seq = 0
        for _ in range(20):   # 2 s of forged commands from every side but the pilot
            for s in (sessions["ground"], sessions["actor"], sessions["learner"], stranger):
                s.put(keys.command, cmd(seq, time.time(), speed=1.0))
                seq += 1
            time.sleep(0.1)
        sessions["ground"].put(keys.control, ctl("resume", time.time()))    # now the bridge is active...
        for _ in range(10):                                                # ...but still no pilot
            for s in (sessions["ground"], sessions["actor"], sessions["learner"], stranger):
                s.put(keys.command, cmd(seq, time.time(), speed=1.0))
                seq += 1
            time.sleep(0.1)
        moving = [m for m in ap.messages("SET_POSITION_TARGET_LOCAL_NED", 0.5, 1000) if m.vx != 0.0]
        assert moving == [], "a command from someone other than the pilot reached MAVLink"
        last = P.decode(bridge_states[-1], "bridge_state")
        assert last.command_age == -1.0 and last.rejected == 0, "forged commands must not even reach the bridge"
        sessions["ground"].put(keys.control, ctl("resume", time.time()))
        for _ in range(20):   # the pilot's commands do get through
            sessions["pilot"].put(keys.command, cmd(seq, time.time(), speed=0.7))
            seq += 1
            time.sleep(0.05)
        moving = [m for m in ap.messages("SET_POSITION_TARGET_LOCAL_NED", 1.0, 1000) if m.vx != 0.0]
        assert moving and moving[-1].vx == pytest.approx(0.7)
    finally:
        bridge.terminate()
        bridge.wait(20)
        for s in (*sessions.values(), stranger):
            s.close()
        ap.close()


def test_a_liar_with_an_actors_credentials_changes_nothing(tmp_path, router):
    """The hostile peer of tests/test_hostile.py on the secured bus, as user
    `actor` (what a stolen actor password allows): learner and two actors
    train through the router; afterwards every process is alive, the weights
    finite, training going on, both actors on the learner's weights."""
    from test_distributed import TINY_SETS, Bus
    from test_hostile import attack, memory_mb, unharmed

    run, out = "sec-hostile", tmp_path / "run"
    files = {u: client_file(tmp_path, router, u, USERS[u]) for u in ("learner", "actor")}
    popen = lambda cmd: subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # noqa
    learner = popen([NAVCTL, "learner", "up", "--run", run, "--env", "open", "--out", str(out), "--zenoh-config",
                     str(files["learner"]), "--steps", "1000000", "--publish-every", "5", "--set", "seed_steps=100",
                     *TINY_SETS])
    actors = popen([NAVCTL, "actors", "--n", "2", "--run", run, "--env", "open", "--zenoh-config",
                    str(files["actor"]), "--prefix", "t", "--no-evaluators"])
    bus = Bus(router, run, client(tmp_path, router, "learner", USERS["learner"]))  # reads status and stats
    liar = client(tmp_path, router, "actor", USERS["actor"])
    try:
        procs = (learner, actors)
        bus.wait(lambda: bus.status and bus.status.updates > 0
                 and all(a in bus.stats and bus.stats[a].applied_version >= 2 for a in ("t-0", "t-1")), procs=procs)
        rss = memory_mb(learner.pid)
        current = next(r.ok for r in liar.get(bus.keys.weights, timeout=2.0) if r.ok is not None)
        lies = attack(liar, bus.keys, bus.status, bus.stats["t-0"], P.decode(current.payload.to_bytes(), "weights"),
                      16, 24)
        want = {"malformed": 3, "eval": 1, "sequence": 3, "contract": 6}
        bus.wait(lambda: all(bus.status.rejects.get(k, 0) >= n for k, n in want.items()), procs=procs)
        outcome = unharmed(bus, procs, learner.pid, rss, ("t-0", "t-1"), query=liar)
        print("hostile peer with an actor's credentials:", lies, outcome)
        assert {k: outcome["rejects"].get(k, 0) for k in want} == want
        assert outcome["actor_rejected"] == {"t-0": 0, "t-1": 0}, "forged weights and status never reach an actor"
    finally:
        liar.close()
        bus.close()
        for p in (learner, actors):
            p.terminate()
        for p in (learner, actors):
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()


def test_zenoh_config_deployment_makes_the_whole_secured_set(tmp_path):
    """`navctl zenoh-config --deployment` in one command: fresh passwords per
    role, files only their owner reads, a router that admits each role to
    its part only and refuses a wrong password."""
    import stat

    port = free_tcp_endpoint().rsplit(":", 1)[1]
    d = tmp_path / "bus"
    proc = subprocess.run([NAVCTL, "zenoh-config", "--deployment", str(d), "--router-host", "127.0.0.1",
                           "--listen-host", "127.0.0.1", "--port", port], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    files = {p.stem: p for p in d.iterdir()}
    assert set(files) == {"users", "router", "learner", "actor", "pilot", "ground", "vehicle"}
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files.values())
    passwords = [line.split(":", 1)[1] for line in files["users"].read_text().splitlines()]
    assert len(set(passwords)) == 5 and all(len(p) >= 32 for p in passwords)
    router = subprocess.Popen([NAVCTL, "router", "--zenoh-config", str(files["router"])], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on" in router.stdout.readline()
        keys = P.Keys("dep")
        learner, actor = (open_session(config_file=files[r]) for r in ("learner", "actor"))
        experience, weights = collect(learner, keys.experience_all), collect(open_session(
            config_file=files["actor"]), keys.weights)
        time.sleep(1.0)
        actor.put(keys.experience("a-0"), b"exp")
        actor.put(keys.weights, b"forged weights")
        deadline = time.time() + 5
        while time.time() < deadline and not experience:
            time.sleep(0.05)
        time.sleep(0.5)
        assert experience == [b"exp"] and weights == []
        wrong = json.loads(files["actor"].read_text())
        wrong["transport"]["auth"]["usrpwd"]["password"] = "guessed"
        (tmp_path / "wrong.json5").write_text(json.dumps(wrong))
        with pytest.raises(zenoh.ZError):
            open_session(config_file=tmp_path / "wrong.json5")
    finally:
        router.terminate()
        router.wait(timeout=20)


EXPOSED = [  # beyond loopback without authentication: refused before anything starts
    (["learner", "up", "--run", "r", "--out", "OUT", "--listen", "tcp/0.0.0.0:7447"], "feed this learner experience"),
    (["actors", "--n", "1", "--run", "r", "--connect", "tcp/192.0.2.1:7447"], "send these actors weights"),
    (["router"], "join every run and vehicle"),
    (["status", "--run", "r", "--connect", "tcp/192.0.2.1:7447"], "forge the status"),
    (["deploy", "bridge", "--vehicle", "v1", "--mavlink", "udpout:127.0.0.1:9", "--listen", "tcp/0.0.0.0:7448"],
     "command this vehicle"),
    (["deploy", "control", "hold", "--vehicle", "v1", "--connect", "tcp/192.0.2.1:7447"], "forge ground orders"),
    (["deploy", "foxglove", "--vehicle", "v1", "--host", "0.0.0.0"], "camera, pose and commands"),
]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("args,words", EXPOSED, ids=[a[0] if a[0] != "deploy" else a[1] for a, _ in EXPOSED])
def test_an_unauthenticated_bus_beyond_loopback_needs_insecure(tmp_path, args, words):
    """The command line refuses, in one line naming what anyone on the network
    could do; nothing listens, nothing connects (192.0.2.0/24 is TEST-NET-1)."""
    from typer.testing import CliRunner

    from navctl.cli import app

    result = CliRunner().invoke(app, [str(tmp_path / "out") if a == "OUT" else a for a in args])
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1, result.output
    assert "without authentication" in lines[0] and words in lines[0] and "--insecure" in lines[0]
    assert not (tmp_path / "out").exists()


def test_the_bus_rule_itself():
    """Loopback needs nothing; beyond it, a user/password or mTLS config (or
    `insecure`) does; a peer told nothing to listen on listens on loopback
    only, not on every interface as Zenoh would."""
    from navctl.common.wire.bus import Exposed, session_config

    cfg = session_config("peer", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    for kwargs in ({"listen": ["tcp/0.0.0.0:7447"]}, {"connect": ["tcp/192.0.2.1:7447"]},
                   {"listen": ["tcp/[::]:7447"]}, {"mode": "router"}, {"multicast": True}):
        with pytest.raises(Exposed):
            session_config(**kwargs)
        session_config(**kwargs, insecure=True)
    secured = json.dumps(secure_config("actor", "usrpwd", endpoints=["tcp/192.0.2.1:7447"], password="x"))
    path = Path(tempfile.mkdtemp()) / "actor.json5"
    path.write_text(secured)
    session_config(config_file=path)  # authenticated: allowed beyond loopback
