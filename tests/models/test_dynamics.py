"""Shapes and contracts of the dynamics model that planners and query synthesis rely on."""

import pytest
import torch
import torch.nn.functional as F

from models import presets
from models.dynamics import DynamicsModel, Latent


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_shapes_every_preset(name, make_frames):
    torch.manual_seed(0)
    model = DynamicsModel(presets.get(name).dynamics).eval()
    d = model.config.latent_size
    obs, actions = make_frames(2, 2)
    with torch.no_grad():
        latent = model.encode(obs[:, :2], actions[:, :1])
        assert latent.h.shape == latent.c.shape == (2, d)
        nxt = model.next(latent, actions[:, 1])
        assert nxt.h.shape == (2, d)
        frame = model.decode(nxt)
        assert frame.shape == (2, 3, 72, 96)
        assert float(frame.min()) >= 0 and float(frame.max()) <= 1
        frames = model.imagine(obs[:, :2], actions[:, :1], actions[:, 1:])
        assert frames.shape == (2, 1, 3, 72, 96)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return DynamicsModel(presets.get("tiny").dynamics)


def test_gradients_reach_future_actions(tiny, make_frames):
    obs, actions = make_frames(2, 3)
    future = torch.zeros(2, 4, 2, requires_grad=True)
    tiny.imagine(obs, actions, future).mean().backward()
    assert future.grad is not None
    # every future action influences some later frame, and the last frame depends on all
    assert (future.grad.abs().sum(-1) > 0).all()


def test_imagine_equals_encode_next_decode(tiny, make_frames):
    obs, actions = make_frames(3, 4, seed=1)
    future = torch.rand(3, 5, 2) * 2 - 1
    with torch.no_grad():
        batched = tiny.imagine(obs, actions, future)
        latent = tiny.encode(obs, actions)
        stepwise = []
        for k in range(5):
            latent = tiny.next(latent, future[:, k])
            stepwise.append(tiny.decode(latent))
    torch.testing.assert_close(batched, torch.stack(stepwise, 1), atol=1e-5, rtol=1e-4)


def test_encoder_uses_previous_actions(tiny, make_frames):
    obs, actions = make_frames(1, 3)
    with torch.no_grad():
        a = tiny.encode(obs, actions).h
        b = tiny.encode(obs, -actions).h
    assert not torch.allclose(a, b)


def test_encode_at_matches_prefix_encodes(tiny, make_frames):
    obs, actions = make_frames(2, 6, seed=2)
    steps = torch.tensor([[1, 4, 6], [3, 2, 5]])
    with torch.no_grad():
        lat = tiny.encode_at(obs, actions, steps)
        for b in range(2):
            for n in range(3):
                s = int(steps[b, n])
                ref = tiny.encode(obs[b : b + 1, :s], actions[b : b + 1, : s - 1])
                torch.testing.assert_close(lat.h[b, n], ref.h[0], atol=1e-5, rtol=1e-4)
                torch.testing.assert_close(lat.c[b, n], ref.c[0], atol=1e-5, rtol=1e-4)


def test_latent_helpers(tiny, make_frames):
    obs, actions = make_frames(2, 2)
    latent = tiny.encode(obs, actions)
    fan = latent.repeat(128)
    assert fan.batch_size == 256
    torch.testing.assert_close(fan.h[:128], latent.h[:1].expand(128, -1))
    torch.testing.assert_close(fan.c[128:], latent.c[1:].expand(128, -1))
    assert latent[1].batch_size == 1 and latent[-1].batch_size == 1
    torch.testing.assert_close(latent[-1].h, latent.h[1:])
    assert Latent.cat([latent, latent[0]]).batch_size == 3
    assert latent.h.requires_grad and not latent.detach().h.requires_grad
    # 128 planner rollouts from one start state, batched
    with torch.no_grad():
        feats, last = tiny.rollout(latent[0].repeat(128), torch.zeros(128, 2, 2))
        assert feats.shape == (128, 2, tiny.config.latent_size) and last.batch_size == 128
        assert tiny.decode(feats).shape == (128, 2, 3, 72, 96)


def test_encode_rejects_mismatched_actions(tiny, make_frames):
    obs, actions = make_frames(1, 3)
    with pytest.raises(ValueError, match="T-1"):
        tiny.encode(obs, actions[:, :2])  # 4 frames need 3 actions


def test_encoder_strategies_agree(tiny, make_frames):
    obs, actions = make_frames(2, 7, seed=4)
    steps = torch.tensor([[2, 7, 5], [1, 3, 7]])
    out = {}
    for unrolled in (True, False):
        tiny.zero_grad()
        tiny.encoder_unrolled = unrolled
        lat = tiny.encode_at(obs, actions, steps)
        (lat.h.sum() + lat.c.sum()).backward()
        grad = tiny.encoder_lstm.weight_ih_l0.grad.clone()
        tiny.zero_grad()
        out[unrolled] = (lat.h.detach(), lat.c.detach(), grad)
    tiny.encoder_unrolled = None
    for a, b in zip(out[True], out[False], strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("channels_last", [True, False])
def test_film_leaky_relu_matches_the_broadcast_formula(dtype, channels_last):
    from models.dynamics import film_leaky_relu

    torch.manual_seed(0)
    x = torch.randn(3, 16, 9, 12, dtype=dtype)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    offset = torch.randn(3, 16, dtype=dtype, requires_grad=True)
    scale = torch.randn(3, 16, dtype=dtype, requires_grad=True)
    fast = film_leaky_relu(x, offset, scale, 0.2)
    assert fast.shape == x.shape
    assert fast.is_contiguous(memory_format=torch.channels_last) == channels_last
    grads = torch.autograd.grad(fast.float().square().sum(), (x, offset, scale))
    expected = torch.nn.functional.leaky_relu(
        torch.addcmul(offset[:, :, None, None], x, scale[:, :, None, None]), 0.2
    )
    expected_grads = torch.autograd.grad(expected.float().square().sum(), (x, offset, scale))
    assert torch.equal(fast, expected)  # the same arithmetic, element by element
    for got, want in zip(grads, expected_grads, strict=True):
        torch.testing.assert_close(got, want)


def _decoder_with_biased_deconvs(decoder, h):
    """The appendix's decoder written plainly: each transposed convolution adds its own bias."""
    from models.dynamics import film_leaky_relu

    fh, fw = decoder.first_shape
    x = decoder.linear(h).view(-1, decoder.first_channels, fh, fw)
    film = torch.split(decoder.film(h), [c for c in decoder.in_channels for _ in (0, 1)], -1)
    for i, deconv in enumerate(decoder.deconvs):
        x = deconv(film_leaky_relu(x, film[2 * i], 1.0 + film[2 * i + 1], decoder.slope))
    return torch.sigmoid(x)


@pytest.mark.parametrize("channels_last", [True, False])
def test_decoder_folds_each_bias_into_the_next_film_offset(channels_last):
    # The decoder applies a transposed convolution's bias through the next layer's FiLM
    # offset (and adds the last one before the sigmoid) because oneDNN's bias gradient of a
    # channels-last bf16 transposed convolution is slow; the function must be the same.
    torch.manual_seed(0)
    model = DynamicsModel(presets.get("tiny").dynamics_train.model)
    model.use_channels_last(channels_last)
    decoder = model.decoder
    for deconv in decoder.deconvs:  # biases far from their zero-ish initialisation
        torch.nn.init.normal_(deconv.bias, std=0.5)
    h = torch.randn(5, decoder.linear.in_features)
    got, want = decoder(h), _decoder_with_biased_deconvs(decoder, h)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    with torch.no_grad():  # planning's path: the first layer a transposed convolution again
        torch.testing.assert_close(decoder(h), want.detach(), atol=1e-5, rtol=1e-4)
    params = [d.bias for d in decoder.deconvs] + [d.weight for d in decoder.deconvs]
    got_grads = torch.autograd.grad(got.square().sum(), params)
    want_grads = torch.autograd.grad(want.square().sum(), params)
    for g, w in zip(got_grads, want_grads, strict=True):  # float32 sums in another order
        torch.testing.assert_close(g, w, atol=1e-4, rtol=1e-3)
    assert all(g.abs().sum() > 0 for g in got_grads[: len(decoder.deconvs)])


@pytest.mark.parametrize("channels_last", [True, False])
def test_add_channel_bias_matches_the_broadcast(channels_last):
    from models.dynamics import add_channel_bias

    torch.manual_seed(0)
    x = torch.randn(2, 3, 6, 8)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    bias = torch.randn(3, requires_grad=True)
    got = add_channel_bias(x, bias)
    assert torch.equal(got, x + bias[:, None, None])
    assert got.is_contiguous(memory_format=torch.channels_last) == channels_last
    (grad,) = torch.autograd.grad((got * torch.arange(got.numel()).view_as(got)).sum(), bias)
    (want,) = torch.autograd.grad(
        ((x + bias[:, None, None]) * torch.arange(x.numel()).view_as(x)).sum(), bias
    )
    torch.testing.assert_close(grad, want)


@pytest.mark.parametrize(
    "shape, channels, stride, padding, output_size",
    [
        ((3, 8, 3, 4), (8, 5), 3, 1, (9, 12)),  # the decoder's first layer
        ((2, 4, 5, 6), (4, 3), 2, 1, (10, 12)),
        ((2, 3, 4, 4), (3, 2), 1, 1, (4, 4)),
    ],
)
def test_conv_transpose_by_matmul_is_the_transposed_convolution(
    shape, channels, stride, padding, output_size
):
    from models.dynamics import conv_transpose_by_matmul

    torch.manual_seed(0)
    x = torch.randn(*shape, requires_grad=True)
    weight = torch.randn(*channels, 4 if stride > 1 else 3, 4 if stride > 1 else 3)
    weight.requires_grad_(True)
    got = conv_transpose_by_matmul(x, weight, (stride, stride), (padding, padding), output_size)
    h, w = shape[2:]
    k = weight.shape[2]
    output_padding = tuple(
        o - ((i - 1) * stride - 2 * padding + k) for i, o in zip((h, w), output_size, strict=True)
    )
    want = F.conv_transpose2d(x, weight, None, stride, padding, output_padding)
    assert got.shape == want.shape == (shape[0], channels[1], *output_size)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    probe = torch.randn_like(want)
    got_grads = torch.autograd.grad((got * probe).sum(), (x, weight))
    want_grads = torch.autograd.grad((want * probe).sum(), (x, weight))
    for g, w_ in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(g, w_, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("slope", [-0.1, float("nan")])
def test_decoder_rejects_a_negative_leaky_relu_slope(slope):
    import dataclasses

    config = dataclasses.replace(presets.get("tiny").dynamics_train.model, leaky_relu_slope=slope)
    with pytest.raises(ValueError, match="leaky_relu_slope must be >= 0"):
        DynamicsModel(config)
