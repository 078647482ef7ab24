"""What a run reports: a progress line on the console, TensorBoard scalars
and `metrics.jsonl` (one JSON object a line: kind "episode", "train" or
"eval"), all from the same numbers."""

from __future__ import annotations

import json
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable

from navctl.common import runfolder
from navctl.common.evaluation import EvalResult
from navctl.common.rate import RecentRate


def _append_lines(path: Path) -> IO[str]:
    """`path` opened to append lines. A run killed mid-write (SIGKILL, the
    OOM killer) leaves a last line without its newline; it is closed first,
    so the resumed run's first record starts a line of its own instead of
    merging with the torn one."""
    f = path.open("a")
    if f.tell() > 0:
        with path.open("rb") as r:
            r.seek(-1, 2)
            if r.read(1) != b"\n":
                f.write("\n")
    return f


class Metrics:
    """One run's records and progress lines, the same for the serial loop and
    the distributed learner: episode records as episodes end, and every
    `every_s` a "train" record and a console line with the last 50
    episodes' success / crash / return, env steps and updates per second,
    and the time left.

    The rates and the ETA count from the end of the seed phase: random
    acting without updates runs many times faster than learning, and a rate
    that averages it in promises a run in minutes that takes hours. Until
    the seed phase ends the line says so instead of guessing."""

    def __init__(self, out: Path, total: int, seed_steps: int = 0, log: Callable[[str], None] = print,
                 every_s: float = 10.0, start_step: int = 0, start_updates: int = 0,
                 clock: Callable[[], float] = time.monotonic):
        from torch.utils.tensorboard import SummaryWriter

        self.out = Path(out)
        self.file = _append_lines(self.out / runfolder.METRICS)
        self.tb = SummaryWriter(str(self.out / runfolder.TENSORBOARD))
        self.total, self.seed_steps, self.log, self.every_s, self.clock = total, seed_steps, log, every_s, clock
        self.recent: deque[str] = deque(maxlen=50)
        self.returns: deque[float] = deque(maxlen=50)
        self.losses: dict[str, float] = {}
        self.t_last = clock()
        self.learning = start_step >= seed_steps
        self._rates_from(self.t_last, start_step, start_updates)  # a resumed run's count from where it resumed

    def _rates_from(self, t: float, step: int, updates: int) -> None:
        self.steps_rate, self.updates_rate = RecentRate(), RecentRate()
        self.steps_rate.add(t, step)
        self.updates_rate.add(t, updates)

    def write(self, kind: str, step: int, values: dict[str, Any], tag: str | None = None) -> None:
        """One record of `kind`; its numbers also go to TensorBoard under `tag` (default: the kind)."""
        self.file.write(json.dumps({"kind": kind, "step": step, "time": round(time.time(), 3), **values}) + "\n")
        self.file.flush()
        for k, v in values.items():
            if isinstance(v, (int, float)):
                self.tb.add_scalar(f"{tag or kind}/{k}", v, step)

    def add_update(self, out: dict[str, float] | None) -> None:
        """An update's losses (the newest of each go into the next train record)."""
        if out:
            self.losses.update(out)

    def episode(self, step: int, episode: int, ret: float, outcome: str, length: int, **extra: Any) -> None:
        """An episode that ended at env step `step` (the run's count)."""
        self.recent.append(outcome)
        self.returns.append(ret)
        self.write("episode", step, {"episode": episode, "return": ret, "outcome": outcome, "length": length,
                                      **extra})

    def due(self) -> bool:
        """True when the next progress line is due."""
        return self.clock() - self.t_last >= self.every_s

    def progress(self, step: int, episodes: int, updates: int, epsilon: float,
                 extra: dict[str, Any] | None = None, tail: str = "") -> None:
        """A "train" record (with `extra`) and a console line (ending in `tail`)."""
        now = self.t_last = self.clock()
        if not self.learning and step >= self.seed_steps:
            self.learning = True
            self._rates_from(now, step, updates)
        steps_per_s, ups = self.steps_rate.add(now, step), self.updates_rate.add(now, updates)
        known = self.steps_rate.known
        eta_s = max(self.total - step, 0) / steps_per_s if self.learning and steps_per_s > 0 else None
        n = len(self.recent)
        window = {"success_recent": self.recent.count("arrival") / n, "crash_recent": self.recent.count("crash") / n,
                  "return_recent": sum(self.returns) / n} if n else {}
        self.write("train", step, {"episodes": episodes, "updates": updates, "epsilon": epsilon, **window,
                                    **({"updates_per_s": ups, "env_steps_per_s": steps_per_s} if known else {}),
                                    **({"eta_s": round(eta_s, 1)} if eta_s is not None else {}),
                                    **(extra or {}), **self.losses})
        rates = (f"success {window['success_recent']:4.0%}  crash {window['crash_recent']:4.0%}  "
                 f"return {window['return_recent']:+6.2f}") if n else "success   -   crash   -   return     - "
        eta = (f"eta {eta_s / 60:5.1f} min" if eta_s is not None
               else f"eta after the seed phase ({self.seed_steps} steps)" if not self.learning else "eta     -")
        speed = f"{steps_per_s:5.1f} steps/s  {ups:5.1f} upd/s" if known else "    - steps/s      - upd/s"
        self.log(f"step {step:>7}/{self.total}  ep {episodes:>5}  {rates}  {speed}{tail}  {eta}")

    def eval(self, step: int, result: EvalResult, env: str | None = None) -> None:
        """An evaluation; `env` names the scene where a run evaluates on several
        (a joint run's evaluators), so their curves stay apart."""
        values = {k: v for k, v in result.to_dict().items() if k != "outcomes"}
        self.write("eval", step, values if env is None else {"env": env, **values},
                   None if env is None else f"eval/{env}")
        where = "" if env is None else f" on {env}"
        self.log(f"eval @ {step}{where}: success {result.success_rate:.0%}  collision {result.collision_rate:.0%}  "
                 f"timeout {result.timeout_rate:.0%}  mean return {result.mean_return:+.2f} "
                 f"({result.episodes} episodes)")

    def close(self) -> None:
        self.file.close()
        self.tb.close()


def _evals(run: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A run's `run.json` and its eval records, each with the scene it was
    flown on (records before scenes were written are the run's own env)."""
    meta, records = _records(run)
    return meta, [{"env": meta.get("env"), **r} for r in records if r.get("kind") == "eval"]


def _records(run: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A run's `run.json` and every record of its `metrics.jsonl`."""
    meta_file, metrics_file = Path(run) / runfolder.META, Path(run) / runfolder.METRICS
    if not meta_file.is_file() or not metrics_file.is_file():
        raise ValueError(f"{run} is not a training run (no run.json / metrics.jsonl)")
    meta = json.loads(meta_file.read_text())
    records, torn = [], 0
    for line in metrics_file.read_text(errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except ValueError:
            r = None
        if isinstance(r, dict):
            records.append(r)
        else:
            torn += 1
    if torn:   # one record lost is better than a run's whole curve
        warnings.warn(f"{metrics_file}: skipped {torn} line(s) that are no JSON record (a write cut short "
                      f"by a kill?)", stacklevel=3)
    return meta, records


def eval_curve(run: Path, metric: str = "success_rate", env: str | None = None
               ) -> tuple[dict[str, Any], list[tuple[int, float]]]:
    """A run's `run.json` and its evaluations of `metric` against env steps
    (for Fig. 5), on scene `env` alone if given; ValueError if the folder is
    not a training run."""
    meta, records = _evals(run)
    return meta, [(r["step"], float(r[metric])) for r in records
                  if r.get(metric) is not None and env in (None, r["env"])]


def evaluated_boundaries(run: Path, every: int) -> dict[str, int]:
    """Per scene, the last `every`-step boundary (step // every) a run's
    evaluations reached: what a resumed learner has already logged."""
    try:
        _, records = _evals(run)
    except ValueError:
        return {}
    last: dict[str, int] = {}
    for r in records:
        last[r["env"]] = max(last.get(r["env"], -1), r["step"] // every)
    return last


@dataclass
class HierarchyHistory:
    """How a hierarchical run's master shared out the flying over training
    (`navctl plot hierarchy`): per evaluation, success, each sub-policy's
    share of the steps (all, and the last steps before crashes) and the
    hand-overs per episode; per train record, each sub-policy's share of
    the transitions flown so far and the master's mean Q-value and loss."""

    env: str
    evals: list[dict[str, Any]]     # step, success_rate, sub_policy_share, ..._before_crash, sub_policy_switches
    train: list[dict[str, Any]]     # step, data_share, master_q, master_loss, epsilon
    alone: list[dict[str, Any]] = field(default_factory=list)   # step, success (with its master), alone [per sub]

    def summary(self) -> list[str]:
        """The lines a person reads before the figure."""
        lines = []
        if self.evals:
            e = self.evals[-1]
            lines.append(f"last evaluation (step {e['step']}): success {e['success_rate']:.0%}, steps flown by "
                         f"sub-policy {e.get('sub_policy_share')}, last steps of crashes "
                         f"{e.get('sub_policy_share_before_crash') or '-'}, hand-overs per episode "
                         + ("-" if e.get("sub_policy_switches") is None else f"{e['sub_policy_switches']:.1f}"))
        shares = [t for t in self.train if t.get("data_share")]
        if shares:
            t = shares[-1]
            lines.append(f"transitions flown by each sub-policy at step {t['step']}: "
                         f"{[round(x, 3) for x in t['data_share']]}")
        for a in self.alone:
            lines.append(f"checkpoint {a['step']}: success {a['success']:.0%} with its master, "
                         + ", ".join(f"sub-policy {k} alone {v:.0%}" for k, v in enumerate(a["alone"])))
        q = [t for t in self.train if t.get("master_q") is not None]
        if q:
            lines.append(f"master mean Q {q[0]['master_q']:+.2f} at step {q[0]['step']}, "
                         f"{q[-1]['master_q']:+.2f} at step {q[-1]['step']}")
        return lines


def hierarchy_history(run: Path, env: str | None = None) -> HierarchyHistory:
    """A run's `HierarchyHistory` (on scene `env` where it evaluates on
    several); ValueError for a folder that is no run of a hierarchical
    algorithm."""
    meta, records = _records(run)
    try:
        hierarchical = json.loads((Path(run) / runfolder.CONFIG).read_text())["algo"]["hierarchical"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{run}: no readable {runfolder.CONFIG} ({e})") from None
    if not hierarchical:
        raise ValueError(f"{run} trained {meta.get('algo')}, which has no master")
    scene = env or str(meta.get("env", "")).split(",")[0]
    evals = [r for r in records if r.get("kind") == "eval" and r.get("env", scene) == scene]
    train = []
    for r in records:
        if r.get("kind") != "train":
            continue
        flown = r.get("sub_transitions")
        total = sum(flown) if isinstance(flown, list) else 0
        train.append({"step": r["step"], "data_share": [n / total for n in flown] if total else None,
                      **{k: r.get(k) for k in ("master_q", "master_loss", "epsilon")}})
    return HierarchyHistory(scene, evals, train)
