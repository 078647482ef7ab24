"""The wire protocol: round trips, key expressions, and hostile input."""

from __future__ import annotations

import re
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from safetensors.torch import save

from navctl.common.algorithm.config import preset
from navctl.common.algorithm.networks import SubPolicy
from navctl.common.wire import protocol as P


def experience(n=6, m=5, k=1, h=36, w=64, seed=0) -> P.Experience:
    rng = np.random.default_rng(seed)
    ids = np.arange(10, 10 + n, dtype=np.int64)
    prev = np.concatenate([[-1], ids[:-1]]).astype(np.int64)
    return P.Experience(
        actor="actor-0", incarnation="a1b2", seq=3, policy_version=7, obs_ids=ids, prev_ids=prev,
        frames=rng.integers(0, 256, (n, h, w), dtype=np.uint8), states=rng.random((n, 3), dtype=np.float32),
        sub_obs=ids[:m], sub_next=ids[1:m + 1], sub_policy=np.zeros(m, np.int8),
        action=rng.uniform(-1, 1, (m, 1)).astype(np.float32), reward=rng.normal(size=m).astype(np.float32),
        terminated=np.zeros(m, bool), truncated=np.zeros(m, bool), master_obs=ids[:k], master_next=ids[m:m + k],
        choice=np.ones(k, np.int8), master_reward=np.ones(k, np.float32), master_terminated=np.zeros(k, bool),
        master_truncated=np.zeros(k, bool), master_steps=np.full(k, 5, np.int16))


def weights() -> P.Weights:
    cfg = preset("cpu", "drq")
    sd = {k: v.contiguous() for k, v in SubPolicy(cfg.net, cfg.algo).state_dict().items()}
    return P.Weights(learner="l0", version=4, algo="drq", config=cfg.to_json(), tensors=save(sd))


def stats() -> P.ActorStats:
    return P.ActorStats(actor="actor-1", role="train", incarnation="x9", host="h", pid=42, env="A", episodes=3, env_steps=90,
                        successes=1, collisions=2, timeouts=0, mean_return=1.5, steps_per_s=800.0,
                        applied_version=4, restarts=0, rejected=1)


def status() -> P.LearnerStatus:
    return P.LearnerStatus(run="r", learner="l0", algo="htaradrq", version=9, updates=100, env_steps=120,
                           replay_fill=0.1, updates_per_s=9.5, ingest_per_s=20.0, lost_batches=0, stale_dropped=0,
                           rejected=2, policy_lag=1.5, epsilon=0.3, insert_credit=500, rejects={"malformed": 2})


def report() -> P.EvalReport:
    return P.EvalReport(actor="eval-0", env="A", step=5000, version=4000, episodes=40, success_rate=0.5,
                        collision_rate=0.25, timeout_rate=0.25, mean_collision_steps=-1.0, mean_return=3.0,
                        mean_steps=30.5)


def test_round_trips():
    e = experience()
    back = P.decode(P.encode(e), "experience")
    for name in ("obs_ids", "frames", "states", "action", "master_steps"):
        np.testing.assert_array_equal(getattr(back, name), getattr(e, name))
    assert back.seq == 3 and back.actor == "actor-0"
    w = weights()
    assert P.decode(P.encode(w), "weights").tensors == w.tensors
    assert P.decode(P.encode(replace(w, scenes="A,B,open")), "weights").scenes == "A,B,open"
    assert P.decode(P.encode(stats()), "stats") == stats()
    assert P.decode(P.encode(status()), "learner_status") == status()
    assert P.decode(P.encode(report()), "eval") == report()


def test_keys_are_built_here_and_ids_checked():
    k = P.Keys("run1")
    assert k.experience("actor-3") == "navctl/run1/experience/actor-3"
    assert k.experience_all == "navctl/run1/experience/*"
    assert k.weights == "navctl/run1/weights" and k.alive_actor("a") == "navctl/run1/alive/actor/a"
    assert P.actor_of(k.stats("actor-9")) == "actor-9"
    for bad in ("", "a/b", "*", "a b", "x" * 65, "$"):
        with pytest.raises(P.ProtocolError, match="must be 1-64"):
            P.Keys(bad)
    assert set(P.QOS) == set(P.MESSAGES)
    qos = P.zenoh_qos("experience")
    import zenoh

    assert qos["congestion_control"] == zenoh.CongestionControl.BLOCK and qos["express"] is False


def _body(msg) -> dict:
    return msgpack.unpackb(P.encode(msg), raw=False)


def _pack(body: dict) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def bad_payloads() -> list[tuple[str, bytes, str, str]]:
    good = _body(experience())
    cases = [("random bytes", b"\x93\xff\x00garbage", "experience", "not msgpack"),
             ("truncated", P.encode(experience())[:100], "experience", "not msgpack"),
             ("not a map", _pack([1, 2, 3]), "experience", "not a map"),
             ("huge", b"\x00" * (P.MAX_MESSAGE_BYTES + 1), "experience", "more than"),
             ("wrong kind", P.encode(stats()), "experience", "expected a experience"),
             ("bad weights blob", P.encode(P.Weights("l0", 1, "drq", "{}", b"\x10" + b"\x00" * 20)), "weights",
              "safetensors")]
    w = weights()
    for label, config, match in (("config not json", "{", "config is not one this navctl reads"),
                                 ("config of a newer navctl", w.config.replace('"filters"', '"bogus": 1, "filters"'),
                                  "unknown config keys: net.bogus"),
                                 ("config of another algo", w.config.replace('"augment": true', '"augment": false'),
                                  "config trains sac, the message says drq")):
        cases.append((label, P.encode(P.Weights(w.learner, w.version, w.algo, config, w.tensors)), "weights", match))
    for label, scenes, match in (("scenes unknown", "B,Z", "unknown scene 'Z'"),
                                 ("scenes not as keys", "Corridor", "not written as scene keys"),
                                 ("scenes with a gap", "A,,B", "not written as scene keys")):
        cases.append((label, P.encode(P.Weights(w.learner, w.version, w.algo, w.config, w.tensors, scenes)),
                      "weights", f"weights: scenes {scenes!r}: {match}"))

    def variant(label: str, match: str, **changes):
        body = {**good, **changes}
        cases.append((label, _pack(body), "experience", match))

    variant("old version", "schema version 0", v=0)
    body = dict(good)
    del body["seq"]
    cases.append(("missing seq", _pack(body), "experience", "missing field 'seq'"))
    variant("seq as string", "seq: expected int", seq="3")
    variant("negative seq", "below 0", seq=-1)
    variant("bad actor id", "must be 1-64", actor="a/b")
    nan_states = experience().states.copy()
    nan_states[0, 1] = np.nan
    variant("nan states", "states: non-finite", states=P.pack_array(nan_states))
    variant("wrong dtype", "dtype '<f8'", states=P.pack_array(experience().states.astype(np.float64)))
    variant("wrong state width", "shape (6, 4)", states=P.pack_array(np.zeros((6, 4), np.float32)))
    variant("frames rank", "not 3 non-negative", frames=P.pack_array(np.zeros((6, 36), np.uint8)))
    short = P.pack_array(experience().frames)
    short["data"] = short["data"][:-1]
    variant("short data", "do not fill", frames=short)
    variant("rows disagree", "frames has 5 rows", frames=P.pack_array(experience().frames[:5]))
    variant("sub lengths", "sub arrays disagree", reward=P.pack_array(np.zeros(4, np.float32)))
    variant("action range", "outside [-1, 1]", action=P.pack_array(np.full((5, 1), 2.0, np.float32)))
    variant("bad predecessor", "predecessor", prev_ids=P.pack_array(np.arange(10, 16, dtype=np.int64)))
    variant("zero-step segment", "at least one step", master_steps=P.pack_array(np.zeros(1, np.int16)))
    variant("huge frames", "too large", frames=P.pack_array(np.zeros((6, 1100, 1000), np.uint8)),
            states=P.pack_array(np.zeros((6, 3), np.float32)))
    # well-formed, but no honest sender gives these values
    overflow = P.pack_array(experience().frames)
    overflow["shape"] = [2 ** 32, 2 ** 32, 2 ** 2]  # wraps to 0 elements in int64: used to escape as ValueError
    overflow["data"] = b""
    variant("shape overflows int64", "do not fill shape", frames=overflow)

    def lie(label: str, msg, match: str, **changes) -> None:
        cases.append((label, _pack({**_body(msg), **changes}), msg.kind, match))

    lie("eval step beyond int64", report(), "does not fit an int64", step=2 ** 64 - 1)
    lie("status counter beyond int64", status(), "does not fit an int64", lost_batches=2 ** 64 - 1)
    lie("eval scene with spaces", report(), "scene 'A B'", env="A B")
    lie("eval success above 1", report(), "not a fraction", success_rate=2.0)
    lie("eval of no episodes", report(), "no episodes", episodes=0)
    lie("stats of an unknown role", stats(), "role 'admin'", role="admin")
    lie("epsilon beyond 1", status(), "epsilon 5.0", epsilon=5.0)
    return cases


@pytest.mark.parametrize("label,payload,kind,match", bad_payloads(), ids=[c[0] for c in bad_payloads()])
def test_bad_messages_are_rejected_with_a_reason(label, payload, kind, match):
    with pytest.raises(P.ProtocolError, match=re.escape(match)):
        P.decode(payload, kind)


def test_mutated_bytes_never_escape_as_anything_but_protocol_errors():
    """10,000 random corruptions of valid messages: each decodes to a valid
    message or raises ProtocolError, nothing else."""
    rng = np.random.default_rng(0)
    originals = [P.encode(experience(n=3, m=2, h=8, w=8)), P.encode(stats()), P.encode(status())]
    kinds = ["experience", "stats", "learner_status"]
    outcomes = {"ok": 0, "rejected": 0}
    for i in range(10_000):
        j = i % 3
        raw = bytearray(originals[j])
        for _ in range(int(rng.integers(1, 4))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        if rng.random() < 0.2:
            raw = raw[: int(rng.integers(len(raw)))]
        try:
            P.decode(bytes(raw), kinds[j])
            outcomes["ok"] += 1
        except P.ProtocolError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 5_000 and sum(outcomes.values()) == 10_000


# -- field deployment messages ------------------------------------------------


def observation(seq=4) -> P.Observation:
    depth = np.linspace(0.0, 10.0, 36 * 64, dtype=np.float32).reshape(36, 64)
    return P.Observation("uav-1", seq, 1.7e9, depth, 10.0, np.array([1.0, -2.0, 1.5]), 0.25)


def command(seq=7) -> P.Command:
    return P.Command("uav-1", "p1", seq, 1.7e9, -30.5, 1.0, False, "", 60023, 2,
                     np.array([0.1, 0.2, 0.3, 0.4], np.float32), 11, 5, False, np.array([3.0, -4.0]), 31.24)


def vehicle_messages() -> list:
    return [observation(), command(), P.Control("uav-1", 123, 1.7e9, "arm"), P.Goal("uav-1", 1, 1.7e9, 2.5, -3.0),
            P.Telemetry("uav-1", 1.7e9, np.zeros(3), np.ones(3), np.array([0.0, 0.1, -3.0]), "OFFBOARD", True, 0.9,
                        "px4"),
            P.BridgeState("uav-1", 1.7e9, "active", "control resume", 0.05, 100, 3, {"stale": 2, "replay": 1}, "")]


def _same(a, b) -> bool:
    from dataclasses import fields as dc_fields

    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name)) if isinstance(getattr(a, f.name), np.ndarray)
               else getattr(a, f.name) == getattr(b, f.name) for f in dc_fields(a))


def test_vehicle_messages_round_trip_and_keys():
    for msg in vehicle_messages():
        back = P.decode(P.encode(msg), msg.kind)
        assert type(back) is type(msg) and _same(back, msg), msg.kind
    k = P.VehicleKeys("uav-1")
    assert k.command == "navctl-vehicle/uav-1/cmd" and k.control == "navctl-vehicle/uav-1/control"
    assert set(k.all()) == {"observation", "command", "control", "goal", "telemetry", "bridge_state"}
    assert P.QOS["command"].priority == "REAL_TIME" and P.QOS["command"].express
    assert P.QOS["control"].priority == "REAL_TIME"
    with pytest.raises(P.ProtocolError):
        P.VehicleKeys("uav/1")


def vehicle_bad_payloads() -> list[tuple[str, bytes, str, str]]:
    cases = []

    def variant(label, msg, match, **changes):
        cases.append((label, _pack({**_body(msg), **changes}), msg.kind, match))

    nan_depth = observation().depth.copy()
    nan_depth[3, 3] = np.inf
    variant("obs inf depth", observation(), "depth: non-finite", depth=P.pack_array(nan_depth))
    variant("obs negative depth", observation(), "depth must be >= 0",
            depth=P.pack_array(-observation().depth))
    variant("obs empty frame", observation(), "0x64", depth=P.pack_array(np.zeros((0, 64), np.float32)))
    variant("obs huge frame", observation(), "pixels",
            depth=P.pack_array(np.zeros((1025, 1025), np.float32)))
    variant("obs nan yaw", observation(), "yaw: non-finite", yaw=float("nan"))
    variant("obs 2d position", observation(), "shape (2,)", position=P.pack_array(np.zeros(2)))
    variant("cmd nan yaw rate", command(), "yaw_rate_deg: non-finite", yaw_rate_deg=float("nan"))
    variant("cmd inf speed", command(), "speed: non-finite", speed=float("inf"))
    variant("cmd negative speed", command(), "negative forward speed", speed=-1.0)
    variant("cmd other schema version", command(), f"schema version {P.SCHEMA_VERSION + 1}", v=P.SCHEMA_VERSION + 1)
    variant("cmd zero distance scale", command(), "distance scale of 0", distance_scale=0.0)
    variant("cmd huge distance scale", command(), "distance scale of 3e+38", distance_scale=3e38)
    variant("cmd no distance scale", command(), "distance_scale: expected float", distance_scale=None)
    variant("cmd hold as int", command(), "hold: expected bool", hold=1)
    variant("cmd bad pilot id", command(), "must be 1-64", pilot="p/1")
    variant("cmd obs_seq below -1", command(), "below -1", obs_seq=-2)
    variant("control unknown action", P.Control("uav-1", 1, 1.0, "arm"), "unknown action", action="selfdestruct")
    cases.append(("control as command", P.encode(P.Control("uav-1", 1, 1.0, "arm")), "command", "expected a command"))
    variant("bridge bad count", vehicle_messages()[-1], "expected int", rejects={"stale": "x"})
    cases.append(("huge command", b"\x00" * (P.MAX_MESSAGE_BYTES + 1), "command", "more than"))
    return cases


@pytest.mark.parametrize("label,payload,kind,match", vehicle_bad_payloads(), ids=[c[0] for c in vehicle_bad_payloads()])
def test_bad_vehicle_messages_are_rejected_with_a_reason(label, payload, kind, match):
    with pytest.raises(P.ProtocolError, match=re.escape(match)):
        P.decode(payload, kind)


def test_mutated_vehicle_messages_raise_only_protocol_errors():
    rng = np.random.default_rng(1)
    originals = [(P.encode(m), m.kind) for m in vehicle_messages()]
    rejected = 0
    for i in range(6_000):
        raw, kind = originals[i % len(originals)]
        raw = bytearray(raw)
        for _ in range(int(rng.integers(1, 4))):
            raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        try:
            P.decode(bytes(raw), kind)
        except P.ProtocolError:
            rejected += 1
    assert rejected > 1_000
