"""GraphedTrainStep on the CPU: its eager path is the plain training step, the warm-up that CUDA
graph capture needs leaves no trace, and batches that would not fit the captured graph are refused
by name. (The capture itself needs a GPU: bench/g0tiny_train.py runs it there.)"""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from plug_vla.accel.graphed import GraphedTrainStep


def make() -> tuple[nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(6, 16), nn.SiLU(), nn.Linear(16, 3))
    return net, torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=0.1)


def batches(n: int, b: int = 4) -> list[dict[str, torch.Tensor]]:
    g = torch.Generator().manual_seed(1)
    return [{"x": torch.randn(b, 6, generator=g), "y": torch.randn(b, 3, generator=g) * 5} for _ in range(n)]


def loss_of(net: nn.Module):  # noqa: ANN201
    return lambda batch: ((net(batch["x"]) - batch["y"]) ** 2).mean()


def test_eager_path_is_the_plain_step_with_clipping() -> None:
    net, opt = make()
    ref = copy.deepcopy(net)
    ref_opt = torch.optim.AdamW(ref.parameters(), lr=1e-2, weight_decay=0.1)
    step = GraphedTrainStep(loss_of(net), list(net.parameters()), opt, clip_norm=0.5)
    assert not step.enabled  # CPU parameters: no graph
    clipped = []
    for batch in batches(3):
        got = step(batch)
        loss = loss_of(ref)(batch)
        loss.backward()
        clipped.append(float(torch.nn.utils.clip_grad_norm_(ref.parameters(), 0.5)))
        ref_opt.step()
        ref_opt.zero_grad(set_to_none=True)
        assert torch.equal(got, loss.detach())
    assert max(clipped) > 0.5  # the clip really acted
    for a, b in zip(net.parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert a.grad is None  # gradients are released after each eager step


def test_warm_up_for_capture_leaves_parameters_and_optimizer_as_fresh() -> None:
    net, opt = make()
    fresh, fresh_opt = make()
    step = GraphedTrainStep(loss_of(net), list(net.parameters()), opt, clip_norm=1.0, warmup=3)
    data = batches(2)
    step.warm_and_restore(data[0])
    assert opt.state  # the warm-up created the optimizer state the graph will own
    for a, b in zip(net.parameters(), fresh.parameters(), strict=True):
        assert torch.equal(a, b)
    # the next real step equals a step of a fresh model + optimizer (zeroed Adam state == fresh)
    before = [p.detach().clone() for p in net.parameters()]
    step(data[1])
    ref = GraphedTrainStep(loss_of(fresh), list(fresh.parameters()), fresh_opt, clip_norm=1.0)
    ref(data[1])
    for a, b in zip(net.parameters(), fresh.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-7)
    assert all(not torch.equal(a, b) for a, b in zip(net.parameters(), before, strict=True))


def test_batches_that_do_not_fit_the_graph_are_refused_by_key() -> None:
    net, opt = make()
    step = GraphedTrainStep(loss_of(net), list(net.parameters()), opt)
    step(batches(1)[0])
    with pytest.raises(ValueError, match=r"batch\['x'\] is \(3, 6\).*first batch had \(4, 6\).*drop or pad"):
        step(batches(1, b=3)[0])
    with pytest.raises(ValueError, match="keys"):
        step({"x": torch.randn(4, 6)})
    with pytest.raises(ValueError, match="CUDA"):
        GraphedTrainStep(loss_of(net), list(net.parameters()), opt, enabled=True)
