"""`navctl bench time-to-success`: wall-clock seconds until the main job's
training reaches a success rate, the figure a user of the system feels.

It runs `navctl train` exactly as `make run` does (HTARADrQ, cpu preset, a
local learner and 2 actor processes on a loopback bus), with the variant,
replay ratio or other `--set` values under test, in a fresh folder, and reads
the evaluator's records from its metrics.jsonl as they come: each is (wall
seconds since the command started, env steps, success rate over its
episodes). The clock includes start-up and the evaluations themselves,
since a user waits for both. It stops the run (SIGINT: a clean stop with a
checkpoint) at the first evaluation at or above the target, or at the time
limit, and writes the curve as JSON and PNG.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

from navctl.common import runfolder

TRAIN_LOG = "train.log"  # the training child's output, in the bench's folder


def _records(metrics: Path, offset: int) -> tuple[list[dict[str, Any]], int]:
    """Complete eval and train records appended to `metrics` after byte `offset`."""
    if not metrics.is_file():
        return [], offset
    with metrics.open("rb") as f:
        f.seek(offset)
        data = f.read()
    end = data.rfind(b"\n") + 1
    records = []
    for line in data[:end].splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if r.get("kind") in ("eval", "train"):
            records.append(r)
    return records, offset + end


def _rates(record: dict[str, Any], before: dict[str, Any]) -> dict[str, Any]:
    """A train record's rates, or `before` if it has none (the first line
    after the seed phase, whose window has just begun)."""
    if "env_steps_per_s" not in record:
        return before
    return {k: record.get(k) for k in ("env_steps_per_s", "updates_per_s", "actors", "step")}


def time_to_success(out: Path, env: str = "A", target: float | None = 0.9, minutes: float = 15.0,
                    train_args: tuple[str, ...] = (), log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train into `out` (a new folder) until an evaluation reaches `target`
    (None: never stop early) or `minutes` pass; the curve, the time to the
    target (None if missed) and the learner's last reported rates."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists: time-to-success trains a fresh run")
    out.mkdir(parents=True)
    cmd = [sys.executable, "-m", "navctl.cli", "train", "--env", env, "--out", str(out / "run"), *train_args]
    t0 = time.time()
    with (out / TRAIN_LOG).open("w") as train_log:
        child = subprocess.Popen(cmd, stdout=train_log, stderr=subprocess.STDOUT)
        curve: list[dict[str, Any]] = []
        offset, reached, rates = 0, None, {}
        try:
            while child.poll() is None and time.time() - t0 < minutes * 60 and reached is None:
                time.sleep(2.0)
                records, offset = _records(out / "run" / runfolder.METRICS, offset)
                for r in records:
                    if r["kind"] == "train":
                        rates = _rates(r, rates)
                        continue
                    point = {"seconds": round(r["time"] - t0, 1), "step": r["step"],
                             "success_rate": r["success_rate"], "episodes": r["episodes"]}
                    curve.append(point)
                    log(f"{point['seconds'] / 60:5.1f} min  step {point['step']:>6}  success "
                        f"{point['success_rate']:.0%} ({point['episodes']} episodes)")
                    if reached is None and target is not None and r["success_rate"] >= target:
                        reached = point
        finally:
            if child.poll() is None:
                child.send_signal(signal.SIGINT)
                try:
                    child.wait(timeout=120)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()
    for r in _records(out / "run" / runfolder.METRICS, offset)[0]:   # the progress written as it stopped
        rates = _rates(r, rates) if r["kind"] == "train" else rates
    wall = time.time() - t0
    steps = max((p["step"] for p in curve), default=0)
    return {"benchmark": "time-to-success", "env": env, "target": target, "minutes": minutes,
            "command": ["navctl", *cmd[3:]], "time_to_target_s": reached["seconds"] if reached else None,
            "steps_at_target": reached["step"] if reached else None, "curve": curve,
            "wall_s": round(wall, 1), "exit_code": child.returncode, "last_progress": rates,
            "env_steps_per_s": round(steps / curve[-1]["seconds"], 2) if curve else None}
