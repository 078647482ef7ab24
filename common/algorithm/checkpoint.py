"""Checkpoints: safetensors for every network and optimiser tensor, JSON for
the rest (config, counters, epsilon, versions, RNG states). Never pickle: a
checkpoint may come from another machine, and torch.load on foreign files is
how code gets executed (docs/references.md, "Checkpoints").

Inside a run folder (navctl.common.runfolder):
    run/checkpoints/step_000500/    networks.safetensors, optim.safetensors, state.json
                                    (+ replay.npz in the newest checkpoint only)
    run/checkpoints/latest          name of the newest complete checkpoint
state.json holds the config, the counters and the observation
normalisation the model was trained with, so a checkpoint copied on its
own (a shipped policy) still says how to fly it.
A checkpoint folder is written under a temporary name and renamed when
complete, so a crash mid-write never leaves a half checkpoint as `latest`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from navctl.common import runfolder
from navctl.common.algorithm.agent import Agent
from navctl.common.algorithm.config import TrainConfig
from navctl.common.sim.observation import Normalisation

FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with the reason in words."""


def _flatten_optim(prefix: str, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for name, value in st.items():
            key = f"{prefix}.{pid}.{name}"
            if torch.is_tensor(value):
                tensors[key] = value.detach().cpu().contiguous()
            else:
                scalars[key] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optim(prefix: str, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, value in list(tensors.items()) + list(meta["scalars"].items()):
        if key.startswith(prefix + "."):
            pid, name = key[len(prefix) + 1:].split(".", 1)
            state.setdefault(int(pid), {})[name] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def save(run: Path, step: int, modules: dict[str, torch.nn.Module],
         optimizers: dict[str, torch.optim.Optimizer], state: dict[str, Any], cfg: TrainConfig,
         large: dict[str, Callable[[Path], None]] | None = None,
         observation: Normalisation | None = None) -> Path:
    """Write checkpoint `step` of a run; returns its folder. `large` names
    files (the replay) and their writers: they are written into this
    checkpoint before it becomes `latest`, and removed from the older ones
    after (a run keeps one copy, not one per checkpoint). `observation`
    defaults to the run's (its run.json), where it has one."""
    run = Path(run)
    if observation is None and (run / runfolder.META).is_file():
        observation = runfolder.read(run, cfg).observation
    ckdir = run / runfolder.CHECKPOINTS
    ckdir.mkdir(parents=True, exist_ok=True)
    final = ckdir / f"step_{step:09d}"
    tmp = ckdir / f".tmp_{step:09d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    nets = {f"{name}.{k}": v.detach().cpu().contiguous() for name, m in modules.items()
            for k, v in m.state_dict().items()}
    save_file(nets, str(tmp / "networks.safetensors"))
    opt_tensors, opt_meta = {}, {}
    for name, opt in optimizers.items():
        t, meta = _flatten_optim(name, opt)
        opt_tensors.update(t)
        opt_meta[name] = meta
    if optimizers:  # a policy-only checkpoint has none
        save_file(opt_tensors, str(tmp / "optim.safetensors"))
    doc = {"format": FORMAT, "step": step, "algo": cfg.algo.name, "config": cfg.to_dict(),
           "optim": opt_meta, "state": state}
    if observation is not None:
        doc["observation"] = observation.to_dict()
    (tmp / "state.json").write_text(json.dumps(doc, indent=1))
    for name, write in (large or {}).items():
        write(tmp / name)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    (ckdir / "latest.tmp").write_text(final.name)
    os.replace(ckdir / "latest.tmp", ckdir / "latest")
    for name in large or {}:
        for old in ckdir.glob(f"step_*/{name}"):
            if old.parent != final:
                old.unlink()
    return final


def resolve(path: Path) -> Path:
    """A run folder, its checkpoints folder or one checkpoint -> the checkpoint folder."""
    path = Path(path)
    for candidate in (path / runfolder.CHECKPOINTS / "latest", path / "latest"):
        if candidate.is_file():
            return candidate.parent / candidate.read_text().strip()
    if (path / "state.json").is_file():
        return path
    raise CheckpointError(f"no checkpoint at {path} (expected a run folder, its checkpoints/ "
                          f"or a step_* folder)")


def read_state(path: Path) -> dict[str, Any]:
    ck = resolve(path)
    try:
        doc = json.loads((ck / "state.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{ck}/state.json is unreadable: {e}") from None
    if doc.get("format") != FORMAT:
        raise CheckpointError(f"{ck} has checkpoint format {doc.get('format')!r}, this navctl reads {FORMAT}")
    doc["path"] = str(ck)
    return doc


def config_of(path: Path) -> TrainConfig:
    doc = read_state(path)
    try:
        return TrainConfig.from_dict(doc["config"])
    except (KeyError, ValueError, TypeError) as e:   # TypeError: a value of the wrong type
        raise CheckpointError(f"{doc['path']}/state.json holds no config this navctl reads: {e}") from None


def normalisation(path: Path) -> Normalisation:
    """The observation normalisation a checkpoint's model was trained with:
    its own record, else (a checkpoint from before it was recorded) its run
    folder's run.json; CheckpointError where neither says it."""
    doc = read_state(path)
    ck = Path(doc["path"])
    try:
        if "observation" in doc:
            return Normalisation.from_dict(doc["observation"])
        run = ck.parent.parent
        if (run / runfolder.META).is_file():
            return runfolder.read(run, config_of(ck)).observation
    except ValueError as e:
        raise CheckpointError(f"{ck}: {e}") from None
    raise CheckpointError(f"{ck} does not record the observation normalisation it was trained with, and "
                          f"no run.json beside it does: fly it from its run folder, or re-export it with "
                          f"`navctl export --policy` from there")


def load(path: Path, modules: dict[str, torch.nn.Module], optimizers: dict[str, torch.optim.Optimizer],
         cfg: TrainConfig) -> dict[str, Any]:
    """Load a checkpoint into the given modules and optimisers (those present),
    refusing another algorithm, a corrupt file or a mismatched shape."""
    doc = read_state(path)
    ck = Path(doc["path"])
    if doc["algo"] != cfg.algo.name:
        raise CheckpointError(f"{ck} holds a {doc['algo']} checkpoint, not {cfg.algo.name}")
    try:
        nets = load_file(str(ck / "networks.safetensors"))
        opt_tensors = load_file(str(ck / "optim.safetensors")) if optimizers else {}
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{ck}: corrupt or missing tensors file ({e})") from None
    for name, m in modules.items():
        prefix = name + "."
        sd = {k[len(prefix):]: v for k, v in nets.items() if k.startswith(prefix)}
        try:
            m.load_state_dict(sd, strict=True)
        except RuntimeError as e:
            first = str(e).strip().splitlines()
            raise CheckpointError(f"{ck}: network {name!r} does not fit this configuration: "
                                  f"{' '.join(first[:3])}") from None
    for name, opt in optimizers.items():
        if name not in doc["optim"]:
            raise CheckpointError(f"{ck}: no optimiser state {name!r}")
        opt.load_state_dict(_unflatten_optim(name, opt_tensors, doc["optim"][name]))
    return doc["state"]


def load_agent(path: Path, seed: int = 0, device: str = "cpu") -> Agent:
    """The acting networks of a checkpoint (sub-policies' trunk + actor, the
    master) as an Agent, without replay or optimisers: for eval and the pilot.

    On the CPU it sets this process to one torch thread: acting is one
    observation at a time, which a second thread never speeds up, and beside
    other busy processes torch's spinning threads cost far more (5 episodes of
    C next to a training run on 2 cores: 27-33 s with 2 threads, 0.5-0.7 s
    with 1)."""
    if device == "cpu":
        torch.set_num_threads(1)
    agent = Agent.fresh(config_of(path), seed=seed, device=device)
    load(path, agent.modules(), {}, agent.cfg)
    return agent


def save_policy(path: Path, out: Path) -> Path:
    """The acting networks of a checkpoint alone (no targets, snapshots or
    optimiser state: a tenth of the size) as a checkpoint folder that
    `load_agent`, `navctl eval` and the pilot read; for shipping a policy."""
    doc = read_state(path)
    agent = load_agent(path)
    return save(out, int(doc["step"]), agent.modules(), {}, {"source": doc["path"]}, agent.cfg,
                observation=normalisation(path))
