"""One actor process: a pybullet scene, the current master + sub-policies on
CPU, experience out and weights in over Zenoh.

Life of an actor (started by navctl.actors.supervisor with the spawn method,
so its Zenoh session is its own):
1. open a session, declare its liveliness token, and wait for weights: the
   learner answers a query on the weights key at once and re-publishes every
   W updates; the weights carry the run's config, so an actor needs nothing
   but the run name to build matching networks;
2. fly episodes with the shared episode loop (navctl.common.algorithm.rollout): random
   actions while the learner is in its seed phase, then the policy with the
   learner's epsilon; newer weights are applied between steps;
3. cut the stream into `Experience` batches and send them while the learner
   is alive and has insert credit (its samples-per-insert limiter speaks
   through `LearnerStatus.insert_credit`). Out of credit, the actor waits
   with its batch in hand (flying on would only make the data older); with
   the learner away, it keeps a bounded local queue and, when that is full,
   waits: nothing is thrown away while the learner is briefly away, and a
   learner that is gone for good leaves the actor waiting, not flying blind.

An evaluation actor (`role="eval"`) sends no experience: at every
`eval_every` env steps of the learner it flies `eval_episodes` deterministic
episodes with the weights of that moment and publishes an `EvalReport`.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from navctl.actors.experience import ExperienceBatcher
from navctl.common.algorithm.agent import Agent, AgentPolicy
from navctl.common.algorithm.config import TrainConfig
from navctl.common.algorithm.rollout import run_episode
from navctl.common.evaluation import EVAL_SEED, run_episodes
from navctl.common.rate import RecentRate
from navctl.common.sim.env import UAVNavEnv
from navctl.common.wire import protocol as P

WAIT_S = 0.01
ACTOR_EXPOSES = "send these actors weights (the policy they fly) and flow control"


@dataclass
class ActorSpec:
    """What the supervisor tells one actor process (picklable)."""

    run: str
    actor: str
    env: str
    seed: int
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_config: str | None = None
    insecure: bool = False        # the user allowed an unauthenticated bus beyond loopback
    role: str = "train"           # or "eval"
    restarts: int = 0
    batch: int = 32               # sub transitions per Experience message (at most P.MAX_BATCH)
    buffer: int = 64              # batches kept while the learner is away
    stats_every_s: float = 2.0


class Stopped(Exception):
    """The actor was asked to stop (signal) in the middle of an episode."""


class ConfigChanged(Exception):
    """The learner now trains another configuration or other scenes: exit, the supervisor restarts us."""


MAX_VERSION_RATE = 1_000.0  # weight versions per second no learner exceeds (an H100 makes ~100)
VERSION_SLACK_S = 10.0


class VersionGate:
    """Which learner an actor follows, and which of its versions are plausible.

    Versions are ordered within one learner incarnation (the id its weights
    and status carry). The actor follows the first incarnation whose weights
    load, and another only after the learner's liveliness token went and
    came back (a restarted learner, perhaps resumed from an older checkpoint,
    is followed at whatever version it has; the same one back ends the wait). Within the incarnation, a version may lead
    the newest one seen by at most what a learner could reach since
    (`MAX_VERSION_RATE` per second, `VERSION_SLACK_S` of slack): a stranger's
    far-future version cannot pin the actor."""

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self.learner: str | None = None
        self.version, self.at = -1, 0.0   # newest plausible version seen, and when
        self.relearn = False              # the next incarnation heard is followed

    def check(self, learner: str, version: int) -> None:
        """ProtocolError (reason "version") unless (learner, version) may be used."""
        if self.learner is None or (self.relearn and learner != self.learner):
            return
        if learner != self.learner:
            raise P.ProtocolError(f"learner {learner} is not the one followed ({self.learner})", reason="version")
        limit = self.version + MAX_VERSION_RATE * (self.clock() - self.at + VERSION_SLACK_S)
        if version > limit:
            raise P.ProtocolError(f"version {version} is beyond what learner {learner} can have reached "
                                  f"({int(limit)})", reason="version")

    def seen(self, learner: str, version: int) -> None:
        """A message of `learner` at `version` passed `check` and was used."""
        if learner != self.learner:
            self.learner, self.version = learner, -1
        self.relearn = False
        if version >= self.version:
            self.version, self.at = version, self.clock()


class Link:
    """The actor's view of the bus: newest weights, newest learner status,
    whether the learner is alive. Callbacks only store the newest decoded
    message that passes the version gate; the flight loop reads them between
    steps, and a copy that fails to load is dropped (`refuse`), so a refused
    message changes nothing."""

    def __init__(self, session, keys: P.Keys, log):
        self.session, self.keys = session, keys
        self.lock = threading.Lock()
        self.gate = VersionGate()
        self.weights: P.Weights | None = None   # the newest plausible copy, not yet known to load
        self.applied: P.Weights | None = None   # the copy the actor flies with
        self.status: P.LearnerStatus | None = None
        self.status_serial = 0
        self.learner_alive = False
        self.rejected = P.Rejections(log)
        self._subs = [
            session.declare_subscriber(keys.weights, self._on_weights),
            session.declare_subscriber(keys.learner_status, self._on_status),
            session.liveliness().declare_subscriber(keys.alive_learner, self._on_alive, history=True),
        ]

    @property
    def learner_returned(self) -> bool:
        """A (re)started learner is awaited: its weights go whatever their version."""
        return self.gate.relearn

    def _decode(self, sample, topic: P.Topic):
        """The message, if it decodes and its learner and version pass the gate."""
        try:
            msg = P.decode_sample(sample, topic)
            with self.lock:
                self.gate.check(msg.learner, msg.version)
            return msg
        except P.ProtocolError as e:
            self.rejected.add(e)
            return None

    def _on_weights(self, sample) -> None:
        msg = self._decode(sample, self.keys.weights)
        if msg is None:
            return
        with self.lock:
            newest = self.weights or self.applied
            if (newest is None or msg.learner != newest.learner or msg.version > newest.version
                    or self.gate.relearn):
                self.weights = msg

    def _on_status(self, sample) -> None:
        msg = self._decode(sample, self.keys.learner_status)
        if msg is None:
            return
        with self.lock:
            if self.applied is not None and msg.learner != self.applied.learner:
                return  # a new learner's status waits for its weights
            if msg.learner == self.gate.learner:  # only weights that loaded choose whom to follow
                self.gate.seen(msg.learner, msg.version)
            self.status, self.status_serial = msg, self.status_serial + 1

    def take(self) -> P.Weights | None:
        """The newest copy not yet applied (None: nothing new)."""
        with self.lock:
            w = self.weights
            return None if w is None or w is self.applied else w

    def applied_ok(self, w: P.Weights) -> None:
        with self.lock:
            self.gate.seen(w.learner, w.version)
            self.applied = w
            if self.weights is w:
                self.weights = None

    def refuse(self, w: P.Weights, error: Exception, reason: str = "weights") -> None:
        """A copy that did not load: dropped, the actor keeps what it has."""
        self.rejected.add(P.ProtocolError(f"weights v{w.version}: {error}", reason=reason))
        with self.lock:
            if self.weights is w:
                self.weights = None

    def _on_alive(self, sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive and not self.learner_alive:
            with self.lock:
                self.gate.relearn = True  # it may have resumed from an older checkpoint
        self.learner_alive = alive

    def query_weights(self, timeout: float = 1.0) -> None:
        """Ask the learner for its current weights (a late joiner's first copy)."""
        for reply in self.session.get(self.keys.weights, timeout=timeout):
            if reply.ok is not None:
                self._on_weights(reply.ok)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class Actor:
    def __init__(self, spec: ActorSpec, session, stop: threading.Event, log=print):
        self.spec, self.session, self.stop, self.log = spec, session, stop, log
        self.keys = P.Keys(spec.run)
        self.incarnation = uuid.uuid4().hex[:12]
        self.link = Link(session, self.keys, log)
        self.token = session.liveliness().declare_token(self.keys.alive_actor(spec.actor))
        self.stats_pub = P.publisher(session, self.keys.stats(spec.actor))
        self.exp_pub = P.publisher(session, self.keys.experience(spec.actor))
        self.eval_pub = P.publisher(session, self.keys.eval_reports)
        self.rng = np.random.default_rng(spec.seed)
        self.cfg: TrainConfig | None = None
        self.config_json = ""
        self.agent: Agent | None = None
        self.version = -1
        self.scene_refused = ""   # the learner whose weights were refused for their scenes, said once
        self.queue: deque[P.Experience] = deque()
        self.sent_since_status, self.seen_status = 0, 0
        self.episodes = self.env_steps = self.successes = self.collisions = self.timeouts = 0
        self.returns: deque[float] = deque(maxlen=20)
        # over 30 s: a throttled actor flies a batch, then waits for credit,
        # and over one 2 s stats period it would read 0 or twice the truth
        self.rate = RecentRate(window_s=30.0)
        self.rate.add(time.monotonic(), 0)
        self.next_stats = 0.0

    # -- weights ---------------------------------------------------------------

    def wait_for_weights(self) -> bool:
        """Block until the first weights arrive (or a stop); False on stop."""
        announced = False
        while not self.stop.is_set():
            self.link.query_weights(timeout=1.0)
            if self.apply_weights():
                return True
            if not announced:
                self.log(f"{self.spec.actor}: waiting for a learner of run {self.spec.run!r}")
                announced = True
            self.publish_stats(force=True)
            self.stop.wait(0.5)
        return False

    def apply_weights(self) -> bool:
        """Fly with the newest copy the link holds, if it loads; True once the
        actor has weights at all."""
        w = self.link.take()
        if w is None:
            return self.agent is not None
        if w.scenes and self.spec.env not in w.scenes.split(","):
            said = f"the learner of {self.spec.run!r} trains on {w.scenes}, not on {self.spec.env}"
            if self.agent is not None:
                raise ConfigChanged(said)
            if self.scene_refused != w.learner:   # said once per learner, counted every time
                self.log(f"{self.spec.actor}: {said}: not flying (check --env)")
                self.scene_refused = w.learner
            self.link.refuse(w, ValueError(said), reason="scene")
            return False
        if self.agent is None:
            cfg = TrainConfig.from_dict(json.loads(w.config))
            agent = Agent.fresh(cfg, seed=self.spec.seed)
        elif w.config != self.config_json:
            raise ConfigChanged(f"the learner of {self.spec.run!r} now trains another configuration")
        else:
            agent = self.agent
        try:
            agent.load_weights(w.tensors)
        except ValueError as e:
            self.link.refuse(w, e)
            return self.agent is not None
        if self.agent is None:
            self.agent, self.cfg, self.config_json = agent, cfg, w.config
        self.link.applied_ok(w)
        self.version = w.version
        return True

    # -- flight ----------------------------------------------------------------

    def mode(self) -> tuple[str, float]:
        status = self.link.status
        if status is None or status.env_steps < self.cfg.seed_steps:
            return "random", 1.0
        return "explore", status.epsilon

    def after_step(self, decision) -> None:
        self.env_steps += 1
        self.apply_weights()
        if len(self.batcher) >= self.spec.batch:
            self.queue.append(self.batcher.take())
        self.pump()

    def can_send(self) -> bool:
        link = self.link
        if not link.learner_alive or link.status is None:
            return False
        if link.status_serial != self.seen_status:  # fresh credit from the learner
            self.seen_status, self.sent_since_status = link.status_serial, 0
        return self.sent_since_status < link.status.insert_credit

    def pump(self) -> None:
        """Send what the learner will take, then go on flying unless too much
        waits: a learner that is alive but out of credit makes the actor wait
        at once (flying ahead would only age the data: policy lag), one that
        is away lets it fill its local buffer first."""
        while True:
            while self.queue and self.can_send():
                msg = self.queue.popleft()
                self.exp_pub.put(P.encode(msg))
                self.sent_since_status += len(msg.sub_obs)
            self.publish_stats()
            if len(self.queue) < (self.spec.buffer if not self.link.learner_alive else 1):
                return
            if self.stop.is_set():
                raise Stopped
            if self.link.learner_returned:
                self.link.query_weights(timeout=0.5)
            time.sleep(WAIT_S)
            self.apply_weights()

    def train_forever(self) -> None:
        env = UAVNavEnv(self.spec.env, layouts=self.cfg.layouts, **self.cfg.env_options())
        self.batcher = ExperienceBatcher(self.spec.actor, self.incarnation, lambda: self.version)

        def step_hook(d) -> None:
            if self.stop.is_set():
                raise Stopped
            self.after_step(d)

        try:
            while not self.stop.is_set():
                ep = run_episode(env, self.agent, self.batcher, int(self.rng.integers(2 ** 31)), self.mode,
                                 step_hook, self.cfg.greedy_episode(self.episodes))
                self.count_episode(ep.info["outcome"])
                self.returns.append(ep.ret)
        except Stopped:
            pass
        finally:
            env.close()

    def evaluate_forever(self) -> None:
        env = UAVNavEnv(self.spec.env, **self.cfg.env_options())
        next_eval = self.cfg.eval_every  # one that starts late catches up once, then keeps the beat
        try:
            while not self.stop.is_set():
                self.apply_weights()
                status = self.link.status
                self.publish_stats()
                if status is None:
                    self.stop.wait(0.1)
                    continue
                every = self.cfg.eval_every
                if status.env_steps < next_eval:
                    self.stop.wait(0.1)
                    continue
                step, version = status.env_steps, self.version
                result = run_episodes(env, AgentPolicy(self.agent), self.cfg.eval_episodes, EVAL_SEED)
                for o in result.outcomes:
                    self.count_episode(o)
                self.env_steps += round(result.mean_steps * result.episodes)   # flown, not sent
                self.returns.append(result.mean_return)
                crash = -1.0 if result.mean_collision_steps is None else result.mean_collision_steps
                self.eval_pub.put(P.encode(P.EvalReport(
                    actor=self.spec.actor, env=self.spec.env, step=step, version=version,
                    episodes=result.episodes, success_rate=result.success_rate,
                    collision_rate=result.collision_rate, timeout_rate=result.timeout_rate,
                    mean_collision_steps=crash, mean_return=result.mean_return, mean_steps=result.mean_steps)))
                next_eval = (step // every + 1) * every
        finally:
            env.close()

    # -- stats -----------------------------------------------------------------

    def count_episode(self, outcome: str) -> None:
        self.episodes += 1
        self.successes += outcome == "arrival"
        self.collisions += outcome == "crash"
        self.timeouts += outcome == "timeout"

    def publish_stats(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self.next_stats:
            return
        self.next_stats = now + self.spec.stats_every_s
        steps_per_s = self.rate.add(now, self.env_steps)
        self.stats_pub.put(P.encode(P.ActorStats(
            actor=self.spec.actor, role=self.spec.role, incarnation=self.incarnation, host=socket.gethostname()[:64] or "?",
            pid=os.getpid(), env=self.spec.env, episodes=self.episodes, env_steps=self.env_steps,
            successes=self.successes, collisions=self.collisions, timeouts=self.timeouts,
            mean_return=float(np.mean(self.returns)) if self.returns else 0.0,
            steps_per_s=steps_per_s, applied_version=max(self.version, 0),
            restarts=self.spec.restarts, rejected=P.saturate(self.link.rejected.count))))

    def run(self) -> None:
        if not self.wait_for_weights():
            return
        self.log(f"{self.spec.actor} ({self.spec.role}, {self.spec.env}): flying with weights v{self.version}")
        if self.spec.role == "eval":
            self.evaluate_forever()
        else:
            self.train_forever()

    def close(self) -> None:
        self.link.close()
        self.token.undeclare()


def _die_with_supervisor() -> None:
    """SIGTERM to this actor when its supervisor dies, even by SIGKILL (Linux
    PR_SET_PDEATHSIG): an orphan would fly on, and the supervisor started
    again would run a second actor of the same id beside it."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the supervisor's own stop still ends it
        return
    import multiprocessing

    parent = multiprocessing.parent_process()
    # the supervisor died before the signal was armed: this process was handed to
    # another parent. (Not "the parent is PID 1": in a container the supervisor is.)
    if parent is not None and os.getppid() != parent.pid:
        os.kill(os.getpid(), signal.SIGTERM)


def actor_main(spec: ActorSpec) -> None:
    """Entry point of a spawned actor process. SIGINT/SIGTERM end it cleanly;
    exit code 3 asks the supervisor for a restart (the run's config changed)."""
    import torch

    from navctl.common.wire.bus import open_session

    torch.set_num_threads(1)  # N actors share the machine's cores with the learner
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    _die_with_supervisor()
    log = lambda m: print(m, flush=True)  # noqa: E731
    session = open_session("peer", connect=spec.connect,
                           config_file=Path(spec.zenoh_config) if spec.zenoh_config else None,
                           insecure=spec.insecure, exposes=ACTOR_EXPOSES)
    actor = Actor(spec, session, stop, log)
    code = 0
    try:
        actor.run()
    except ConfigChanged as e:
        log(f"{spec.actor}: {e}; restarting")
        code = 3
    finally:
        actor.close()
        session.close()
    if code:
        raise SystemExit(code)
