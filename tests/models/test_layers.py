"""Shared building blocks: the inference max-pool matches PyTorch's exactly."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from models.layers import MaxPool3x3s2, max_pool_3x3_s2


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
