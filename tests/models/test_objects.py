"""The colour detector and the object metric, on hand-made frames."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from models import objects
from models.objects import DETECTED_CLASSES, REFERENCE_COLOURS, detect, object_metrics


def _colour(c) -> np.ndarray:
    return (np.array(c) * 255).round().astype(np.uint8)


def test_the_reference_colours_are_sims_prop_colours() -> None:
    from sim import props

    assert REFERENCE_COLOURS["apple"] == (props.APPLE_GREEN[:3],)
    assert REFERENCE_COLOURS["block"] == (props.BLOCK_RED[:3],)
    assert REFERENCE_COLOURS["timer"] == (props.TIMER_GREEN[:3], props.TIMER_BLACK[:3])
    assert REFERENCE_COLOURS["switch"] == (props.SWITCH_UP[:3], props.SWITCH_DOWN[:3])
    assert REFERENCE_COLOURS["gate"] == (props.GATE_GREY[:3],)


@pytest.mark.parametrize("cls", DETECTED_CLASSES)
def test_pure_reference_colours_are_detected_as_their_class(cls: str) -> None:
    for c in REFERENCE_COLOURS[cls]:
        frame = np.zeros((72, 96, 3), np.uint8)
        frame[:] = (130, 100, 140)  # a wall-like violet: no class
        frame[10:20, 30:40] = _colour(c)
        masks = detect(frame)
        assert masks[cls][10:20, 30:40].all(), (cls, c)
        assert masks[cls].sum() == 100
        for other in DETECTED_CLASSES:
            if other != cls:
                assert not masks[other].any(), (cls, other)


def test_sky_and_floor_like_colours_are_not_objects() -> None:
    frame = np.zeros((2, 72, 96, 3), np.uint8)
    frame[:, :36] = (136, 178, 229)  # the rendered sky
    frame[:, 36:] = (150, 147, 134)  # a floor
    assert not objects.detect_objects(frame).any()


def _square_frames(n: int, t: int, where: list[tuple[int, int]]) -> np.ndarray:
    """(n, t, 72, 96, 3) grey frames, with a 10x10 apple at column ``where[k]`` in frame k."""
    f = np.full((n, t, 72, 96, 3), (130, 100, 140), np.uint8)
    for k, (r, c) in enumerate(where):
        f[:, k, r : r + 10, c : c + 10] = _colour(REFERENCE_COLOURS["apple"][0])
    return f


def test_known_masks_give_known_iou_recall_and_precision() -> None:
    real = _square_frames(3, 2, [(10, 10), (10, 10)])
    pred = _square_frames(3, 2, [(10, 15), (40, 60)])  # half overlap; no overlap
    obs = np.full((3, 72, 96, 3), (130, 100, 140), np.uint8)
    m = object_metrics(obs, real, pred, horizons=(1, 2))
    assert m.ground_truth == "detector" and m.horizons == [1, 2]
    assert m.model[0].iou == pytest.approx(50 / 150)
    assert m.model[0].recall == pytest.approx(0.5) and m.model[0].precision == pytest.approx(0.5)
    assert m.model[1].iou == 0.0 and m.model[1].recall == 0.0
    # The copy baseline predicts no object: recall 0, precision undefined (None).
    assert m.copy[0].recall == 0.0 and m.copy[0].precision is None and m.copy[0].iou == 0.0
    assert m.model[0].new_pixel_recall == pytest.approx(0.5)  # nothing was seen before
    json.dumps(m.to_dict())
    table = m.to_table()
    assert "| 1 |" in table and "detector" in table


def test_an_empty_union_scores_none() -> None:
    grey = np.full((2, 3, 72, 96, 3), (130, 100, 140), np.uint8)
    m = object_metrics(grey[:, 0], grey, grey, horizons=(1, 3))
    assert m.model[0].iou is None and m.model[0].recall is None and m.model[0].mse == 0.0


def test_the_copy_baseline_is_exact_when_the_prediction_is_the_last_frame() -> None:
    rng = np.random.default_rng(0)
    real = rng.integers(0, 256, (4, 6, 72, 96, 3), dtype=np.uint8)
    real[:, :, 20:30, 20:30] = _colour(REFERENCE_COLOURS["block"][0])
    obs = real[:, 2].copy()
    obs[:, 40:50, 40:50] = _colour(REFERENCE_COLOURS["switch"][0])
    pred = np.repeat(obs[:, None], 6, axis=1)
    m = object_metrics(obs, real, pred, horizons=(1, 5, 6))
    assert m.to_dict()["model"] == m.to_dict()["copy"]
    expected = np.mean((obs.astype(np.float64) - real[:, 4]) ** 2) / 255**2
    assert m.copy[1].mse == pytest.approx(expected, rel=1e-5)


def test_entering_view_recall_counts_only_objects_absent_from_the_last_frame() -> None:
    n, t = 2, 1
    real = np.full((n, t, 72, 96, 3), (130, 100, 140), np.uint8)
    truth = np.zeros((n, t, 72, 96), bool)
    inst = np.full((n, t, 72, 96), -1, np.int32)
    obs_truth = np.zeros((n, 72, 96), bool)
    obs_inst = np.full((n, 72, 96), -1, np.int32)
    # Object 7 was visible (at another place) in the last frame; object 9 enters the view.
    obs_truth[:, 0:5, 0:5] = True
    obs_inst[:, 0:5, 0:5] = 7
    truth[:, 0, 10:20, 10:20] = True
    inst[:, 0, 10:20, 10:20] = 7
    truth[:, 0, 40:50, 40:50] = True
    inst[:, 0, 40:50, 40:50] = 9
    pred = real.copy()
    apple = _colour(REFERENCE_COLOURS["apple"][0])
    pred[:, 0, 10:20, 10:20] = apple  # the model draws the old object only
    m = object_metrics(
        real[:, 0],
        real,
        pred,
        real_masks=truth,
        observed_masks=obs_truth,
        real_instances=inst,
        observed_instances=obs_inst,
        horizons=(1,),
    )
    s = m.model[0]
    assert m.ground_truth == "segmentation" and m.entering_view == "instances"
    assert s.recall == pytest.approx(0.5)
    assert s.entering_pixels == n * 100 and s.entering_recall == 0.0
    assert s.new_pixels == n * 200 and s.new_pixel_recall == pytest.approx(0.5)
    pred[:, 0, 40:50, 40:50] = apple
    m2 = object_metrics(
        real[:, 0],
        real,
        pred,
        real_masks=truth,
        observed_masks=obs_truth,
        real_instances=inst,
        observed_instances=obs_inst,
        horizons=(1,),
    )
    assert m2.model[0].entering_recall == 1.0


def test_entering_view_pixels_split_into_seen_in_context_and_never_seen() -> None:
    # Objects 9 and 11 both enter the view; 9 was visible two frames before the last observed
    # one (a memory of the context could draw it), 11 never was.
    n = 3
    real = np.full((n, 1, 72, 96, 3), (130, 100, 140), np.uint8)
    truth = np.zeros((n, 1, 72, 96), bool)
    inst = np.full((n, 1, 72, 96), -1, np.int32)
    truth[:, 0, 0:10, 0:10] = True
    inst[:, 0, 0:10, 0:10] = 9
    truth[:, 0, 20:50, 20:50] = True
    inst[:, 0, 20:50, 20:50] = 11
    obs_truth = np.zeros((n, 72, 96), bool)
    obs_inst = np.full((n, 72, 96), -1, np.int32)
    context = np.full((n, 3, 72, 96), -1, np.int32)
    context[:, 0, 60:70, 80:90] = 9  # seen, then out of view by the last context frame
    pred = real.copy()
    pred[:, 0, 0:10, 0:10] = _colour(REFERENCE_COLOURS["apple"][0])  # draws the seen one
    kwargs = dict(
        real_masks=truth,
        observed_masks=obs_truth,
        real_instances=inst,
        observed_instances=obs_inst,
        horizons=(1,),
    )
    m = object_metrics(real[:, 0], real, pred, context_instances=context, **kwargs)
    s = m.model[0]
    assert s.entering_pixels == n * (100 + 900)
    assert s.entering_seen_share == pytest.approx(100 / 1000)
    assert s.entering_seen_recall == 1.0
    assert s.entering_recall == pytest.approx(0.1)
    assert m.copy[0].entering_seen_recall == 0.0  # the copy shows neither
    assert "seen in context" in m.to_table()
    plain = object_metrics(real[:, 0], real, pred, **kwargs).model[0]
    assert plain.entering_seen_share is None and plain.entering_recall == s.entering_recall
    with pytest.raises(ValueError, match="context_instances needs"):
        object_metrics(real[:, 0], real, pred, context_instances=context, horizons=(1,))


def test_class_id_masks_from_the_segmentation_are_accepted() -> None:
    from sim.segmentation import CLASS_ID

    classes = np.full((1, 1, 72, 96), CLASS_ID["floor"], np.uint8)
    classes[0, 0, :10, :10] = CLASS_ID["block"]
    real = np.full((1, 1, 72, 96, 3), (130, 100, 140), np.uint8)
    real[0, 0, :10, :10] = _colour(REFERENCE_COLOURS["block"][0])
    m = object_metrics(real[:, 0], real, real, real_masks=classes, observed_masks=classes[:, 0])
    assert m.model[0].iou == 1.0 and m.horizons == [1]


def test_the_metric_on_100_rollouts_of_50_steps_takes_seconds() -> None:
    rng = np.random.default_rng(0)
    real = rng.integers(0, 256, (100, 50, 72, 96, 3), dtype=np.uint8)
    pred = rng.integers(0, 256, (100, 50, 72, 96, 3), dtype=np.uint8)
    start = time.perf_counter()
    object_metrics(real[:, 0], real, pred)
    assert time.perf_counter() - start < 10


def test_bad_shapes_say_what_was_expected() -> None:
    f = np.zeros((2, 3, 72, 96, 3), np.uint8)
    with pytest.raises(ValueError, match="N, T, H, W, 3"):
        object_metrics(f[:, 0], f, f[:, :2])
    with pytest.raises(ValueError, match="uint8"):
        object_metrics(f[:, 0], f, f.astype(np.float32))
