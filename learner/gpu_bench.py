"""`navctl bench gpu`: what a GPU host is for, measured in one command that
fits in ten minutes of device time (GPU machines are lent briefly):

1. the paper preset's sub-policy and master updates/s, paper and fast
   variants, each with the encoder in float32 and under bfloat16 autocast,
   side by side (`bench learner --preset paper --device cuda --variant
   paper,fast --dtype float32,bfloat16`);
2. the same for the cpu preset;
3. a short training run of the main job's algorithm on the GPU learner with
   as many actor processes as the host's cores allow (the cores less four:
   the learner, its evaluator, the bus and the system), its env steps/s and
   updates/s from the learner's own progress records.

`--tiny` shrinks every network and frame so that the same script runs on a
CPU in the test suite; the figures are then meaningless, the path is not.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from navctl.common.threads import available_cores
from navctl.learner.bench import bench_learner
from navctl.learner.time_bench import TRAIN_LOG, time_to_success

TINY_SETS: dict[str, Any] = {"height": 16, "width": 24, "batch_size": 8,
                             "net": {"filters": 8, "strides": (2, 1, 1, 1), "lstm_hidden": 16, "hidden": 32,
                                     "master_hidden": 32}}


def _as_set_args(sets: dict[str, Any]) -> list[str]:
    """`--set key=value` arguments for `navctl train` (net fields as net.key)."""
    flat = {**{k: v for k, v in sets.items() if k != "net"}, **{f"net.{k}": v for k, v in sets.get("net", {}).items()}}
    return [a for k, v in flat.items() for a in ("--set", f"{k}={list(v) if isinstance(v, tuple) else v}")]


def bench_gpu(out: Path, device: str, tiny: bool = False, actors: int | None = None, train_minutes: float = 3.0,
              threads: int = 1, log: Callable[[str], None] = print) -> dict[str, Any]:
    sets = TINY_SETS if tiny else {}
    seconds, rounds = (0.5, 1) if tiny else (5.0, 2)
    learner = []
    for name in ("paper", "cpu"):
        log(f"updates/s, {name} preset, on {device} ...")
        learner += bench_learner(name, "htaradrq", dict(sets), ("paper", "fast"), seconds, rounds, device,
                                 threads, dtypes=("float32", "bfloat16"))["results"]
    n = actors or max(1, min(12, available_cores() - 4))
    log(f"training on {device} with {n} actor process(es) for {train_minutes:g} min ...")
    train_args = ("--algo", "htaradrq", "--preset", "cpu", "--device", device, "--actors", str(n),
                  "--set", "eval_every=1000000", *_as_set_args(sets))
    run = time_to_success(Path(out) / "train", "A", None, train_minutes, train_args, log)
    return {"benchmark": "gpu", "device": device, "tiny": tiny, "learner": learner,
            "training": training_record(run, n, Path(out) / "train" / TRAIN_LOG)}


def training_record(run: dict[str, Any], actors: int, train_log: Path) -> dict[str, Any]:
    """The training run's figures, and where it gave none (it stopped with an
    error, or the learner wrote no progress record with rates before the time
    ran out: start-up on a busy host can take longer than a short run) a
    `problem` that says which and where to look, so that a missing figure
    never reads as a measured 0 env steps/s."""
    record = {"actors": actors, "minutes": run["minutes"], "exit_code": run["exit_code"],
              "command": run["command"], "env_steps_per_s": None, "updates_per_s": None, **run["last_progress"]}
    if run["exit_code"] != 0:
        record["problem"] = f"the training run exited with code {run['exit_code']}: see {train_log}"
    elif record["env_steps_per_s"] is None:
        record["problem"] = (f"the learner reported no rates within {run['minutes']:g} min (start-up took the whole "
                             f"run): see {train_log}, and give a longer --minutes")
    return record
