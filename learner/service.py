"""The distributed learner: `navctl learner up`.

Threads, and why each exists:
- Zenoh callbacks (Zenoh's own threads) only decode, hold experience to the
  run's contract (`Ingest.admit`, a few vectorised checks) and enqueue: a
  slow callback would stall the session's receive path. Rejected messages are
  counted by reason and logged now and then; nothing malformed reaches the
  replay. The inbox is bounded in bytes and per actor (`inbox_bytes`,
  `per_actor_batches`): a peer that floods it is refused ("quota"), not
  queued. Evaluation reports count only from actors that said they evaluate
  (their stats) and only for steps the learner has reached.
- The inserter moves batches from the queue into the master/sub replay
  (navctl.learner.ingest: sequence gaps and leaps, duplicates, stale policy
  versions, the table of actors), waiting while inserts are ahead of the
  samples-per-insert limiter. Whatever one batch holds, the inserter counts
  its refusal and goes on.
- The trainer runs the sub-policies' updates of navctl.learner.core: one
  update of the sub-policy furthest behind its share of the inserted
  transitions (`HTARADrQ.update_order`; serial Algorithm 1 updates the one
  that acted, which comes to the same proportion), and it publishes weights
  every `publish_every` updates. Checkpoints are written by this thread too,
  between two updates, so they never hold a torn optimiser step. Updates with
  a non-finite loss are skipped (navctl.learner.core); weights that are not
  finite are neither published nor checkpointed.
- The master's trainer (hierarchical runs) makes the master's updates as they
  fall due (Table I's 30 per finished episode, or `master_ratio` per
  decision), beside the sub-policies' rather than between them: at a replay
  ratio below 1 the master's updates are a large share of the arithmetic and
  the trainer alone held the whole run to one core while the actors waited
  (docs/performance.md, "Learner speed"). The two networks share nothing but
  the replay; `HTARADrQ.master_lock` keeps the weights and checkpoints from
  reading the master's parameters while a step changes them.
- The main thread publishes `LearnerStatus` every second (it carries the
  actors' flow control: `insert_credit`, and the master's epsilon), writes
  progress and metrics, asks for checkpoints, and handles the stop.

The weights key also has a queryable, so an actor that joins late gets the
current weights at once instead of waiting for the next publication.
"""

from __future__ import annotations

import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from navctl.common import runfolder
from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.config import TrainConfig
from navctl.common.evaluation import EvalResult
from navctl.common.sim.scenes import scene_list
from navctl.common.wire import protocol as P
from navctl.learner.contract import Contract
from navctl.learner.core import HTARADrQ, TrainingDiverged
from navctl.learner.ingest import MAX_ACTORS, Ingest, RateLimiter
from navctl.learner.metrics import Metrics, evaluated_boundaries

FREE_CREDIT = 1_000_000  # what "no limit" looks like to an actor
LEARNER_EXPOSES = ("feed this learner experience, read its weights, and send its actors forged weights "
                   "(on an open bus nothing tells the real learner from a stranger)")


@dataclass
class LearnerOptions:
    run: str
    out: Path
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    zenoh_config: Path | None = None
    resume: bool = False
    free_running: bool = False          # update as fast as possible, ignoring the insert ratio
    publish_every: int = 20             # W: sub updates between weight publications
    max_policy_lag: int | None = 5_000  # drop batches acted with weights this many versions old
    checkpoint_every_s: float = 300.0
    status_every_s: float = 1.0
    log_every_s: float = 10.0
    final_eval_wait_s: float = 300.0    # at the budget's end, wait this long for the evaluators' last reports
    expect_evaluator: bool = False      # one per scene, awaited even if not seen yet (local actors)
    queue_batches: int = 2_048
    inbox_bytes: int = 256 * 2 ** 20    # experience waiting for the inserter, all actors together
    per_actor_batches: int = 1_024      # of it from one actor id: half the queue (credit keeps an honest one far below)
    slack: int = 500                    # transitions inserts may run ahead of updates (and back)
    device: str = "cpu"
    insecure: bool = False              # the user allowed an unauthenticated bus beyond loopback


class Learner:
    def __init__(self, cfg: TrainConfig, opts: LearnerOptions, env: str, seed: int = 0,
                 log: Callable[[str], None] = print):
        self.opts, self.log = opts, log
        self.scenes = scene_list(env)
        out = Path(opts.out)
        if not opts.resume and runfolder.holds_run(out):
            raise runfolder.RunError(f"{out} already holds a run: pass --resume or another --out")
        self.cfg = cfg
        self.algo = HTARADrQ(cfg, seed, device=opts.device)
        if opts.resume:
            self.algo.load(out)
            log(f"resumed {checkpoint.resolve(out)} at step {self.algo.counters.env_steps}, "
                f"weights v{self.algo.counters.version}, replay of {self.algo.replay.transitions} transitions")
        else:
            runfolder.create(out, cfg, env, seed, "distributed", opts.run)
        log(self.algo.replay.describe())
        self.keys = P.Keys(opts.run)
        self.incarnation = uuid.uuid4().hex[:12]  # orders this process's weight versions for the actors
        self.ingest = Ingest(self.algo.replay, Contract.of(cfg, P.MAX_BATCH), opts.max_policy_lag)
        # The limiter counts from this process's start. A learner resumed with
        # its replay updates at once; one whose checkpoint had none (older
        # navctl) refills `seed_steps` transitions (with the policy) first, as a
        # fresh one does with random actions.
        refill = 0 if self.algo.replay.transitions else cfg.seed_steps
        self.limiter = RateLimiter(None if opts.free_running else cfg.replay_ratio,
                                   min_inserts=refill, slack=opts.slack)
        c = self.algo.counters
        self.start_sub, self.start_steps, self.start_episodes = np.array(c.sub_updates), c.env_steps, c.episodes
        self.inbox: queue.Queue[tuple[P.Experience, int]] = queue.Queue(opts.queue_batches)  # (batch, bytes)
        self.queued_transitions = 0       # in the inbox, not yet inserted (callback and inserter change it)
        self.queued_bytes = 0
        self.queued_by_actor: dict[str, int] = {}  # batches in the inbox per actor id
        self.queued_lock = threading.Lock()
        self.learning_episode_ends = 0  # episode ends after the seed phase (written by the inserter only)
        self.learning_segments = 0  # master transitions after the seed phase (likewise)
        self.overflow = 0
        self.rejections = P.Rejections(log)
        self.lag_ema = 0.0
        self.actor_stats: dict[str, P.ActorStats] = {}
        self.evals: "queue.Queue[P.EvalReport]" = queue.Queue()
        # An evaluator (re)started beside a resumed learner evaluates at once, to
        # catch up one a stop may have cut off; where its 5k-step boundary was
        # evaluated before the stop, that report is a repeat and is not logged,
        # so every boundary has one point on the run's curve.
        self.evaluated = evaluated_boundaries(out, cfg.eval_every) if opts.resume else {}
        self.stop = threading.Event()
        self.want_checkpoint = threading.Event()
        self.weights_msg = b""
        self.error: BaseException | None = None
        self.config_json = cfg.to_json()

    # -- bus callbacks: decode and enqueue only --------------------------------

    def _on_experience(self, sample) -> None:
        try:
            payload = sample.payload.to_bytes()
            msg = P.decode(payload, "experience")
            if P.actor_of(sample.key_expr) != msg.actor:
                raise P.ProtocolError(f"experience of {msg.actor!r} published under {sample.key_expr}")
            self.ingest.admit(msg, self.algo.counters.version)
            with self.queued_lock:
                if self.queued_by_actor.get(msg.actor, 0) >= self.opts.per_actor_batches:
                    raise P.ProtocolError(f"experience: {msg.actor} has {self.opts.per_actor_batches} batches "
                                          "waiting already", reason="quota")
                if self.queued_bytes + len(payload) > self.opts.inbox_bytes:
                    raise P.ProtocolError(f"experience: the inbox holds {self.queued_bytes >> 20} MB already",
                                          reason="quota")
                self.inbox.put_nowait((msg, len(payload)))
                self.queued_transitions += len(msg.sub_obs)
                self.queued_bytes += len(payload)
                self.queued_by_actor[msg.actor] = self.queued_by_actor.get(msg.actor, 0) + 1
        except P.ProtocolError as e:
            self.rejections.add(e)
        except queue.Full:  # actors outran the credit they were given: last resort, counted
            self.overflow += 1

    def _on_stats(self, sample) -> None:
        try:
            msg = P.decode_sample(sample, self.keys.stats_all)
        except P.ProtocolError as e:
            self.rejections.add(e)
            return
        stats = self.actor_stats
        stats.pop(msg.actor, None)  # newest last, so the oldest is the first to go when the table is full
        while len(stats) >= MAX_ACTORS:
            del stats[next(iter(stats))]
        stats[msg.actor] = msg

    def _on_eval(self, sample) -> None:
        try:
            r = P.decode_sample(sample, self.keys.eval_reports)
            sender = self.actor_stats.get(r.actor)
            if sender is None or sender.role != "eval" or sender.env != r.env:
                raise P.ProtocolError(f"eval: {r.actor} has not said it evaluates {r.env}", reason="eval")
            if r.env not in self.scenes:
                raise P.ProtocolError(f"eval: scene {r.env!r} is not one of this run's", reason="eval")
            if r.step > self.algo.counters.env_steps or r.version > self.algo.counters.version:
                raise P.ProtocolError(f"eval: step {r.step} / v{r.version} is ahead of this learner",
                                      reason="eval")
            self.evals.put(r)
        except P.ProtocolError as e:
            self.rejections.add(e)

    def _on_weights_query(self, query) -> None:
        if self.weights_msg:
            query.reply(self.keys.weights, self.weights_msg)

    # -- threads ---------------------------------------------------------------

    def _inserter(self) -> None:
        c, algo = self.algo.counters, self.algo
        while not self.stop.is_set():
            try:
                msg, nbytes = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            while not self.limiter.may_insert(*self._since_start()) and not self.stop.is_set():
                time.sleep(0.002)
            with algo.lock:
                ends, segments = self.ingest.counts.episode_ends, self.ingest.counts.master_transitions
                try:
                    added = self.ingest.insert(msg, c.version)
                except P.ProtocolError as e:  # refused whole: a sequence leap, no room for another actor
                    self.rejections.add(e)
                    added = 0
                except Exception as e:  # noqa: BLE001 - whatever one batch holds, the learner goes on
                    self.rejections.add(P.ProtocolError(f"experience: {type(e).__name__}: {e}", "internal"))
                    added = 0
                ends = self.ingest.counts.episode_ends - ends
            with self.queued_lock:
                self.queued_transitions -= len(msg.sub_obs)
                self.queued_bytes -= nbytes
                left = self.queued_by_actor.pop(msg.actor) - 1
                if left:
                    self.queued_by_actor[msg.actor] = left
            c.episodes += ends
            if c.env_steps >= self.cfg.seed_steps:  # what the master's updates are owed for
                self.learning_episode_ends += ends
                self.learning_segments += self.ingest.counts.master_transitions - segments
            c.env_steps += added
            if added:
                self.lag_ema = 0.95 * self.lag_ema + 0.05 * (c.version - msg.policy_version)

    def _trainer(self) -> None:
        c, algo = self.algo.counters, self.algo
        last_published = -1
        while not self.stop.is_set():
            if self.want_checkpoint.is_set():
                self._save()
            did = False
            if self.limiter.may_update(*self._since_start()):
                done = np.array(c.sub_updates) - self.start_sub
                for k in algo.update_order(np.array(self.ingest.per_sub), done):
                    if algo.update_sub(int(k)) is not None:
                        did = True
                        break
            if c.version - last_published >= self.opts.publish_every:
                self.publish_weights()
                last_published = c.version
            if not did:
                time.sleep(0.002)

    def _master_trainer(self) -> None:
        cfg, algo, done = self.cfg, self.algo, 0
        while not self.stop.is_set():
            owed = cfg.master_owed(self.learning_episode_ends, self.learning_segments) - done
            if owed >= 1 and algo.update_master(1) is not None:
                done += 1
            else:
                time.sleep(0.002)

    def publish_weights(self) -> None:
        c = self.algo.counters
        with self.algo.master_lock:
            if not self.algo.finite():
                raise TrainingDiverged(f"the weights at v{c.version} are not finite: not published")
            blob = self.algo.make_agent(0).weights_blob()
        self.weights_msg = P.encode(P.Weights(learner=self.incarnation, version=c.version, algo=self.cfg.algo.name,
                                              config=self.config_json, tensors=blob, scenes=",".join(self.scenes)))
        self.weights_pub.put(self.weights_msg)

    def _save(self) -> None:
        self.algo.save(self.opts.out, {"mode": "distributed"})
        self.want_checkpoint.clear()

    # -- status ----------------------------------------------------------------

    def _since_start(self) -> tuple[int, int]:
        """(sub updates, inserted transitions) since this process started."""
        c = self.algo.counters
        return sum(c.sub_updates) - int(self.start_sub.sum()), c.env_steps - self.start_steps

    def _evaluated_scenes(self) -> set[str]:
        """The scenes whose evaluation at the budget the learner waits for before
        it stops: those of the evaluators seen, and with local actors (one
        evaluator per scene) every scene of the run. Each is awaited apart, as a
        joint run's evaluators report one after another and the first to report
        must not end the run before the others' last point is on its curve.
        An evaluator of a scene the run does not fly is not awaited: its
        reports are refused."""
        seen = {s.env for s in self.actor_stats.values() if s.role == "eval" and s.env in self.scenes}
        return seen | set(self.scenes) if self.opts.expect_evaluator else seen

    def status(self, updates_per_s: float, ingest_per_s: float) -> P.LearnerStatus:
        c, ing = self.algo.counters, self.ingest.counts
        updates = sum(c.sub_updates)
        credit = self.limiter.credit(*self._since_start())
        if c.env_steps >= self.cfg.total_steps:
            credit = 0  # the budget is spent: actors hold on
        elif credit is None:
            credit = FREE_CREDIT
        else:
            credit -= self.queued_transitions
        rings = self.algo.replay.sub
        n = P.saturate
        return P.LearnerStatus(
            run=self.opts.run, learner=self.incarnation, algo=self.cfg.algo.name, version=n(c.version),
            updates=n(updates), env_steps=n(c.env_steps),
            replay_fill=sum(len(r) for r in rings) / sum(r.capacity for r in rings),
            updates_per_s=updates_per_s, ingest_per_s=ingest_per_s, lost_batches=n(ing.lost + self.overflow),
            stale_dropped=n(ing.stale), rejected=n(self.rejections.count), policy_lag=self.lag_ema,
            epsilon=self.algo.epsilon(), insert_credit=n(credit),
            rejects={k: n(v) for k, v in self.rejections.by_reason.items()})

    def _progress(self, st: P.LearnerStatus, metrics: Metrics) -> None:
        """The episodes the ingest rebuilt since the last call as episode
        records, then the progress line and train record (the serial loop's
        fields, and the bus's)."""
        with self.algo.lock:
            ended = self.ingest.take_finished()
            ing = self.ingest.counts
            counts = {"duplicates": ing.duplicate, "orphaned": ing.orphaned, "partial_episodes": ing.partial_episodes,
                      "skipped_updates": self.algo.skipped, **self.algo.data_shares()}
        for e in ended:
            metrics.episode(self.start_steps + e.transition, self.start_episodes + e.episode, e.ret, e.outcome,
                            e.length, actor=e.actor)
        actors = sum(s.role == "train" for s in self.actor_stats.values())
        metrics.progress(st.env_steps, self.algo.counters.episodes, st.updates, st.epsilon, extra={
            "version": st.version, "replay_fill": st.replay_fill, "lost_batches": st.lost_batches,
            "stale_dropped": st.stale_dropped, "rejected": st.rejected, "policy_lag": st.policy_lag,
            "actors": actors, **counts, **{f"rejected_{k}": v for k, v in st.rejects.items()}},
            tail=f"  v{st.version}  replay {st.replay_fill:4.0%}  lost {st.lost_batches}  stale {st.stale_dropped}  "
                 f"lag {st.policy_lag:5.0f}  actors {actors}")

    # -- the run ---------------------------------------------------------------

    def run(self, stop: Callable[[], bool] = lambda: False) -> HTARADrQ:
        """Serve until `stop()` or the run's env-step budget is reached; then
        finish the update in flight, checkpoint and close the session."""
        from navctl.common.wire.bus import open_session

        opts, c = self.opts, self.algo.counters
        session = open_session("peer", opts.listen, opts.connect, opts.zenoh_config, insecure=opts.insecure,
                               exposes=LEARNER_EXPOSES)
        metrics = Metrics(opts.out, total=self.cfg.total_steps, seed_steps=self.cfg.seed_steps, log=self.log,
                          every_s=opts.log_every_s, start_step=c.env_steps, start_updates=sum(c.sub_updates))
        self.weights_pub = P.publisher(session, self.keys.weights)
        status_pub = P.publisher(session, self.keys.learner_status)
        decls = [session.declare_subscriber(self.keys.experience_all, self._on_experience),
                 session.declare_subscriber(self.keys.stats_all, self._on_stats),
                 session.declare_subscriber(self.keys.eval_reports, self._on_eval),
                 session.declare_queryable(self.keys.weights, self._on_weights_query)]
        self.publish_weights()
        token = session.liveliness().declare_token(self.keys.alive_learner)
        workers = (self._inserter, self._trainer) + ((self._master_trainer,) if self.algo.master else ())
        threads = [threading.Thread(target=self._guard(f), name=f.__name__, daemon=True) for f in workers]
        for t in threads:
            t.start()
        where = ([f"listening on {', '.join(opts.listen)}"] if opts.listen else []) + \
            ([f"connected to {', '.join(opts.connect)}"] if opts.connect else [])
        self.log(f"learner of run {opts.run!r} ({self.cfg.algo.name} on {','.join(self.scenes)}) up, "
                 + (", ".join(where) or "on its config's bus"))
        t_last = t_ckpt = time.monotonic()
        u_last, s_last = sum(c.sub_updates), c.env_steps
        final_eval = self.cfg.total_steps // self.cfg.eval_every * self.cfg.eval_every
        last_eval: dict[str, int] = {}  # scene -> step of its newest evaluation report
        budget_end = None
        try:
            while not stop() and self.error is None:
                if c.env_steps >= self.cfg.total_steps:  # done, once every evaluator had its last say
                    budget_end = budget_end or time.monotonic()
                    if (final_eval == 0  # none was due
                            or all(last_eval.get(e, -1) >= final_eval for e in self._evaluated_scenes())
                            or time.monotonic() - budget_end > opts.final_eval_wait_s):
                        break
                time.sleep(opts.status_every_s)
                now = time.monotonic()
                dt, updates = now - t_last, sum(c.sub_updates)
                st = self.status((updates - u_last) / dt, (c.env_steps - s_last) / dt)
                t_last, u_last, s_last = now, updates, c.env_steps
                status_pub.put(P.encode(st))
                while not self.evals.empty():
                    self._log_eval(self.evals.get(), metrics, last_eval)
                if metrics.due():
                    self._progress(st, metrics)
                if now - t_ckpt >= opts.checkpoint_every_s:
                    t_ckpt = now
                    self.want_checkpoint.set()
        finally:
            self.stop.set()
            for t in threads:
                t.join(timeout=60)
            if self.error is None:
                self._progress(self.status(0.0, 0.0), metrics)
                self._save()
                self.log(f"checkpoint at step {c.env_steps}, weights v{c.version} -> {checkpoint.resolve(opts.out)}")
            token.undeclare()
            for d in decls:
                d.undeclare()
            metrics.close()
            session.close()
        if self.error is not None:
            raise self.error
        return self.algo

    def _log_eval(self, r: P.EvalReport, metrics: Metrics, last_eval: dict[str, int]) -> None:
        """One evaluator's report on the run's curve (once per eval boundary)."""
        last_eval[r.env] = max(last_eval.get(r.env, -1), r.step)
        boundary = r.step // self.cfg.eval_every
        if boundary <= self.evaluated.get(r.env, -1):
            self.log(f"eval @ {r.step} on {r.env}: a repeat of the one logged at this "
                     f"{self.cfg.eval_every}-step boundary before the resume, not logged")
            return
        self.evaluated[r.env] = boundary
        crash = None if r.mean_collision_steps < 0 else r.mean_collision_steps
        try:
            metrics.eval(r.step, EvalResult(r.episodes, r.success_rate, r.collision_rate, r.timeout_rate,
                                            crash, r.mean_return, r.mean_steps, []), env=r.env)
        except Exception as e:  # noqa: BLE001 - a report the writers choke on is counted, not fatal
            self.rejections.add(P.ProtocolError(f"eval: {type(e).__name__}: {e}", "internal"))

    def _guard(self, fn: Callable[[], None]) -> Callable[[], None]:
        """A worker thread that fails stops the learner instead of dying silently."""
        def run() -> None:
            try:
                fn()
            except BaseException as e:  # noqa: BLE001 - re-raised by run()
                self.error = e
                self.stop.set()
        return run
