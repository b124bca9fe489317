"""The learned simulator: encoder, next-state model and FiLM decoder of the paper's appendix
"Dynamics model", and its training loss (latent overshooting with subsampling).

Conventions (whole project): a trajectory of T steps has T+1 frames and T actions;
``actions[t]`` takes ``frames[t]`` to ``frames[t+1]``. Actions are float ``(..., 2)`` in [-1, 1].
Frames inside the model are float ``(..., 3, 72, 96)`` in [0, 1] (see :mod:`models.frames`).

Architecture (sizes from :class:`DynamicsConfig`; paper values in brackets):

- encoder residual network (channels [16, 32, 32], two residual blocks per stage) applied to
  every frame, flattened (32 x 9 x 12 = 3456 features);
- encoder LSTM (1024 units) over the sequence of frame features. **Design choice:** the input at
  step t is ``[features(o_t), a_{t-1}]`` with ``a_{-1} = 0``; the paper's encoder sees only
  observations, but appending the previous action costs 8k of 18M parameters and tells the
  latent how the agent was moving (momentum), which frames alone show only indirectly;
- the encoder LSTM's final state ``(h, c)`` is the latent; the next-state LSTM (1024 units,
  input: the action) starts from it and advances it one action at a time;
- the decoder maps ``h`` to a frame: linear to 3x4x1024, then five FiLM-conditioned
  (scale = 1 + linear(h), offset = linear(h)) leaky-ReLU + transposed-conv layers to
  9x12, 18x24, 36x48, 72x96, 72x96 (strides 3, 2, 2, 2, 1), sigmoid.

The latent after :meth:`DynamicsModel.encode` summarises the observed frames; decoding is only
trained on latents produced by :meth:`DynamicsModel.next` / :meth:`DynamicsModel.rollout`
(predicted frames), exactly as in the paper's loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.frames import CHANNELS, HEIGHT, WIDTH
from models.layers import ResNetTrunk

ACTION_SIZE = 2
"""Actions are (forward, turn) in [-1, 1]."""
FRAME_SKIPS = ("none", "warp")
"""Choices of :attr:`DynamicsConfig.frame_skip`."""


@dataclass(frozen=True)
class DynamicsConfig:
    """Sizes of the dynamics model. Presets change these numbers, never the structure."""

    encoder_channels: tuple[int, ...] = (16, 32, 32)
    """Channels of the three stages of the encoder residual network."""
    encoder_blocks: int = 2
    """Residual blocks per encoder stage."""
    latent_size: int = 1024
    """Units of the encoder LSTM and of the next-state LSTM (the latent state size)."""
    decoder_first_channels: int = 1024
    """Channels of the decoder's first 3x4 feature map (the reshaped linear output)."""
    decoder_channels: tuple[int, ...] = (512, 256, 128, 64)
    """Output channels of the first four transposed convolutions (the fifth outputs RGB)."""
    action_size: int = ACTION_SIZE
    """Size of one action vector."""
    leaky_relu_slope: float = 0.01
    """Negative slope of the decoder's leaky ReLUs (JAX/Haiku and PyTorch default)."""
    frame_skip: str = "none"
    """Path from the last observed frame to every predicted one. "none": the paper's (the
    latent is the only path); "warp": the frame warped by affine transforms predicted from
    ``h``, blended with the decoded image by masks the decoder outputs (Finn et al. 2016's
    STP predictor; see :class:`FrameWarp`). A change of structure for CPU budgets, where the
    paper's pure-latent design draws no objects (docs/architecture.md, "The learned
    simulator")."""
    warp_transforms: int = 1
    """With ``frame_skip="warp"``: how many affine transforms (each with its own mask)."""


@dataclass(frozen=True)
class Latent:
    """The dynamics model's latent state: the LSTM state ``(h, c)``, each ``(B, latent_size)``,
    and, for a model with a frame skip path, the last observed frame it warps.

    Planners treat it as opaque: fan one start state out with :meth:`repeat`, pick rows with
    ``latent[idx]``, cut the graph with :meth:`detach`; every operation keeps the parts
    together, so the frame travels with the state through the planner, query synthesis and
    the loss.
    """

    h: torch.Tensor
    """LSTM hidden state (B, latent_size); the decoder's input."""
    c: torch.Tensor
    """LSTM cell state (B, latent_size)."""
    frame: torch.Tensor | None = None
    """The last observed frame (B, 3, 72, 96) in [0, 1] (``frame_skip="warp"``), else None.
    :meth:`DynamicsModel.next` keeps it: every prediction warps the same observed frame."""

    @property
    def batch_size(self) -> int:
        """Number of states B."""
        return self.h.shape[0]

    def _map(self, fn) -> Latent:  # noqa: ANN001
        frame = None if self.frame is None else fn(self.frame)
        return Latent(fn(self.h), fn(self.c), frame)

    def repeat(self, n: int) -> Latent:
        """Each state repeated ``n`` times consecutively: (B, D) -> (B * n, D)."""
        return self._map(lambda t: t.repeat_interleave(n, dim=0))

    def detach(self) -> Latent:
        """The same state, cut from the autograd graph."""
        return self._map(torch.Tensor.detach)

    def to(self, *args, **kwargs) -> Latent:
        """``Tensor.to`` on every part."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def __getitem__(self, index) -> Latent:
        """Rows along the batch dimension; an integer index keeps the batch dimension."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return self._map(lambda t: t[index])

    @staticmethod
    def cat(latents: list[Latent]) -> Latent:
        """Concatenate along the batch dimension."""
        frames = [x.frame for x in latents]
        if any(f is None for f in frames) and not all(f is None for f in frames):
            raise ValueError("cannot concatenate latents with and without an observed frame")
        return Latent(
            torch.cat([x.h for x in latents]),
            torch.cat([x.c for x in latents]),
            None if frames[0] is None else torch.cat(frames),
        )

    def _lstm_state(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.h.unsqueeze(0).contiguous(), self.c.unsqueeze(0).contiguous()


class FiLMDecoder(nn.Module):
    """Latent ``h`` -> frame, the appendix's FiLM-conditioned deconvolutional network."""

    first_shape = (3, 4)
    output_shapes = ((9, 12), (18, 24), (36, 48), (HEIGHT, WIDTH), (HEIGHT, WIDTH))
    strides = (3, 2, 2, 2, 1)
    kernels = (4, 4, 4, 4, 3)

    def __init__(self, config: DynamicsConfig, extra_channels: int = 0) -> None:
        super().__init__()
        if len(config.decoder_channels) != 4:
            raise ValueError(
                f"decoder_channels must have 4 entries (the fifth layer outputs RGB), got "
                f"{config.decoder_channels}"
            )
        if not config.leaky_relu_slope >= 0:
            raise ValueError(
                f"leaky_relu_slope must be >= 0 (the leaky ReLUs run in place and their backward "
                f"reads the sign of the output), got {config.leaky_relu_slope}"
            )
        self.slope = config.leaky_relu_slope
        self.first_channels = config.decoder_first_channels
        h, w = self.first_shape
        self.linear = nn.Linear(config.latent_size, config.decoder_first_channels * h * w)
        in_channels = (config.decoder_first_channels, *config.decoder_channels)
        out_channels = (*config.decoder_channels, CHANNELS + extra_channels)
        self.in_channels = in_channels
        # One linear for every layer's scale and offset: the same parameters as ten separate
        # linears (the pseudocode's), in one matmul.
        self.film = nn.Linear(config.latent_size, 2 * sum(in_channels))
        self.deconvs = nn.ModuleList()
        size = self.first_shape
        for cin, cout, k, s, target in zip(
            in_channels, out_channels, self.kernels, self.strides, self.output_shapes, strict=True
        ):
            # PyTorch's padding/output_padding chosen so that out = in * stride, like TF 'SAME'
            # with an explicit output_shape.
            pad = (k - s + 1) // 2 if s > 1 else (k - 1) // 2
            out_pad = tuple(
                t - ((i - 1) * s - 2 * pad + k) for i, t in zip(size, target, strict=True)
            )
            self.deconvs.append(
                nn.ConvTranspose2d(cin, cout, k, stride=s, padding=pad, output_padding=out_pad)
            )
            size = target

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """(N, latent_size) -> (N, 3, 72, 96) in [0, 1]"""
        return torch.sigmoid(self.logits(h))

    def logits(self, h: torch.Tensor) -> torch.Tensor:
        """(N, latent_size) -> (N, 3 + extra_channels, 72, 96) before the sigmoid."""
        fh, fw = self.first_shape
        x = self.linear(h).view(-1, self.first_channels, fh, fw)
        film = self.film(h)
        offsets_scales = torch.split(film, [c for c in self.in_channels for _ in (0, 1)], dim=-1)
        bias = None
        for i, deconv in enumerate(self.deconvs):
            offset, scale = offsets_scales[2 * i], 1.0 + offsets_scales[2 * i + 1]
            if bias is not None:
                # The previous layer's bias, folded into this FiLM's offset:
                # offset + (y + b) * scale = (offset + b * scale) + y * scale.
                offset = (offset + bias * scale).to(offset.dtype)
            x = film_leaky_relu(x, offset, scale, self.slope)
            if i == 0 and torch.is_grad_enabled():  # training and query synthesis
                x = conv_transpose_by_matmul(
                    x, deconv.weight, deconv.stride, deconv.padding, self.output_shapes[0]
                )
                if self.deconvs[1].weight.is_contiguous(memory_format=torch.channels_last):
                    x = x.contiguous(memory_format=torch.channels_last)
            else:
                x = F.conv_transpose2d(
                    x, deconv.weight, None, deconv.stride, deconv.padding, deconv.output_padding
                )
            bias = deconv.bias
        return add_channel_bias(x, bias.to(x.dtype))


class FrameWarp(nn.Module):
    """The frame skip path: the last observed frame, warped and blended into the prediction.

    ``pred = w_0 * sigmoid(rgb(h)) + sum_k w_k * warp(frame; theta_k(h))`` where each
    ``theta_k`` is an affine scale and x/y shift (a linear layer on ``h``; zero-initialised,
    so every transform starts as the identity) and ``w = softmax(mask logits)`` over K + 1
    channels that the decoder's last layer outputs beside RGB. The mask logits of the warps
    start at ``WARP_BIAS``, so an untrained model predicts the last observed frame (at
    least 98% of each pixel's weight). Scale and shift cover turning (a horizontal shift)
    and walking (a zoom about the horizon); several transforms with their own masks let
    near and far parts of the image move differently (Finn et al. 2016, STP).
    """

    WARP_BIAS = 4.0
    """Initial mask logit of each warped frame (the decoded image's starts at 0)."""

    def __init__(self, latent_size: int, transforms: int) -> None:
        super().__init__()
        if transforms < 1:
            raise ValueError(f"warp_transforms must be at least 1, got {transforms}")
        self.transforms = transforms
        self.theta = nn.Linear(latent_size, 3 * transforms)
        nn.init.zeros_(self.theta.weight)
        nn.init.zeros_(self.theta.bias)

    def init_mask_bias(self, bias: torch.Tensor) -> None:
        """Set the decoder's last-layer bias of the K + 1 mask channels (after RGB)."""
        with torch.no_grad():
            bias[CHANNELS] = 0.0
            bias[CHANNELS + 1 :] = self.WARP_BIAS + math.log(self.transforms)

    def affine(self, h: torch.Tensor) -> torch.Tensor:
        """(N, latent_size) -> (N, K, 2, 3) affine matrices in ``F.affine_grid``'s units."""
        p = self.theta(h.float()).view(-1, self.transforms, 3)
        scale = torch.exp(p[..., 0])
        zero = torch.zeros_like(scale)
        rows = (
            torch.stack([scale, zero, p[..., 1]], -1),
            torch.stack([zero, scale, p[..., 2]], -1),
        )
        return torch.stack(rows, dim=-2)

    def forward(
        self, h: torch.Tensor, frame: torch.Tensor, logits: torch.Tensor, decoded: bool = True
    ) -> torch.Tensor:
        """h (N, D), frame (N, 3, 72, 96), decoder logits (N, 3 + K + 1, 72, 96) -> frames
        (N, 3, 72, 96) float32 in [0, 1]. ``decoded=False`` leaves the decoded image out of
        the blend (its weight 0; the warps' weights renormalised): only warps of ``frame``."""
        n, k = h.shape[0], self.transforms
        logits = logits.float()
        if not decoded:  # the decoded image's mask logit (channel CHANNELS) to -inf
            off = torch.full_like(logits[:, :1], -1e9)
            logits = torch.cat([logits[:, :CHANNELS], off, logits[:, CHANNELS + 1 :]], 1)
        grid = F.affine_grid(
            self.affine(h).reshape(n * k, 2, 3), [n * k, CHANNELS, HEIGHT, WIDTH], False
        )
        source = frame.float().expand(n, -1, -1, -1)
        if k > 1:
            source = source.repeat_interleave(k, dim=0)
        warped = F.grid_sample(source, grid, padding_mode="border", align_corners=False)
        weights = torch.softmax(logits[:, CHANNELS:], dim=1)
        pred = weights[:, :1] * torch.sigmoid(logits[:, :CHANNELS])
        warped = warped.view(n, k, CHANNELS, HEIGHT, WIDTH)
        return pred + (weights[:, 1:, None] * warped).sum(dim=1)


def conv_transpose_by_matmul(
    x: torch.Tensor,
    weight: torch.Tensor,
    stride: tuple[int, ...],
    padding: tuple[int, ...],
    output_size: tuple[int, int],
) -> torch.Tensor:
    """``F.conv_transpose2d(x, weight, None, stride, padding)`` at ``output_size``, as one
    matmul and a fold (col2im): every input pixel times the weight, overlap-added.

    x (N, C_in, H, W), weight (C_in, C_out, kh, kw) -> (N, C_out, *output_size). For the
    decoder's first layer (3 x 4 pixels, stride 3) oneDNN's transposed convolution
    backward reached 60-90 GFLOP/s in bf16 at the appendix's 1024 -> 512 channels; this
    form's forward + backward is 3-4x faster there (one large matmul each way) and as fast
    at `small`'s 256 -> 128. Its forward alone is slower than oneDNN's (the fold), so the
    decoder uses it only when gradients flow. Wider inputs make the columns large, so the
    other layers stay convolutions.
    """
    n, c_in, h, w = x.shape
    # One 2-D matmul: torch.matmul on the (N, H * W, C_in) transposed view takes a batched
    # path 40x slower on this CPU.
    pixels = x.permute(0, 2, 3, 1).reshape(n * h * w, c_in)
    cols = (pixels @ weight.reshape(c_in, -1)).view(n, h * w, -1)
    return F.fold(
        cols.transpose(1, 2), output_size, tuple(weight.shape[2:]), stride=stride, padding=padding
    )


def film_leaky_relu(
    x: torch.Tensor, offset: torch.Tensor, scale: torch.Tensor, slope: float
) -> torch.Tensor:
    """``leaky_relu(offset + x * scale)`` with per-sample, per-channel ``offset``, ``scale``.

    x (N, C, H, W); offset, scale (N, C). For channels-last ``x`` (memory N, H, W, C) the
    broadcast over (N, C, 1, 1) makes PyTorch's CPU kernels loop over runs of only C
    elements, which made this the slowest part of decoding (three quarters of a `small`
    decode in bf16); viewing ``x`` as (N, H, W * C) with ``offset`` and ``scale`` tiled W
    times gives the same numbers from long contiguous runs (3-4x faster at 16 x 72 x 96).
    The result keeps ``x``'s memory format. The leaky ReLU runs in place on the fresh
    ``addcmul`` output (one pass over memory fewer; 9-13% of a batched decode); with
    gradients :class:`_FiLMLeakyReLU` does the same and computes the backward itself.
    """
    n, c, h, w = x.shape
    film = _FiLMLeakyReLU.apply if torch.is_grad_enabled() else _film_leaky_relu
    rows = _channels_last_rows(x)
    if rows is not None:
        y = film(rows, offset.repeat(1, w)[:, None], scale.repeat(1, w)[:, None], slope)
        return y.view(n, h, w, c).permute(0, 3, 1, 2)
    return film(x, offset[:, :, None, None], scale[:, :, None, None], slope)


def _channels_last_rows(x: torch.Tensor) -> torch.Tensor | None:
    """A channels-last (N, C, H, W) tensor as an (N, H, W * C) view of the same memory, or
    None when ``x`` is not channels-last (or is 1 x 1, where both layouts agree)."""
    n, c, h, w = x.shape
    if h * w > 1 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return x.permute(0, 2, 3, 1).reshape(n, h, w * c)
    return None


def _film_leaky_relu(
    x: torch.Tensor, offset: torch.Tensor, scale: torch.Tensor, slope: float
) -> torch.Tensor:
    return F.leaky_relu_(torch.addcmul(offset, x, scale), slope)


class _FiLMLeakyReLU(torch.autograd.Function):
    """``leaky_relu(offset + x * scale)`` (broadcasting ``offset`` and ``scale``) with a
    backward of five passes over ``x``'s size where autograd's takes six: ``addcmul``'s own
    derivative multiplies ``x`` by its scalar ``value`` (1) before using it."""

    @staticmethod
    def forward(ctx, x, offset, scale, slope):  # type: ignore[override]
        y = _film_leaky_relu(x, offset, scale, slope)
        ctx.save_for_backward(x, scale, y)
        ctx.slope = slope
        ctx.shapes = (offset.shape, scale.shape)
        return y

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        x, scale, y = ctx.saved_tensors
        offset_shape, scale_shape = ctx.shapes
        # y > 0 exactly where the pre-activation is > 0, for a positive slope.
        grad = torch.ops.aten.leaky_relu_backward(grad, y, ctx.slope, True)
        grad_x = grad * scale if ctx.needs_input_grad[0] else None
        grad_offset = grad.sum_to_size(offset_shape) if ctx.needs_input_grad[1] else None
        grad_scale = (grad * x).sum_to_size(scale_shape) if ctx.needs_input_grad[2] else None
        return grad_x, grad_offset, grad_scale, None


def add_channel_bias(x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x + bias[:, None, None]`` for x (N, C, H, W), bias (C,), in long runs of memory.

    The same view as :func:`film_leaky_relu` for channels-last ``x``: a broadcast over
    (1, C, 1, 1) there loops over runs of C elements (3 for an RGB frame).
    """
    n, c, h, w = x.shape
    rows = _channels_last_rows(x)
    if rows is not None:
        return (rows + bias.repeat(w)).view(n, h, w, c).permute(0, 3, 1, 2)
    return x + bias[:, None, None]


class DynamicsModel(nn.Module):
    """Pixel dynamics model: ``encode`` history -> ``next`` with actions -> ``decode`` frames."""

    def __init__(self, config: DynamicsConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or DynamicsConfig()
        self.encoder_resnet = ResNetTrunk(CHANNELS, config.encoder_channels, config.encoder_blocks)
        self.encoder_lstm = nn.LSTM(
            self.encoder_resnet.out_features + config.action_size,
            config.latent_size,
            batch_first=True,
        )
        self.next_state_lstm = nn.LSTM(config.action_size, config.latent_size, batch_first=True)
        if config.frame_skip not in FRAME_SKIPS:
            raise ValueError(
                f"frame_skip must be one of {list(FRAME_SKIPS)}, got {config.frame_skip!r}"
            )
        self.warp: FrameWarp | None = None
        if config.frame_skip == "warp":
            self.warp = FrameWarp(config.latent_size, config.warp_transforms)
            self.decoder = FiLMDecoder(config, extra_channels=config.warp_transforms + 1)
            self.warp.init_mask_bias(self.decoder.deconvs[-1].bias)
        else:
            self.decoder = FiLMDecoder(config)
        self.channels_last = False
        self.warp_only = False
        """Inference only, with the skip path: predict frames from the warps of the last
        observed frame alone (the decoded image's blend weight 0; see :meth:`set_warp_only`)."""
        self.encoder_unrolled: bool | None = None
        """How :meth:`encode_at` runs the encoder LSTM: True = unrolled in Python with one
        input matmul (best on CPU), False = nn.LSTM in segments (cuDNN), None = by device."""

    # -- helpers -----------------------------------------------------------------------------

    def set_warp_only(self, enabled: bool = True) -> DynamicsModel:
        """Predict frames from the skip path's warps alone (``enabled``) or as trained.

        Trained on the pixel MSE, the blend leans on the decoded image (a blur) more the
        further a prediction is from the last observed frame; that keeps its MSE low on the
        training data but erases the objects the warps still show
        (docs/results/learned-simulator-runs.md, "What a warp of the last observed frame can
        show"). Refused for a model without the path."""
        if enabled and self.warp is None:
            raise ValueError("warp_only needs a dynamics model with the frame skip path")
        self.warp_only = enabled
        return self

    def use_channels_last(self, enabled: bool = True) -> DynamicsModel:
        """Store conv weights and feed conv inputs channels-last (faster with oneDNN/cuDNN)."""
        fmt = torch.channels_last if enabled else torch.contiguous_format
        for m in self.modules():
            if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
                m.to(memory_format=fmt)
        self.channels_last = enabled
        return self

    def embed(self, observations: torch.Tensor) -> torch.Tensor:
        """Per-frame features of the encoder residual network.

        observations (..., 3, 72, 96) -> (..., F) with F = C * 9 * 12.
        """
        lead = observations.shape[:-3]
        x = observations.reshape(-1, *observations.shape[-3:])
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        x = self.encoder_resnet(x)
        return x.reshape(*lead, -1)

    def _encoder_inputs(
        self, observations: torch.Tensor, actions: torch.Tensor | None
    ) -> torch.Tensor:
        b, t = observations.shape[:2]
        feats = self.embed(observations)
        prev = feats.new_zeros(b, t, self.config.action_size)
        if actions is not None and t > 1:
            if actions.shape[:2] != (b, t - 1):
                raise ValueError(
                    f"encode needs actions (B, T-1, {self.config.action_size}) for observations "
                    f"(B, T, ...); got observations {tuple(observations.shape)} and actions "
                    f"{tuple(actions.shape)}"
                )
            prev = torch.cat([prev[:, :1], actions.to(prev.dtype)], dim=1)
        return torch.cat([feats, prev], dim=-1)

    # -- learned functions -------------------------------------------------------------------

    def encode(self, observations: torch.Tensor, actions: torch.Tensor | None = None) -> Latent:
        """Latent state after the last observation.

        observations (B, T, 3, 72, 96), actions (B, T-1, 2) (``actions[:, t]`` was taken
        between observations t and t+1; None means unknown, fed as zeros) -> Latent (B, D).
        """
        x = self._encoder_inputs(observations, actions)
        _, (h, c) = self.encoder_lstm(x)
        return Latent(h[0], c[0], observations[:, -1] if self.warp is not None else None)

    def encode_at(
        self, observations: torch.Tensor, actions: torch.Tensor | None, steps: torch.Tensor
    ) -> Latent:
        """Latent states after several prefixes of the same histories (one encoder pass).

        observations (B, T, 3, 72, 96), actions (B, T-1, 2), steps (B, N) integers in
        [1, T] = number of observed frames -> Latent with h, c of shape (B, N, D) (and frame
        (B, N, 3, 72, 96) with a frame skip path); entry [b, n] equals
        ``encode(observations[b:b+1, :steps[b, n]], ...)``.
        """
        b, n = steps.shape
        s_max = int(steps.max())
        x = self._encoder_inputs(
            observations[:, :s_max], None if actions is None else actions[:, : s_max - 1]
        )
        if self.encoder_unrolled if self.encoder_unrolled is not None else x.device.type == "cpu":
            h_all, c_all = self._encoder_unrolled(x)  # (T', B, D): the state after each frame
            where = steps - 1
        else:
            h_all, c_all, bounds = self._encoder_segments(x, steps)  # (U, B, D)
            where = torch.searchsorted(torch.tensor(bounds, device=steps.device), steps)
        rows = torch.arange(b, device=steps.device)[:, None].expand(b, n)
        frame = observations[rows, steps - 1] if self.warp is not None else None
        return Latent(h_all[where, rows], c_all[where, rows], frame)

    def _encoder_segments(
        self, x: torch.Tensor, steps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        # nn.LSTM returns the cell state only at the end, so run it in segments between the
        # distinct requested prefix lengths and keep the state at each boundary. Fast with
        # cuDNN; on CPU each call's backward re-reads the whole input weight matrix.
        bounds = torch.unique(steps).tolist()
        hs, cs, prev, state = [], [], 0, None
        for s in bounds:
            _, state = self.encoder_lstm(x[:, prev:s], state)
            hs.append(state[0][0])
            cs.append(state[1][0])
            prev = s
        return torch.stack(hs), torch.stack(cs), bounds

    def _encoder_unrolled(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # The same LSTM (its own weights) with the input projection done for all steps in one
        # matmul and the recurrence unrolled, which yields the cell state after every step.
        # On CPU this is ~10x cheaper than segmenting nn.LSTM (profiled: the segments' backward
        # was 28% of a small-preset training step).
        lstm = self.encoder_lstm
        gates_x = F.linear(x, lstm.weight_ih_l0, lstm.bias_ih_l0 + lstm.bias_hh_l0)
        b, t, _ = gates_x.shape
        h = gates_x.new_zeros(b, lstm.hidden_size)
        c = gates_x.new_zeros(b, lstm.hidden_size, dtype=torch.float32)
        hs, cs = [], []
        for i in range(t):
            gates = gates_x[:, i] + F.linear(h, lstm.weight_hh_l0)
            ig, fg, gg, og = gates.float().chunk(4, dim=-1)
            c = torch.sigmoid(fg) * c + torch.sigmoid(ig) * torch.tanh(gg)
            h = (torch.sigmoid(og) * torch.tanh(c)).to(gates_x.dtype)
            hs.append(h)
            cs.append(c)
        return torch.stack(hs), torch.stack(cs)

    def next(self, latent: Latent, action: torch.Tensor) -> Latent:
        """One step of the next-state model: Latent (B, D), action (B, 2) -> Latent (B, D)."""
        _, (h, c) = self.next_state_lstm(action[:, None].to(latent.h.dtype), latent._lstm_state())
        return Latent(h[0], c[0], latent.frame)

    def rollout(self, latent: Latent, actions: torch.Tensor) -> tuple[torch.Tensor, Latent]:
        """Several steps of the next-state model at once.

        latent (B, D), actions (B, K, 2) -> (features (B, K, D): ``h`` after each action, to
        pass to :meth:`decode` with ``frame=latent.frame``; final Latent (B, D)).
        """
        out, (h, c) = self.next_state_lstm(actions.to(latent.h.dtype), latent._lstm_state())
        return out, Latent(h[0], c[0], latent.frame)

    def decode(
        self, latent: Latent | torch.Tensor, frame: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Predicted frame of a latent state.

        Latent (B, D) -> (B, 3, 72, 96) in [0, 1]; a tensor of features ``h`` (..., D) (e.g.
        from :meth:`rollout`) -> (..., 3, 72, 96). A model with a frame skip path also needs
        the last observed frame: a Latent carries it; with features pass ``frame`` (L..., 3,
        72, 96) whose leading dimensions L are the first of the features' (one frame per
        rollout is shared by all its steps).
        """
        if isinstance(latent, Latent):
            h, frame = latent.h, latent.frame if frame is None else frame
        else:
            h = latent
        lead = h.shape[:-1]
        flat = h.reshape(-1, h.shape[-1])
        if self.warp is None:
            out = self.decoder(flat)
        else:
            if frame is None:
                raise ValueError(
                    "this dynamics model warps the last observed frame (frame_skip='warp'): "
                    "decode a Latent from encode/next, or pass frame= with the features"
                )
            extra = len(lead) - (frame.dim() - 3)
            if extra < 0 or tuple(frame.shape[:-3]) != tuple(lead[: frame.dim() - 3]):
                raise ValueError(
                    f"frame {tuple(frame.shape)} does not match features {tuple(h.shape)}: its "
                    f"leading dimensions must be the first of the features'"
                )
            frame = frame.reshape(*frame.shape[:-3], *([1] * extra), *frame.shape[-3:])
            frame = frame.expand(*lead, *frame.shape[-3:]).reshape(-1, *frame.shape[-3:])
            out = self.warp(flat, frame, self.decoder.logits(flat), decoded=not self.warp_only)
        return out.reshape(*lead, *out.shape[1:])

    def imagine(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor | None,
        future_actions: torch.Tensor,
    ) -> torch.Tensor:
        """Frames predicted after each future action (differentiable w.r.t. the actions).

        observations (B, T, 3, 72, 96), actions (B, T-1, 2), future_actions (B, K, 2) ->
        (B, K, 3, 72, 96); entry k is the frame after ``future_actions[:, k]``.
        """
        latent = self.encode(observations, actions)
        feats, _ = self.rollout(latent, future_actions)
        return self.decode(feats, latent.frame)

    # -- parameter bookkeeping -----------------------------------------------------------------

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component, with the names of ``request3d models params``."""

        def count(m: nn.Module) -> int:
            return sum(p.numel() for p in m.parameters())

        counts = {
            "encoder_resnet": count(self.encoder_resnet),
            "encoder_lstm": count(self.encoder_lstm),
            "next_state_lstm": count(self.next_state_lstm),
            "decoder": count(self.decoder),
        }
        if self.warp is not None:
            counts["frame_warp"] = count(self.warp)
        return counts


@dataclass(frozen=True)
class OvershootingConfig:
    """Latent overshooting with subsampling (appendix "Loss"); paper values are the defaults."""

    num_prediction_sequences: int = 6
    """Start points per trajectory from which the next-state model rolls forward."""
    predictions_length: int = 150
    """Steps rolled forward from each start point."""
    num_prediction_steps_sampled: int = 10
    """Of those, how many predicted latents are decoded and compared with the real frame."""
    rarity_weight: float = 0.0
    """Share of each pixel's squared error weighted by how rare its colour is in its target
    frame (:func:`rarity_weights`); 0 = the paper's plain sum of squared errors."""


def sample_overshooting(
    batch: int,
    steps: int,
    config: OvershootingConfig,
    generator: torch.Generator,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random start points and decoded offsets for a batch of ``steps``-step windows.

    Returns ``starts`` (B, N) = number of observed frames before predicting (in
    [1, steps - L + 1], so every decoded frame exists), distinct within a row, and ``offsets``
    (B, N, S) distinct in [0, L): the decoded prediction ``k`` after start ``s`` is compared with
    ``frames[s + k]``. Drawn without replacement (the pseudocode's ``random.choice`` draws
    with replacement; without it no decode is wasted on a duplicate, same expectation).
    """
    n, length, s = (
        config.num_prediction_sequences,
        config.predictions_length,
        config.num_prediction_steps_sampled,
    )
    num_starts = steps - length + 1
    if num_starts < n:
        raise ValueError(
            f"a {steps}-step window leaves {max(num_starts, 0)} start points for "
            f"predictions_length={length}, fewer than num_prediction_sequences={n}; use a "
            f"sequence_length of at least {length + n - 1} or shorten predictions_length"
        )
    if s > length:
        raise ValueError(
            f"num_prediction_steps_sampled={s} > predictions_length={length}; decoded steps "
            f"are a subset of the predicted ones"
        )
    starts = torch.rand(batch, num_starts, generator=generator).argsort(dim=1)[:, :n] + 1
    offsets = torch.rand(batch, n, length, generator=generator).argsort(dim=2)[:, :, :s]
    return starts.to(device), offsets.to(device)


RARITY_LEVELS = 8
"""Colour levels per channel of :func:`rarity_weights`' histogram (8^3 bins)."""
RARITY_MIN_SHARE = 1e-3
"""Shares below this count as this (caps one stray pixel's weight)."""


def rarity_weights(target: torch.Tensor, strength: float) -> torch.Tensor:
    """Per-pixel loss weights (M, 1, H, W) for target frames (M, 3, H, W) in [0, 1].

    A pixel's rarity is ``share ** -0.5`` where ``share`` is the fraction of its frame's pixels
    in the same colour bin (``RARITY_LEVELS`` per channel), normalised to a mean of 1 in each
    frame; the weight is ``1 - strength + strength * rarity``, so the mean weight stays 1.
    Objects are 0.8-5.5% of a frame (docs/architecture.md): plain squared error fits sky and
    floor first, and this weight moves the fit towards the small things a person must see.
    """
    with torch.no_grad():
        m = target.shape[0]
        q = (target.float().clamp(0, 1) * (RARITY_LEVELS - 1)).round().long()
        bins = ((q[:, 0] * RARITY_LEVELS + q[:, 1]) * RARITY_LEVELS + q[:, 2]).reshape(m, -1)
        counts = torch.zeros(m, RARITY_LEVELS**3, device=target.device)
        counts.scatter_add_(1, bins, torch.ones_like(bins, dtype=counts.dtype))
        share = counts.gather(1, bins) / bins.shape[1]
        rarity = share.clamp(min=RARITY_MIN_SHARE).rsqrt()
        rarity = rarity / rarity.mean(dim=1, keepdim=True)
        weights = (1.0 - strength) + strength * rarity
        return weights.view(m, 1, *target.shape[-2:])


def overshooting_loss(
    model: DynamicsModel,
    frames: torch.Tensor,
    actions: torch.Tensor,
    starts: torch.Tensor,
    offsets: torch.Tensor,
    predictions_length: int,
    rarity_weight: float = 0.0,
) -> torch.Tensor:
    """The appendix's loss: squared error summed over pixels, averaged over decoded frames.

    frames (B, T+1, 3, 72, 96), actions (B, T, 2), starts (B, N), offsets (B, N, S) from
    :func:`sample_overshooting` -> scalar. For each start s the encoder reads ``frames[:s]``
    (and ``actions[:s-1]``), the next-state model rolls ``predictions_length`` actions
    ``actions[s-1 : s-1+L]`` forward, and the S sampled predictions are decoded against
    ``frames[s + k]``. (The pseudocode sums; averaging over the B*N*S decoded frames keeps the
    value comparable across batch sizes and gives the paper's scale: a loss of ~15 is
    ~15 / 20736 per pixel.) With ``rarity_weight`` > 0 each pixel's error is weighted by
    :func:`rarity_weights` (mean weight 1).
    """
    b, n = starts.shape
    s = offsets.shape[-1]
    length = predictions_length
    dev = frames.device
    latents = model.encode_at(frames[:, :-1], actions, starts)  # h, c: (B, N, D)
    frame = None if latents.frame is None else latents.frame.reshape(b * n, *frames.shape[2:])
    start_latent = Latent(latents.h.reshape(b * n, -1), latents.c.reshape(b * n, -1), frame)
    rows = torch.arange(b, device=dev)[:, None, None]
    act_idx = (starts - 1)[:, :, None] + torch.arange(length, device=dev)  # (B, N, L)
    future = actions[rows, act_idx].reshape(b * n, length, -1)
    feats, _ = model.rollout(start_latent, future)  # (B*N, L, D)
    picked = feats.gather(1, offsets.reshape(b * n, s, 1).expand(-1, -1, feats.shape[-1]))
    predicted = model.decode(picked, frame).float()  # (B*N, S, 3, H, W)
    target_idx = (starts[:, :, None] + offsets).reshape(b, n * s)  # (B, N*S)
    target = frames[torch.arange(b, device=dev)[:, None], target_idx].reshape(predicted.shape)
    error = (predicted - target.float()).pow(2)
    if rarity_weight > 0:
        flat = target.reshape(-1, *target.shape[-3:])
        error = error * rarity_weights(flat, rarity_weight).view(
            *target.shape[:-3], 1, *target.shape[-2:]
        )
    return error.sum(dim=(-3, -2, -1)).mean()
