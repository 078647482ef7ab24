"""Real Zenoh sessions in separate processes on loopback, carrying protocol messages."""

from __future__ import annotations

import multiprocessing as mp
import time

import zenoh
from test_protocol import experience

from navctl.common.wire import protocol as P
from navctl.common.wire.bus import free_tcp_endpoint, open_session


def _listener(endpoint: str, run: str, expect: int, out: "mp.Queue") -> None:
    """Listen, count liveliness of actors, decode `expect` experience batches."""
    session = open_session(listen=[endpoint])
    keys = P.Keys(run)
    alive = session.liveliness().declare_subscriber(keys.alive_actors, history=True)
    sub = session.declare_subscriber(keys.experience_all)
    out.put("ready")
    seqs, rejected, actors = [], 0, set()
    deadline = time.time() + 30
    while len(seqs) + rejected < expect and time.time() < deadline:
        s = sub.try_recv()
        token = alive.try_recv()
        if token is not None and token.kind == zenoh.SampleKind.PUT:
            actors.add(P.actor_of(token.key_expr))
        if s is None:
            time.sleep(0.005)
            continue
        try:
            msg = P.decode(s.payload.to_bytes(), "experience")
            seqs.append((P.actor_of(s.key_expr), msg.seq, int(msg.frames.sum())))
        except P.ProtocolError:
            rejected += 1
    out.put({"seqs": seqs, "rejected": rejected, "actors": sorted(actors)})
    session.close()


def test_experience_crosses_processes_and_bad_payloads_are_rejected():
    endpoint = free_tcp_endpoint()
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_listener, args=(endpoint, "t1", 25, out), daemon=True)
    proc.start()
    assert out.get(timeout=60) == "ready"
    session = open_session(connect=[endpoint])
    keys = P.Keys("t1")
    token = session.liveliness().declare_token(keys.alive_actor("actor-7"))
    pub = P.publisher(session, keys.experience("actor-7"))
    time.sleep(0.5)  # let the sessions meet
    sums = []
    for seq in range(20):
        e = experience(seed=seq)
        e.seq = seq
        sums.append(int(e.frames.sum()))
        pub.put(P.encode(e))
    for junk in (b"", b"\x00\x01", P.encode(P.Weights("l0", 1, "drq", "{}", b"12345678")), b"\xc1" * 50, b"{}"):
        pub.put(junk)
    result = out.get(timeout=60)
    proc.join(timeout=30)
    del token
    session.close()
    assert [s for _, s, _ in result["seqs"]] == list(range(20))
    assert [x for *_, x in result["seqs"]] == sums  # the frames arrived intact
    assert {a for a, _, _ in result["seqs"]} == {"actor-7"}
    assert result["rejected"] == 5
    assert result["actors"] == ["actor-7"]


def test_router_command_carries_messages_between_clients():
    import signal
    import subprocess

    from conftest import signal_another_thread
    from test_cli import NAVCTL

    endpoint = free_tcp_endpoint()
    proc = subprocess.Popen([NAVCTL, "router", "--listen", endpoint], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert "listening on" in proc.stdout.readline()
        a = open_session("client", connect=[endpoint])
        b = open_session("client", connect=[endpoint])
        keys = P.Keys("routed")
        sub = b.declare_subscriber(keys.stats_all)
        time.sleep(0.5)
        from test_protocol import stats

        a.put(keys.stats("actor-1"), P.encode(stats()))
        deadline, got = time.time() + 10, None
        while got is None and time.time() < deadline:
            got = sub.try_recv()
            time.sleep(0.01)
        assert got is not None and P.decode(got.payload.to_bytes(), "stats") == stats()
        a.close()
        b.close()
        # SIGTERM taken by one of zenoh's threads stops it all the same (its
        # handler runs in the main thread, which must wake for it)
        signal_another_thread(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_router_refuses_a_bad_endpoint():
    import subprocess

    from test_cli import NAVCTL

    proc = subprocess.run([NAVCTL, "router", "--listen", "bogus/endpoint"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "cannot start the router" in proc.stderr
