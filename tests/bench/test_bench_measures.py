"""The benchmarks' own measures: late-tick counting and the machine wake-up probe.

A benchmark whose measure is wrong reports a wrong number however fast the code is, so the
counting rules of ``bench/teleop_load.py`` are pinned here on hand-made arrival times.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"
P = 1 / 60


def _load(name: str):
    sys.path.insert(0, str(BENCH))
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up there
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


@pytest.fixture(scope="module")
def teleop_load():
    return _load("teleop_load")


def _on_schedule(steps: range, delay: float = 0.004) -> dict[int, float]:
    return {s: 100.0 + s * P + delay for s in steps}


def test_frames_on_schedule_are_on_time_even_with_a_constant_delay(teleop_load) -> None:
    assert teleop_load.count_late(_on_schedule(range(300), delay=0.040)) == (0, 300, 0)


def test_a_stall_counts_the_frames_it_held_up(teleop_load) -> None:
    arrivals = _on_schedule(range(300))
    # The arena wakes 25 ms late for step 100: step 100 arrives 25 ms late and step 101,
    # stepped right after it, 8.3 ms late (within one period); the rest is back on schedule.
    arrivals[100] += 0.025
    arrivals[101] += 0.025 - P
    assert teleop_load.count_late(arrivals) == (1, 299, 0)


def test_frames_after_skipped_ticks_are_not_late(teleop_load) -> None:
    # A 60 ms stall at step 100: the arena steps 100 late, skips three ticks and resumes on
    # its grid, so every frame from 101 on sits three periods later than before.
    arrivals = {s: 100.0 + s * P + (3 * P if s > 100 else 0) for s in range(300)}
    arrivals[100] += 0.060
    late, on_time, missing = teleop_load.count_late(arrivals)
    # The skipped ticks are frames that never came (the caller counts them against
    # N x seconds x 60); the 199 frames after the skip are on time. The earlier measure
    # (anchored on the previous second's best arrival) counted 60 frames late here.
    assert (late, on_time, missing) == (0, 300, 0)


def test_frames_dropped_from_the_slot_are_missing(teleop_load) -> None:
    arrivals = _on_schedule(range(100))
    for step in (10, 11, 50):
        del arrivals[step]
    assert teleop_load.count_late(arrivals) == (0, 97, 3)
    assert teleop_load.count_late({}) == (0, 0, 0)


def test_the_wakeup_probe_measures_the_interval_it_ran() -> None:
    noise = _load("noise")
    with noise.WakeupProbe() as probe:
        time.sleep(1.0)
    result = probe.result
    assert result is not None
    # A 5 ms sleep repeated for about a second: some tens to 200 wake-ups, none early.
    assert 20 <= result.wakeups <= 200
    assert 0.9 <= result.seconds < 5
    assert 0 <= result.p50_ms <= result.p99_ms <= result.max_ms
    assert 0 <= result.late <= result.wakeups
    assert "wake-ups" in result.summary()


def _training_row(**overrides) -> dict:
    row = {
        "kind": "dynamics",
        "preset": "paper",
        "precision": "f32",
        "batch": 1,
        "window": 300,
        "step_s": 2.0,
        "frames_per_s": 150.0,
        "model_frames_per_s": 100.0,
        "gflop_per_step": 80.0,
        "gflop_s": 40.0,
        "peak_f32": 50.0,
        "peak_bf16": 200.0,
        "peak_rss_mb": 900.0,
        "allocator": "jemalloc",
    }
    return row | overrides


def test_training_utilisation_is_over_the_row_and_the_best_peaks() -> None:
    train_speed = _load("train_speed")
    table = train_speed.table([_training_row()], {"f32": 80.0, "bf16": 400.0})
    cells = [c.strip() for c in table.splitlines()[-1].strip("|").split("|")]
    # allocator, batch x window, then 40 GFLOP/s over 200 (row's bf16), 400 (best bf16), 80
    # (best f32)
    assert cells[3:5] == ["jemalloc", "1 x 300"]
    assert cells[10:14] == ["50 / 200", "20%", "10%", "50%"]


def test_training_table_without_native_bf16_says_so() -> None:
    train_speed = _load("train_speed")
    row = _training_row(peak_bf16=None, window=None, kind="reward", batch=64)
    table = train_speed.table([row], {"f32": 80.0, "bf16": None})
    cells = [c.strip() for c in table.splitlines()[-1].strip("|").split("|")]
    assert cells[3:5] == ["jemalloc", "64"]
    assert cells[10:14] == ["50 / n/a", "n/a", "n/a", "50%"]


@pytest.mark.parametrize("unrolled", [True, False])
def test_training_flops_count_each_lstm_once(unrolled: bool) -> None:
    # The counted FLOPs plus the analytic ones for what the counter cannot see come to the
    # same total whichever way the encoder LSTM runs (unrolled matmuls, which the counter
    # sees, or PyTorch's fused kernel, which it does not).
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from models import presets
    from models.dynamics import DynamicsModel, overshooting_loss, sample_overshooting

    train_speed = _load("train_speed")
    cfg = presets.get("tiny").dynamics_train
    torch.manual_seed(0)
    model = DynamicsModel(cfg.model)
    b, t = 2, cfg.sequence_length
    frames, actions = torch.rand(b, t + 1, 3, 72, 96), torch.rand(b, t, 2) * 2 - 1
    starts, offsets = sample_overshooting(b, t, cfg.loss, torch.Generator().manual_seed(0))

    def total(encoder_unrolled: bool) -> float:
        model.encoder_unrolled = encoder_unrolled
        counter = FlopCounterMode(display=False)
        with counter:
            loss = overshooting_loss(
                model, frames, actions, starts, offsets, cfg.loss.predictions_length
            )
            loss.backward()
        return counter.get_total_flops() + train_speed.uncounted_lstm_flops(model, cfg.loss, starts)

    other = total(not unrolled)
    assert total(unrolled) == pytest.approx(other, rel=1e-3)
    # and the encoder LSTM is a visible share of it (this test could fail)
    m = cfg.model
    encoder = train_speed._lstm_flops(
        m.latent_size, model.encoder_resnet.out_features + 2, b * int(starts.max())
    )
    assert encoder > 0.01 * other
