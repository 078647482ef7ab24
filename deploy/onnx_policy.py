"""The policy without torch: `export` writes a checkpoint's acting networks as
one ONNX graph, `OnnxAgent` runs it with onnxruntime behind the same
`Acting` window and master/sub switching as the torch `Agent`.

The graph takes the uint8 window (1, T, H, W) and the state (1, 3) and
returns every network's answer at once: the master's Q-values (1, M), each
sub-policy's mean action (1, M) and attention weights (1, M, T). Running all
M sub-policies costs a little more than running the active one, and keeps
the graph free of control flow. The TrainConfig, the checkpoint's step and
the observation normalisation travel in the model's metadata, so the file is
all a companion computer needs.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from navctl.common.algorithm.acting import Acting
from navctl.common.algorithm.config import TrainConfig
from navctl.common.sim.observation import STATE_SIZE, Normalisation

OPSET = 17
META_KEY = "navctl"


def export(checkpoint_path: Path, out: Path) -> dict:
    """Write the acting networks of a checkpoint to `out` (ONNX); returns the
    metadata stored with it."""
    import onnx
    import torch

    from navctl.common.algorithm import checkpoint

    agent = checkpoint.load_agent(checkpoint_path)
    cfg = agent.cfg

    class Graph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.subs = torch.nn.ModuleList(agent.subs)
            self.master = agent.master

        def forward(self, frames: torch.Tensor, state: torch.Tensor):
            actions, attention = [], []
            for sub in self.subs:
                feats, weights = sub.critic.features(frames, state)
                actions.append(sub.actor.mean_action(feats))
                attention.append(weights if weights is not None else torch.zeros(1, cfg.net.frames))
            q = self.master(frames, state) if self.master is not None else torch.zeros(1, 1)
            return q, torch.cat(actions, dim=1), torch.stack(attention, dim=1)

    frames = torch.zeros(1, cfg.net.frames, cfg.height, cfg.width, dtype=torch.uint8)
    state = torch.zeros(1, STATE_SIZE)
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        # the TorchScript exporter is deprecated in favour of one that needs
        # onnxscript, and it warns about LSTM batch sizes: ours is always 1
        warnings.simplefilter("ignore")
        torch.onnx.export(Graph().eval(), (frames, state), str(out), input_names=["frames", "state"],
                          output_names=["master_q", "actions", "attention"], opset_version=OPSET, dynamo=False)
    meta = {"config": cfg.to_dict(), "step": int(checkpoint.read_state(checkpoint_path)["step"]),
            "checkpoint": str(checkpoint.resolve(checkpoint_path)),
            "observation": checkpoint.normalisation(checkpoint_path).to_dict()}
    model = onnx.load(str(out))
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta)
    onnx.save(model, str(out))
    return meta


class OnnxAgent(Acting):
    """An exported policy on onnxruntime (CPU), deterministic only: the pilot
    flies the mean action as evaluation does."""

    def __init__(self, path: Path, seed: int = 0, threads: int = 1):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            meta = json.loads(self.session.get_modelmeta().custom_metadata_map[META_KEY])
            self.cfg = TrainConfig.from_dict(meta["config"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise ValueError(f"{path} is not a navctl ONNX policy: {e}") from None
        if "observation" not in meta:
            raise ValueError(f"{path} does not record the observation normalisation it was trained with "
                             "(exported by an older navctl): export it again with `navctl export --onnx`")
        self.observation = Normalisation.from_dict(meta["observation"])
        self.step = int(meta["step"])
        cfg = self.cfg
        super().__init__(cfg.net.frames, cfg.height, cfg.width, cfg.algo.hierarchical, cfg.n_sub_policies,
                         cfg.sub_steps, seed, cfg.master_keep_margin)
        self._outputs: list[np.ndarray] | None = None

    def run(self) -> list[np.ndarray]:
        """master_q (1, M), actions (1, M), attention (1, M, T) for the current
        window (computed once per step)."""
        if self._outputs is None:
            self._outputs = self.session.run(None, {"frames": self.window[None], "state": self.state[None]})
        return self._outputs

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        super().reset(obs)
        self._outputs = None

    def observe(self, obs: dict[str, np.ndarray]) -> None:
        super().observe(obs)
        self._outputs = None

    def master_values(self) -> np.ndarray:
        return self.run()[0][0]

    def sub_action(self, k: int, deterministic: bool) -> tuple[np.ndarray, np.ndarray | None]:
        if not deterministic:
            raise ValueError("an ONNX policy acts deterministically only (mean action)")
        _, actions, attention = self.run()
        return actions[0, k:k + 1].astype(np.float32), (attention[0, k] if self.cfg.algo.attention else None)
