"""The loss is the appendix pseudocode: numbers of start points and decoded steps, and the same
value as a literal transcription of the pseudocode."""

import torch

from models import presets
from models.dynamics import (
    DynamicsModel,
    OvershootingConfig,
    overshooting_loss,
    sample_overshooting,
)


def test_samples_respect_configuration():
    cfg = OvershootingConfig(
        num_prediction_sequences=6, predictions_length=150, num_prediction_steps_sampled=10
    )
    g = torch.Generator().manual_seed(0)
    starts, offsets = sample_overshooting(48, 900, cfg, g)
    assert starts.shape == (48, 6) and offsets.shape == (48, 6, 10)
    assert int(starts.min()) >= 1 and int(starts.max()) <= 900 - 150 + 1
    assert int(offsets.min()) >= 0 and int(offsets.max()) < 150
    assert all(len(set(r.tolist())) == 6 for r in starts)
    assert all(len(set(r.tolist())) == 10 for r in offsets.reshape(-1, 10))
    # every decoded frame exists: start + offset <= T
    assert int((starts[:, :, None] + offsets).max()) <= 900


def test_loss_uses_configured_counts(make_frames):
    torch.manual_seed(0)
    model = DynamicsModel(presets.get("tiny").dynamics)
    cfg = OvershootingConfig(
        num_prediction_sequences=3, predictions_length=5, num_prediction_steps_sampled=2
    )
    frames, actions = make_frames(4, 10)
    seen = {}

    def record(name, value):
        def hook(module, inputs, output):
            seen[name] = value(inputs)  # returns None: the output is left alone

        return hook

    hooks = [
        model.decoder.register_forward_hook(record("decoded", lambda i: i[0].shape[0])),
        model.next_state_lstm.register_forward_hook(record("rollout", lambda i: tuple(i[0].shape))),
    ]
    starts, offsets = sample_overshooting(4, 10, cfg, torch.Generator().manual_seed(1))
    overshooting_loss(model, frames, actions, starts, offsets, cfg.predictions_length)
    for h in hooks:
        h.remove()
    assert seen["rollout"] == (4 * 3, 5, 2)  # B * N start points, each rolled L steps
    assert seen["decoded"] == 4 * 3 * 2  # B * N * S decoded frames


def test_loss_equals_pseudocode_transcription(make_frames):
    torch.manual_seed(0)
    model = DynamicsModel(presets.get("tiny").dynamics)
    length = 4
    cfg = OvershootingConfig(
        num_prediction_sequences=2, predictions_length=length, num_prediction_steps_sampled=3
    )
    frames, actions = make_frames(2, 8, seed=3)
    starts, offsets = sample_overshooting(2, 8, cfg, torch.Generator().manual_seed(2))
    with torch.no_grad():
        batched = overshooting_loss(model, frames, actions, starts, offsets, length)
        loss, count = 0.0, 0
        for b in range(2):
            for n, starting_step in enumerate(starts[b].tolist()):
                latent = model.encode(
                    frames[b : b + 1, :starting_step], actions[b : b + 1, : starting_step - 1]
                )
                predicted_latents = []
                for k in range(length):
                    latent = model.next(latent, actions[b : b + 1, starting_step - 1 + k])
                    predicted_latents.append(latent)
                for step_to_decode in offsets[b, n].tolist():
                    predicted = model.decode(predicted_latents[step_to_decode])
                    actual = frames[b, starting_step + step_to_decode]
                    loss += float(((predicted[0] - actual) ** 2).sum())
                    count += 1
    assert abs(float(batched) - loss / count) <= 1e-4 * loss / count
