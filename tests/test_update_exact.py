"""The optimised sub-policy update against the plain one of tests/reference.py:
from the same weights, batches and random streams, several updates leave the
same parameters (docs/performance.md, "Learner speed": every speed-up kept is exact)."""

from __future__ import annotations

import copy

import pytest
import torch

from navctl.learner.updates import SubLearner
import reference
from test_learning import batch_of, tiny


def _params(learner: SubLearner) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v for name, m in learner.modules().items() for k, v in m.state_dict().items()}


@pytest.mark.parametrize("algo", ["sac", "drq", "adrq", "taradrq"])
def test_the_update_leaves_the_parameters_of_the_plain_update(algo):
    cfg = tiny(algo, averaged_k=3, snapshot_every=2, target_every=1, actor_every=2)
    torch.manual_seed(0)
    fast = SubLearner(cfg)
    plain, initial = copy.deepcopy(fast), _params(copy.deepcopy(fast))
    for step in range(6):
        batch = batch_of(cfg, seed=step)
        torch.manual_seed(100 + step)
        fast.update(batch, torch.Generator().manual_seed(step))
        torch.manual_seed(100 + step)
        reference.update(plain, batch, torch.Generator().manual_seed(step))
    got, want = _params(fast), _params(plain)
    assert got.keys() == want.keys()
    for name in want:
        # equal to float rounding (oneDNN's channels-last kernels sum in another order than NCHW's:
        # ~3e-8 here), where six updates move a parameter by up to ~1.5e-3 and a semantic
        # difference (the actor on features from after the critic's step) shows as ~1e-4
        diff = (got[name] - want[name]).abs().max().item()
        assert diff < 1e-6, f"{name} differs by {diff:.2e}"
    unchanged = [n for n in want if n.startswith(("critic.", "actor.")) and torch.equal(want[n], initial[n])]
    assert not unchanged, f"the updates left {unchanged} as initialised: the comparison would prove nothing"
