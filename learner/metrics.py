"""What a run reports: a progress line on the console, TensorBoard scalars
and `metrics.jsonl` (one JSON object a line: kind "episode", "train" or
"eval"), all from the same numbers."""

from __future__ import annotations

import json
import time
import warnings
from collections import deque
from pathlib import Path
from typing import IO, Any, Callable

from navctl.common import runfolder
from navctl.common.evaluation import EvalResult


class RecentRate:
    """Env steps per second over the last `window_s` seconds, for progress
    lines and their ETA. Ten seconds between lines hold one or two of an
    actor's 32-64-step batches, so a rate over just that gap jumps by a
    factor of two from line to line; the seed phase, faster than the rest,
    leaves the window after `window_s`."""

    def __init__(self, window_s: float = 300.0):
        self.window_s = window_s
        self.samples: deque[tuple[float, int]] = deque()

    def add(self, t: float, steps: int) -> float:
        self.samples.append((t, steps))
        while len(self.samples) > 2 and t - self.samples[1][0] >= self.window_s:
            self.samples.popleft()
        (t0, s0), (t1, s1) = self.samples[0], self.samples[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0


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
    def __init__(self, out: Path, total: int, log: Callable[[str], None] = print, every_s: float = 10.0,
                 start_step: int = 0):
        from torch.utils.tensorboard import SummaryWriter

        self.out = Path(out)
        self.file = _append_lines(self.out / runfolder.METRICS)
        self.tb = SummaryWriter(str(self.out / runfolder.TENSORBOARD))
        self.total, self.log, self.every_s = total, log, every_s
        self.recent: deque[str] = deque(maxlen=50)
        self.returns: deque[float] = deque(maxlen=50)
        self.losses: dict[str, float] = {}
        self.n_updates = 0
        self.t0 = self.t_last = time.perf_counter()
        self.updates_last = 0
        self.rate = RecentRate()
        self.rate.add(self.t0, start_step)  # a resumed run's rate counts from where it resumed

    def write(self, kind: str, step: int, values: dict[str, Any], tag: str | None = None) -> None:
        """One record of `kind`; its numbers also go to TensorBoard under `tag` (default: the kind)."""
        self.file.write(json.dumps({"kind": kind, "step": step, "time": round(time.time(), 3), **values}) + "\n")
        self.file.flush()
        for k, v in values.items():
            if isinstance(v, (int, float)):
                self.tb.add_scalar(f"{tag or kind}/{k}", v, step)

    def add_update(self, out: dict[str, float] | None) -> None:
        if out:
            self.n_updates += 1
            self.losses.update(out)

    def episode(self, counters, ret: float, info: dict[str, Any], epsilon: float) -> None:
        step = counters.env_steps
        self.recent.append(info["outcome"])
        self.returns.append(ret)
        self.write("episode", step, {"episode": counters.episodes, "return": ret, "outcome": info["outcome"],
                                      "length": info["step"]})
        now = time.perf_counter()
        if now - self.t_last < self.every_s and step < self.total:
            return
        dt = now - self.t_last
        ups = (self.n_updates - self.updates_last) / max(dt, 1e-9)
        steps_per_s = self.rate.add(now, step)
        self.t_last, self.updates_last = now, self.n_updates
        n = len(self.recent)
        success = self.recent.count("arrival") / n
        crash = self.recent.count("crash") / n
        eta = (self.total - step) / max(steps_per_s, 1e-9)
        self.write("train", step, {"updates_per_s": ups, "env_steps_per_s": steps_per_s, "epsilon": epsilon,
                                    "success_recent": success, "return_recent": sum(self.returns) / n,
                                    **self.losses})
        self.log(f"step {step:>7}/{self.total}  ep {counters.episodes:>5}  success {success:4.0%}  "
                 f"crash {crash:4.0%}  return {sum(self.returns) / n:+6.2f}  {steps_per_s:5.1f} steps/s  "
                 f"{ups:5.1f} upd/s  eta {eta / 60:5.1f} min")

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
                      f"by a kill?)", stacklevel=2)
    return meta, [{"env": meta.get("env"), **r} for r in records if r.get("kind") == "eval"]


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
