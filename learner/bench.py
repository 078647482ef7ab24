"""`navctl bench learner`: sub-policy and master updates per second for a
preset, on replay filled with random frames (the update cost does not depend
on what the frames show)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from navctl.common.config import TrainConfig
from navctl.common.env_bench import machine_info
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


def _rate(fn, seconds: float) -> float:
    fn()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def bench_learner(cfg: TrainConfig, seconds: float = 10.0, device: str = "cpu") -> dict[str, Any]:
    algo = HTARADrQ(cfg, seed=0, device=device)
    fill_random(algo, np.random.default_rng(0), per_ring=2 * cfg.batch_size)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def sub() -> None:
        algo.update_sub(0)
        sync()

    def master() -> None:
        algo.update_master(1)
        sync()

    row = {"algo": cfg.algo.name, "batch_size": cfg.batch_size, "height": cfg.height, "width": cfg.width,
           "averaged_k": cfg.effective_k, "encoder_dtype": cfg.net.encoder_dtype, "device": device,
           "device_name": torch.cuda.get_device_name() if device.startswith("cuda") else "cpu",
           "torch_threads": torch.get_num_threads(),
           "sub_updates_per_s": _rate(sub, seconds),
           "master_updates_per_s": _rate(master, seconds / 2) if algo.master else None}
    return {"benchmark": "learner", "machine": machine_info(), "results": [row]}
