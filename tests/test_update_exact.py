"""The optimised sub-policy update against the plain one of tests/reference.py:
from the same weights, batches and random streams, several updates leave the
same parameters (README, "Learner speed": every speed-up kept is exact)."""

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
        # equal to float rounding: oneDNN's channels-last kernels sum in another order than NCHW's
        torch.testing.assert_close(got[name], want[name], rtol=1e-4, atol=1e-5, msg=name)
    unchanged = [n for n in want if n.startswith(("critic.", "actor.")) and torch.equal(want[n], initial[n])]
    assert not unchanged, f"the updates left {unchanged} as initialised: the comparison would prove nothing"
