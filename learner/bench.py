"""`navctl bench learner`: sub-policy and master updates per second for a
preset, on replay filled with random frames (the update cost does not depend
on what the frames show), with the arithmetic it achieves beside what the
machine reaches on the same op alone, and optionally against another
checkout of navctl.

These machines are shared and noisy (the same update measures 6-9/s from
one minute to the next), so a comparison is never two separate runs: each
code tree gets a long-lived worker process, and the rounds alternate between
them (ABBA order), the other worker idle meanwhile. The ratio is the median
of the per-round ratios.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from navctl.common.algorithm.config import VARIANTS, TrainConfig, preset
from navctl.common.sim.bench import machine_info
from navctl.learner.core import HTARADrQ


def fill_random(algo: HTARADrQ, rng: np.random.Generator, per_ring: int) -> None:
    """Every sub ring and the master ring get `per_ring` random transitions."""
    cfg = algo.cfg
    for k in range(len(algo.subs)):
        prev = None
        for i in range(per_ring + 1):
            frame = rng.integers(0, 256, (cfg.height, cfg.width), dtype=np.uint8)
            idx = algo.replay.add_obs(frame, rng.uniform(-1, 1, 3).astype(np.float32), prev)
            if prev is not None:
                algo.replay.add_sub(k, prev, rng.uniform(-1, 1, 1), float(rng.normal()), idx, False, False)
                if algo.replay.master is not None:
                    algo.replay.add_master(prev, int(rng.integers(cfg.n_sub_policies)), float(rng.normal()),
                                           idx, False, False, cfg.sub_steps)
            prev = idx


# The worker uses only what every navctl version since the learner's first
# has (preset, HTARADrQ, fill_random), so any older checkout can be measured,
# plus the process set-up of navctl.common.threads where the tree has it.
# `preset` lived in navctl.common.config before common/ had its rooms.
_WORKER = r"""
import json, resource, sys, time
import numpy as np, torch
try:
    from navctl.common.algorithm.config import preset
except ModuleNotFoundError:
    from navctl.common.config import preset
from navctl.learner.core import HTARADrQ
from navctl.learner.bench import fill_random
spec = json.loads(sys.argv[1])
torch.set_num_threads(spec["threads"])
try:  # the tree's own process set-up, where it has one
    from navctl.common.threads import keep_freed_memory
    keep_freed_memory()
except ImportError:
    pass
cfg = preset(spec["preset"], spec["algo"], **spec["sets"])
algo = HTARADrQ(cfg, seed=0, device=spec["device"])
fill_random(algo, np.random.default_rng(0), per_ring=2 * cfg.batch_size)
sync = torch.cuda.synchronize if spec["device"].startswith("cuda") else (lambda: None)
steps = {"sub": lambda: algo.update_sub(0), "master": lambda: algo.update_master(1)}
for step in steps.values():
    step(); sync()
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    what, seconds = line.split()
    n, t0, f0 = 0, time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    while n == 0 or time.perf_counter() - t0 < float(seconds):
        steps[what](); sync(); n += 1
    print(json.dumps({"n": n, "s": time.perf_counter() - t0,
                      "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0}), flush=True)
"""


class _Worker:
    """One code tree's update loop in its own process, driven over a pipe.
    It starts (imports, networks, replay) while the others start too;
    `ready()` waits for it."""

    def __init__(self, name: str, spec: dict[str, Any], tree: Path | None):
        env = dict(os.environ)
        self._tmp = None
        if tree is not None:  # import navctl from that checkout (its root is the package)
            self._tmp = tempfile.TemporaryDirectory(prefix="navctl-bench-")
            (Path(self._tmp.name) / "navctl").symlink_to(Path(tree).resolve())
            env["PYTHONPATH"] = self._tmp.name
        self.name = name
        self.proc = subprocess.Popen([sys.executable, "-c", _WORKER, json.dumps(spec)], env=env, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def ready(self) -> None:
        self._read()

    def _read(self) -> dict[str, Any]:
        line = self.proc.stdout.readline()
        if not line:
            err = self.proc.stderr.read().strip().splitlines()
            raise RuntimeError(f"the {self.name} worker stopped: {err[-1] if err else 'no message'}")
        return json.loads(line)

    def rate(self, what: str, seconds: float) -> tuple[float, float]:
        """(updates/s, minor page faults per update) over one round."""
        self.proc.stdin.write(f"{what} {seconds}\n")
        self.proc.stdin.flush()
        r = self._read()
        return r["n"] / r["s"], r["faults"] / r["n"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)
        if self._tmp is not None:
            self._tmp.cleanup()


def update_flops(cfg: TrainConfig, device: str = "cpu") -> dict[str, float]:
    """FLOPs of one sub-policy update (and one master update), by torch's
    FLOP counter: convolutions (forward and backward) and matrix products;
    the LSTM's oneDNN kernel is not counted, so the figure is a floor."""
    from torch.utils.flop_counter import FlopCounterMode

    from navctl.common.algorithm import networks

    fused, networks.FUSED_CONV_RELU = networks.FUSED_CONV_RELU, None  # the counter knows no fused kernel
    try:
        return _count_flops(cfg, device, FlopCounterMode)
    finally:
        networks.FUSED_CONV_RELU = fused


def _count_flops(cfg: TrainConfig, device: str, counter_mode) -> dict[str, float]:
    algo = HTARADrQ(cfg, seed=0, device=device)
    fill_random(algo, np.random.default_rng(0), per_ring=2 * cfg.batch_size)
    out = {}
    for what, step in (("sub", lambda: algo.update_sub(0)), ("master", lambda: algo.update_master(1))):
        if what == "master" and algo.master is None:
            continue
        with counter_mode(display=False) as counter:
            step()
        by_op = {str(k): v for k, v in counter.get_flop_counts().get("Global", {}).items()}
        total = float(counter.get_total_flops())
        conv = sum(v for k, v in by_op.items() if "convolution" in k)
        out[what] = total
        out[f"{what}_conv_share"] = conv / total if total else 0.0
    return out


def attainable(cfg: TrainConfig, seconds: float = 2.0, device: str = "cpu") -> dict[str, float]:
    """GFLOP/s this machine reaches, now, on the update's own op alone: the
    encoder's 3x3 convolution (filters -> filters) at a batch large enough to
    fill the cores, forward only; and a float32 1024^3 matrix product."""
    f = cfg.net.filters
    x = torch.rand(512, f, cfg.height // 2, cfg.width // 2, device=device).contiguous(
        memory_format=torch.channels_last)
    conv = torch.nn.Conv2d(f, f, 3).to(device).to(memory_format=torch.channels_last)
    a, b = torch.rand(1024, 1024, device=device), torch.rand(1024, 1024, device=device)
    oh, ow = x.shape[2] - 2, x.shape[3] - 2
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def rate(fn, flops: float) -> float:
        fn()
        sync()
        n, t0 = 0, time.perf_counter()
        while n < 2 or time.perf_counter() - t0 < seconds:
            fn()
            n += 1
        sync()
        return flops * n / (time.perf_counter() - t0) / 1e9

    with torch.no_grad():
        return {"conv_gflops": rate(lambda: conv(x), 2 * x.shape[0] * oh * ow * f * f * 9),
                "matmul_gflops": rate(lambda: a @ b, 2 * 1024 ** 3)}


def measured(sets: dict[str, Any], variants: tuple[str, ...], dtypes: tuple[str, ...] = ()) -> list[tuple[str, dict]]:
    """(name, config overrides) of each variant of this checkout, in each
    encoder dtype (named variant+dtype where several are given)."""
    def in_dtype(d: str | None) -> dict[str, Any]:
        return {**sets, "net": {**sets.get("net", {}), "encoder_dtype": d}} if d else sets

    named = len(dtypes) > 1
    return [(f"{v}+{d}" if named else v, {**VARIANTS[v], **in_dtype(d)}) for v in variants for d in dtypes or (None,)]


def bench_learner(preset_name: str, algo: str, sets: dict[str, Any], variants: tuple[str, ...] = ("paper",),
                  seconds: float = 5.0, rounds: int = 3, device: str = "cpu", threads: int = 1,
                  against: Path | None = None, dtypes: tuple[str, ...] = ()) -> dict[str, Any]:
    """Updates/s of each of `measured`'s configurations, and of the paper's
    form in the `against` checkout, all interleaved in one run, with the
    achieved and attainable GFLOP/s. A speed-up is against the baseline tree
    where one is given, else against the first configuration."""
    jobs = [(name, job_sets, None) for name, job_sets in measured(sets, variants, dtypes)]
    if against is not None:
        jobs.append(("baseline", dict(sets), against))
    workers = [_Worker(name, {"preset": preset_name, "algo": algo, "sets": job_sets, "device": device,
                              "threads": threads}, tree) for name, job_sets, tree in jobs]
    kinds = ["sub"] + (["master"] if preset(preset_name, algo, **sets).algo.hierarchical else [])
    rates: dict[str, dict[str, list[float]]] = {w.name: {k: [] for k in kinds} for w in workers}
    faults: dict[str, list[float]] = {w.name: [] for w in workers}
    try:
        for w in workers:
            w.ready()
        for r in range(rounds):
            order = workers if r % 2 == 0 else workers[::-1]
            for kind in kinds:
                for w in order:
                    rate, per_update = w.rate(kind, seconds if kind == "sub" else seconds / 2)
                    rates[w.name][kind].append(rate)
                    if kind == "sub":
                        faults[w.name].append(per_update)
    finally:
        for w in workers:
            w.close()
    # the machine's rate on the same op, for as long as a round (at most 2 s: it is steady within that)
    peak = attainable(preset(preset_name, algo, **sets), min(2.0, seconds), device)
    reference = "baseline" if against is not None else jobs[0][0]
    rows = []
    for name, job_sets, tree in jobs:
        cfg = preset(preset_name, algo, **job_sets) if tree is None else None
        mine = rates[name]
        row: dict[str, Any] = {
            "preset": preset_name, "algo": algo, "variant": name, "tree": str(tree or "this"), "device": device,
            "device_name": torch.cuda.get_device_name() if device.startswith("cuda") else "cpu",
            "torch_threads": threads, "rounds": rounds, "seconds_per_round": seconds,
            "sub_updates_per_s": statistics.median(mine["sub"]), "sub_rounds": mine["sub"],
            "master_updates_per_s": statistics.median(mine["master"]) if "master" in mine else None,
            "sub_page_faults_per_update": statistics.median(faults[name]), **peak}
        if cfg is not None:
            flops = update_flops(cfg, device)
            row.update({"batch_size": cfg.batch_size, "height": cfg.height, "width": cfg.width,
                        "averaged_k": cfg.effective_k, "encoder_dtype": cfg.net.encoder_dtype,
                        "aug_views": [cfg.aug_targets, cfg.aug_queries],
                        "shared_target_trunk": cfg.shared_target_trunk,
                        "sub_gflop_per_update": flops["sub"] / 1e9, "sub_conv_share": flops["sub_conv_share"],
                        "master_gflop_per_update": flops["master"] / 1e9 if "master" in flops else None})
            row["sub_gflops"] = row["sub_gflop_per_update"] * row["sub_updates_per_s"]
            row["sub_share_of_conv_peak"] = row["sub_gflops"] / peak["conv_gflops"]
        if name != reference:
            base = rates[reference]
            row["speedup_against"] = reference
            row["sub_speedup"] = statistics.median(a / b for a, b in zip(mine["sub"], base["sub"]))
            if "master" in mine:
                row["master_speedup"] = statistics.median(a / b for a, b in zip(mine["master"], base["master"]))
        rows.append(row)
    return {"benchmark": "learner", "machine": machine_info(), "results": rows}
