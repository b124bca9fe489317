"""Shared building blocks: the inference max-pool matches PyTorch's exactly; the CPU dropout
is dropout."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from models.layers import Dropout, MaxPool3x3s2, max_pool_3x3_s2


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("shape", [(3, 8, 72, 96), (2, 16, 36, 48), (1, 4, 18, 24), (2, 3, 7, 9)])
def test_inference_max_pool_equals_pytorchs(shape, channels_last: bool, dtype) -> None:  # noqa: ANN001
    torch.manual_seed(0)
    x = torch.randn(*shape).relu().to(dtype)  # the zeros of a ReLU make ties
    x[0, 0, 1, 1] = float("nan")
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    expected = F.max_pool2d(x, 3, stride=2, padding=1)
    got = max_pool_3x3_s2(x)
    assert got.shape == expected.shape and got.dtype == dtype
    assert torch.equal(got.nan_to_num(7.0), expected.nan_to_num(7.0))
    assert got.isnan().sum() == expected.isnan().sum() > 0
    # With gradients flowing, the module is PyTorch's pooling (and its backward) exactly.
    leaf = x.detach().float().requires_grad_()
    MaxPool3x3s2()(leaf).nansum().backward()
    reference = leaf.detach().clone().requires_grad_()
    F.max_pool2d(reference, 3, stride=2, padding=1).nansum().backward()
    assert torch.equal(leaf.grad, reference.grad)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
@pytest.mark.parametrize("channels_last", [False, True])
def test_dropout_keeps_one_minus_p_scaled_and_masks_the_gradient(channels_last, dtype) -> None:  # noqa: ANN001
    torch.manual_seed(0)
    x = torch.rand(8, 16, 36, 48, dtype=dtype) + 1.0  # no zeros of its own
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    drop = Dropout(0.1)
    y = drop(x)
    assert y.shape == x.shape and y.dtype == dtype
    assert y.is_contiguous(memory_format=torch.channels_last) == channels_last
    kept = y != 0
    n = kept.numel()  # 221,184: the kept fraction's standard deviation is 0.00064
    assert abs(kept.float().mean().item() - 0.9) < 0.004
    scale = torch.tensor(1 / 0.9, dtype=dtype)
    assert torch.equal(y[kept], x.detach()[kept] * scale)
    (grad,) = torch.autograd.grad(y.float().sum(), x)
    assert torch.equal(grad[kept], scale.expand(int(kept.sum())))
    assert torch.equal(grad[~kept], torch.zeros(n - int(kept.sum()), dtype=dtype))
    # Independent per element: no correlation between neighbouring channels or pixels.
    k = kept.float()
    for a, b in ((k[:, 1:], k[:, :-1]), (k[..., 1:], k[..., :-1])):
        assert abs((a * b).mean().item() - 0.81) < 0.005


def test_dropout_is_seeded_by_torch_and_off_in_eval() -> None:
    x = torch.ones(4, 8, 18, 24)
    drop = Dropout(0.1)
    torch.manual_seed(1)
    first, second = drop(x), drop(x)
    torch.manual_seed(1)
    assert torch.equal(drop(x), first)  # the same seed, the same masks
    assert not torch.equal(first, second)  # a new mask on every call
    assert torch.equal(drop.eval()(x), x)
    assert torch.equal(Dropout(0.0)(x), x)
    odd = torch.ones(3, 5, 7)  # any shape, an odd number of elements
    assert Dropout(0.5)(odd).shape == odd.shape
