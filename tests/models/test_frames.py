import numpy as np
import pytest
import torch

from models.frames import to_tensor, to_uint8


def test_round_trip_and_layout():
    x = np.random.default_rng(0).integers(0, 256, (2, 5, 72, 96, 3), dtype=np.uint8)
    t = to_tensor(x)
    assert t.shape == (2, 5, 3, 72, 96) and t.dtype == torch.float32
    assert float(t.min()) >= 0 and float(t.max()) <= 1
    assert torch.allclose(t[1, 2, 0], torch.as_tensor(x[1, 2, :, :, 0]).float() / 255)
    np.testing.assert_array_equal(to_uint8(t), x)
    np.testing.assert_array_equal(to_uint8(to_tensor(torch.as_tensor(x))), x)


def test_wrong_shape_says_what_is_expected():
    with pytest.raises(ValueError, match="72, 96, 3"):
        to_tensor(np.zeros((96, 72, 3), np.uint8))
    with pytest.raises(ValueError, match="3, 72, 96"):
        to_uint8(torch.zeros(72, 96, 3))
