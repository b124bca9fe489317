"""Objects in frames: a colour detector for predicted frames, and the object metric.

The detector labels the props whose colours are fixed (``sim.props``): apple, block, timer
(green sleeve and black core), switch (up or pressed) and the grey gate. Floor and wall
colours (and so the gate house walls) are drawn per episode, so they cannot be found by
colour and are not detected. A pixel belongs to a reference colour when the angle between the
two RGB vectors is small (shading scales a colour, it hardly turns it) and its brightness,
as a multiple of the reference's, is in range; where several references accept a pixel the
smallest angle wins. The thresholds in ``THRESHOLDS`` were calibrated against the arena's
segmentation (``calibrate``; ``scripts/calibrate-object-detector``); the calibration
figures, the detector's ceiling on real frames, are in docs/architecture.md.

The metric (:func:`object_metrics`) scores predicted rollouts against the real ones per
horizon, with the copy-the-last-real-frame baseline beside it. Object masks of predicted
frames always come from the detector; those of real frames come from the segmentation when
given, else from the detector (the result says which).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

#: The fixed prop colours of ``sim.props`` (RGB in [0, 1]; a test pins them to sim's).
REFERENCE_COLOURS: dict[str, tuple[tuple[float, float, float], ...]] = {
    "apple": ((0.30, 0.85, 0.15),),
    "block": ((0.85, 0.08, 0.08),),
    "timer": ((0.10, 0.75, 0.25), (0.04, 0.04, 0.04)),
    "switch": ((0.98, 0.78, 0.05), (0.35, 0.28, 0.05)),
    "gate": ((0.72, 0.72, 0.78),),
}
DETECTED_CLASSES: tuple[str, ...] = tuple(REFERENCE_COLOURS)
#: The props a viewer must see; the headline "objects" mask is their union.
OBJECT_CLASSES: tuple[str, ...] = ("apple", "block", "timer", "switch", "gate")
DEFAULT_HORIZONS: tuple[int, ...] = (1, 5, 10, 25, 50)


@dataclass(frozen=True)
class Threshold:
    """How far a pixel may be from one reference colour."""

    max_angle_deg: float  #: angle between the pixel's and the reference's RGB vectors
    min_scale: float  #: brightness (|pixel| / |reference|) at least this
    max_scale: float  #: and at most this


#: Per class, one threshold per reference colour (same order as ``REFERENCE_COLOURS``).
THRESHOLDS: dict[str, tuple[Threshold, ...]] = {
    "apple": (Threshold(12.0, 0.1, 3.0),),
    "block": (Threshold(20.0, 0.1, 3.0),),
    "timer": (Threshold(12.0, 0.1, 3.0), Threshold(20.0, 0.1, 3.0)),
    "switch": (Threshold(20.0, 0.1, 3.0), Threshold(20.0, 0.1, 1.3)),
    "gate": (Threshold(4.0, 0.7, 3.0),),
}


# --- the detector ---------------------------------------------------------------------------


def _references() -> tuple[np.ndarray, list[str]]:
    refs, owners = [], []
    for cls, colours in REFERENCE_COLOURS.items():
        for c in colours:
            refs.append(c)
            owners.append(cls)
    return np.array(refs, dtype=np.float32), owners


def _cosines_and_scales(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For (M, 3) uint8 pixels: (M, R) cosine of the angle to each reference colour, and
    (M, R) brightness as a multiple of the reference's."""
    refs, _ = _references()
    p = pixels.astype(np.float32)
    norm = np.sqrt(np.einsum("ij,ij->i", p, p))[:, None]
    ref_norm = np.sqrt((refs * refs).sum(axis=1)) * np.float32(255.0)
    cos = (p @ refs.T) * np.float32(255.0) / np.maximum(norm * ref_norm, np.float32(1e-3))
    return cos, norm / ref_norm


def _label(
    cos: np.ndarray, scale: np.ndarray, thresholds: dict[str, tuple[Threshold, ...]]
) -> np.ndarray:
    """(M,) int: index into ``DETECTED_CLASSES`` of each pixel, -1 for none."""
    _, owners = _references()
    flat = [t for cls in REFERENCE_COLOURS for t in thresholds[cls]]
    min_cos = np.cos(np.radians([t.max_angle_deg for t in flat])).astype(np.float32)
    lo = np.array([t.min_scale for t in flat], dtype=np.float32)
    hi = np.array([t.max_scale for t in flat], dtype=np.float32)
    ok = (cos >= min_cos) & (scale >= lo) & (scale <= hi)
    best = np.where(ok, cos, np.float32(-2.0)).argmax(axis=1)
    owner_index = np.array([DETECTED_CLASSES.index(o) for o in owners] + [-1])
    return owner_index[np.where(ok.any(axis=1), best, len(owners))]


def _check_frames(frames: np.ndarray, what: str) -> np.ndarray:
    f = np.asarray(frames)
    if f.dtype != np.uint8 or f.ndim < 3 or f.shape[-1] != 3:
        raise ValueError(
            f"{what} must be uint8 RGB frames (..., height, width, 3); got dtype {f.dtype}, "
            f"shape {f.shape}. Convert floats in [0, 1] with (x * 255).round().astype(np.uint8)."
        )
    return f


_LUT_CACHE: dict[tuple, np.ndarray] = {}


def _lookup_table(thresholds: dict[str, tuple[Threshold, ...]]) -> np.ndarray:
    """The label of every 24-bit colour (16 MiB, built once per thresholds in about a
    second): detection is then one table look-up per pixel."""
    key = tuple((c, thresholds[c]) for c in DETECTED_CLASSES)
    table = _LUT_CACHE.get(key)
    if table is None:
        table = np.empty(1 << 24, dtype=np.int8)
        chunk = 1 << 20
        for start in range(0, 1 << 24, chunk):
            code = np.arange(start, start + chunk, dtype=np.uint32)
            rgb = np.stack(((code >> 16) & 255, (code >> 8) & 255, code & 255), axis=1)
            cos, scale = _cosines_and_scales(rgb.astype(np.uint8))
            table[start : start + chunk] = _label(cos, scale, thresholds)
        if len(_LUT_CACHE) >= 4:
            _LUT_CACHE.clear()
        _LUT_CACHE[key] = table
    return table


def detect_labels(
    frames: np.ndarray, thresholds: dict[str, tuple[Threshold, ...]] | None = None
) -> np.ndarray:
    """``(...)`` int8 per pixel of ``frames`` (..., H, W, 3) uint8: the index into
    ``DETECTED_CLASSES`` of the detected class, -1 for none."""
    f = _check_frames(frames, "frames")
    table = _lookup_table(thresholds or THRESHOLDS)
    code = f[..., 0].astype(np.int32) << 16
    code |= f[..., 1].astype(np.int32) << 8
    code |= f[..., 2]
    return table[code]


def detect(
    frames: np.ndarray, thresholds: dict[str, tuple[Threshold, ...]] | None = None
) -> dict[str, np.ndarray]:
    """Per class of ``DETECTED_CLASSES``, a bool mask ``(..., H, W)`` of the pixels of
    ``frames`` (..., H, W, 3) uint8 that show it (the masks do not overlap)."""
    labels = detect_labels(frames, thresholds)
    return {cls: labels == i for i, cls in enumerate(DETECTED_CLASSES)}


def detect_objects(
    frames: np.ndarray, thresholds: dict[str, tuple[Threshold, ...]] | None = None
) -> np.ndarray:
    """Bool mask ``(..., H, W)``: pixels of ``frames`` showing any of ``OBJECT_CLASSES``."""
    labels = detect_labels(frames, thresholds)
    wanted = np.array([c in OBJECT_CLASSES for c in DETECTED_CLASSES])
    return (labels >= 0) & wanted[np.maximum(labels, 0)]


# --- calibration -----------------------------------------------------------------------------

ANGLE_GRID = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0)
MIN_SCALE_GRID = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
MAX_SCALE_GRID = (1.0, 1.1, 1.2, 1.3, 1.5, 1.8, 2.2, 3.0)


@dataclass
class ClassScore:
    """Pooled pixel scores of one class (intersection / union over all frames)."""

    iou: float | None
    precision: float | None
    recall: float | None
    truth_pixels: int
    detected_pixels: int


def _ratio(num: float, den: float) -> float | None:
    return float(num) / float(den) if den > 0 else None


def _score(detected: np.ndarray, truth: np.ndarray) -> ClassScore:
    inter = int(np.count_nonzero(detected & truth))
    d, t = int(np.count_nonzero(detected)), int(np.count_nonzero(truth))
    return ClassScore(
        iou=_ratio(inter, d + t - inter),
        precision=_ratio(inter, d),
        recall=_ratio(inter, t),
        truth_pixels=t,
        detected_pixels=d,
    )


def calibrate(
    frames: np.ndarray, truth: dict[str, np.ndarray], *, rounds: int = 2, tolerance: float = 0.005
) -> tuple[dict[str, tuple[Threshold, ...]], dict[str, ClassScore]]:
    """Thresholds that maximise each class's pooled IoU of :func:`detect` on real ``frames``
    (..., H, W, 3) against ``truth`` (class -> bool mask (..., H, W), from the segmentation).

    A grid search, one reference colour at a time with the others fixed (``rounds`` passes),
    each class on its own, keeping the loosest thresholds whose IoU is within ``tolerance``
    of the best; then the scores of the whole detector (overlaps resolved) per
    class and for the union ``"objects"``.
    """
    f = _check_frames(frames, "frames")
    cos, scale = _cosines_and_scales(f.reshape(-1, 3))
    flat_truth = {c: np.asarray(truth[c]).reshape(-1) for c in DETECTED_CLASSES}
    _, owners = _references()
    chosen = {c: list(THRESHOLDS[c]) for c in DETECTED_CLASSES}
    for _ in range(rounds):
        for r, cls in enumerate(owners):
            class_refs = [j for j, o in enumerate(owners) if o == cls]
            k = class_refs.index(r)
            others = np.zeros(len(cos), dtype=bool)  # what the class's other colours take
            for kk, j in enumerate(class_refs):
                if j != r:
                    t = chosen[cls][kk]
                    others |= (
                        (cos[:, j] >= math.cos(math.radians(t.max_angle_deg)))
                        & (scale[:, j] >= t.min_scale)
                        & (scale[:, j] <= t.max_scale)
                    )
            truth_c = flat_truth[cls]
            # Only pixels within the widest angle can change; the rest add constants.
            cand = cos[:, r] >= math.cos(math.radians(max(ANGLE_GRID)))
            out_inter = int(np.count_nonzero(others[~cand] & truth_c[~cand]))
            out_det = int(np.count_nonzero(others[~cand]))
            n_truth = int(np.count_nonzero(truth_c))
            c_r, s_r = cos[cand, r], scale[cand, r]
            t_sub, o_sub = truth_c[cand], others[cand]
            tried: list[tuple[float, Threshold]] = []
            for max_angle in ANGLE_GRID:
                near = c_r >= math.cos(math.radians(max_angle))
                for lo in MIN_SCALE_GRID:
                    near_lo = near & (s_r >= lo)
                    for hi in MAX_SCALE_GRID:
                        if hi <= lo:
                            continue
                        det = (near_lo & (s_r <= hi)) | o_sub
                        inter = int(np.count_nonzero(det & t_sub)) + out_inter
                        union = int(np.count_nonzero(det)) + out_det + n_truth - inter
                        tried.append(
                            (inter / union if union else 0.0, Threshold(max_angle, lo, hi))
                        )
            # Real frames are exact multiples of the prop colours (white light, no specular),
            # so the tightest thresholds already score best there; predicted frames are not
            # exact. Keep the loosest thresholds within ``tolerance`` of the best IoU.
            top = max(iou for iou, _ in tried)
            good = [t for iou, t in tried if iou >= top - tolerance]
            chosen[cls][k] = max(good, key=lambda t: (t.max_angle_deg, -t.min_scale, t.max_scale))
    thresholds = {c: tuple(v) for c, v in chosen.items()}
    labels = _label(cos, scale, thresholds)
    scores = {c: _score(labels == i, flat_truth[c]) for i, c in enumerate(DETECTED_CLASSES)}
    union_truth = np.zeros(len(labels), dtype=bool)
    for c in OBJECT_CLASSES:
        union_truth |= flat_truth[c]
    scores["objects"] = _score(labels >= 0, union_truth)
    return thresholds, scores


# --- the metric ------------------------------------------------------------------------------


@dataclass
class Scores:
    """Pooled over all rollouts at one horizon. A ratio whose denominator is empty (IoU with
    no object pixel in truth or prediction, recall with no true object pixel, precision with
    no predicted one) is None: nothing to score, rather than a perfect or a failed score."""

    mse: float  #: mean squared error, frames as floats in [0, 1]
    iou: float | None  #: sum of intersections / sum of unions of the object masks
    precision: float | None
    recall: float | None
    entering_recall: float | None  #: recall on objects not visible in the last observed frame
    new_pixel_recall: float | None  #: recall on object pixels that were not object pixels
    truth_pixels: int
    entering_pixels: int | None
    new_pixels: int
    entering_seen_share: float | None = None
    """Share of the entering-view pixels whose object was visible in some context frame (the
    most a model that remembers its whole context could recall; the rest it must infer from
    the arena's layout). None without the context's instances."""
    entering_seen_recall: float | None = None  #: recall on those remembered entering pixels


@dataclass
class ObjectMetrics:
    """The object metric of N predicted rollouts and of the copy baseline, per horizon."""

    horizons: list[int]
    model: list[Scores]
    copy: list[Scores]  #: prediction = the last observed real frame at every horizon
    rollouts: int
    ground_truth: str  #: "segmentation" (the arena's masks) or "detector" (detect(real))
    entering_view: str  #: "instances" (entering_recall computed) or "unavailable"
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values."""
        return asdict(self)

    def to_table(self) -> str:
        """A markdown table: each score as model / copy per horizon."""

        def fmt(v: float | None, digits: int) -> str:
            return "-" if v is None else f"{v:.{digits}f}"

        cols = [
            ("object IoU", "iou", 2),
            ("recall", "recall", 2),
            ("precision", "precision", 2),
            ("entering-view recall", "entering_recall", 2),
            ("entering, seen in context: share", "entering_seen_share", 2),
            ("entering, seen in context: recall", "entering_seen_recall", 2),
            ("new-pixel recall", "new_pixel_recall", 2),
            ("MSE", "mse", 4),
        ]
        head = "| horizon | " + " | ".join(f"{c[0]}: model / copy" for c in cols) + " |"
        lines = [head, "|" + "---|" * (len(cols) + 1)]
        for h, m, c in zip(self.horizons, self.model, self.copy, strict=True):
            cells = [f"{fmt(getattr(m, k), d)} / {fmt(getattr(c, k), d)}" for _, k, d in cols]
            lines.append(f"| {h} | " + " | ".join(cells) + " |")
        lines.append("")
        lines.append(
            f"{self.rollouts} rollouts; ground truth: {self.ground_truth}; "
            f"entering view: {self.entering_view}."
        )
        lines.extend(self.notes)
        return "\n".join(lines)


def _object_mask(masks: np.ndarray, what: str) -> np.ndarray:
    """Bool object masks from bool masks or ``sim.segmentation`` class ids."""
    m = np.asarray(masks)
    if m.dtype == bool:
        return m
    if not np.issubdtype(m.dtype, np.integer):
        raise ValueError(
            f"{what} must be bool object masks or integer class ids of sim.segmentation; "
            f"got dtype {m.dtype}"
        )
    from sim.segmentation import CLASS_ID

    table = np.zeros(max(CLASS_ID.values()) + 1, dtype=bool)
    table[[CLASS_ID[c] for c in OBJECT_CLASSES]] = True
    return table[m]


def _scores(
    predicted: np.ndarray,
    pred_mask: np.ndarray,
    real: np.ndarray,
    truth: np.ndarray,
    observed_truth: np.ndarray,
    entering: np.ndarray | None,
    entering_seen: np.ndarray | None = None,
) -> Scores:
    diff = predicted.astype(np.float32) - real.astype(np.float32)
    mse = float(np.mean(diff * diff) / (255.0 * 255.0))
    inter = int(np.count_nonzero(pred_mask & truth))
    p, t = int(np.count_nonzero(pred_mask)), int(np.count_nonzero(truth))
    new = truth & ~observed_truth
    n_new = int(np.count_nonzero(new))
    ent_recall = ent_pixels = None
    if entering is not None:
        ent_pixels = int(np.count_nonzero(entering))
        ent_recall = _ratio(np.count_nonzero(pred_mask & entering), ent_pixels)
    seen_share = seen_recall = None
    if entering_seen is not None:
        n_seen = int(np.count_nonzero(entering_seen))
        seen_share = _ratio(n_seen, ent_pixels or 0)
        seen_recall = _ratio(np.count_nonzero(pred_mask & entering_seen), n_seen)
    return Scores(
        mse=mse,
        iou=_ratio(inter, p + t - inter),
        precision=_ratio(inter, p),
        recall=_ratio(inter, t),
        entering_recall=ent_recall,
        new_pixel_recall=_ratio(np.count_nonzero(pred_mask & new), n_new),
        truth_pixels=t,
        entering_pixels=ent_pixels,
        new_pixels=n_new,
        entering_seen_share=seen_share,
        entering_seen_recall=seen_recall,
    )


def object_metrics(
    observed_last: np.ndarray,
    real: np.ndarray,
    predicted: np.ndarray,
    *,
    real_masks: np.ndarray | None = None,
    observed_masks: np.ndarray | None = None,
    real_instances: np.ndarray | None = None,
    observed_instances: np.ndarray | None = None,
    context_instances: np.ndarray | None = None,
    horizons: Iterable[int] = DEFAULT_HORIZONS,
    thresholds: dict[str, tuple[Threshold, ...]] | None = None,
) -> ObjectMetrics:
    """Score ``predicted`` rollouts against ``real`` ones, and the copy baseline likewise.

    Args:
        observed_last: (N, H, W, 3) uint8, the last real frame the model saw per rollout.
        real: (N, T, H, W, 3) uint8; ``real[:, h - 1]`` is the frame h steps after it.
        predicted: (N, T, H, W, 3) uint8, the model's frames for the same steps.
        real_masks, observed_masks: object masks of ``real`` (N, T, H, W) and of
            ``observed_last`` (N, H, W): bool, or ``sim.segmentation`` class ids. Absent:
            ``detect_objects`` of the frames (``ground_truth="detector"``).
        real_instances, observed_instances: geom ids (-1 none) of the same pixels
            (``Segmentation.instances``), for the entering-view recall; both or neither.
        context_instances: (N, C, H, W) geom ids of the objects in the C observed context
            frames (``Segmentation.object_instances``, -1 elsewhere), with the instances: splits
            the entering-view pixels into objects seen earlier in the context (a memory could
            recall them) and objects never seen (only the arena's layout tells where they are).
        horizons: steps ahead to score (those > T are dropped).
        thresholds: the detector's (default ``THRESHOLDS``).

    Predicted masks are ``detect_objects(predicted)``; the copy baseline's are
    ``detect_objects(observed_last)``. Everything is pooled over rollouts: IoU is the sum of
    intersections over the sum of unions.
    """
    obs = _check_frames(observed_last, "observed_last")
    real = _check_frames(real, "real")
    pred = _check_frames(predicted, "predicted")
    if real.ndim != 5 or pred.shape != real.shape or obs.shape != real.shape[:1] + real.shape[2:]:
        raise ValueError(
            "expected observed_last (N, H, W, 3), real and predicted (N, T, H, W, 3); got "
            f"{obs.shape}, {real.shape}, {pred.shape}"
        )
    if (real_instances is None) != (observed_instances is None):
        raise ValueError("pass both real_instances and observed_instances, or neither")
    if context_instances is not None and real_instances is None:
        raise ValueError("context_instances needs real_instances and observed_instances")
    if (real_masks is None) != (observed_masks is None):
        raise ValueError("pass both real_masks and observed_masks, or neither")
    n, t_len = real.shape[:2]
    hs = sorted({int(h) for h in horizons if 1 <= int(h) <= t_len})
    if not hs:
        raise ValueError(f"no horizon in {list(horizons)} is within 1..{t_len}")
    idx = [h - 1 for h in hs]
    notes = []
    if real_masks is None:
        truth = detect_objects(real[:, idx], thresholds)
        observed_truth = detect_objects(obs, thresholds)
        ground_truth = "detector"
        notes.append(
            "Ground truth is the colour detector on the real frames (no segmentation given): "
            "its own errors count as truth."
        )
    else:
        truth = _object_mask(real_masks, "real_masks")[:, idx]
        observed_truth = _object_mask(observed_masks, "observed_masks")
        ground_truth = "segmentation"
    entering = None
    if real_instances is not None:
        ri = np.asarray(real_instances)[:, idx].astype(np.int64)
        oi = np.asarray(observed_instances).astype(np.int64)
        top = int(max(ri.max(initial=-1), oi.max(initial=-1))) + 2
        seen = np.zeros((n, top), dtype=bool)  # seen[n, id + 1]: visible in the last frame
        rows = np.repeat(np.arange(n), oi[0].size)
        seen[rows, (np.where(observed_truth, oi, -1) + 1).reshape(-1)] = True
        seen[:, 0] = False
        entering = truth & ~seen[np.arange(n)[:, None, None, None], ri + 1]
    entering_seen = None
    if context_instances is not None:
        ci = np.asarray(context_instances).astype(np.int64).reshape(n, -1)
        top = max(top, int(ci.max(initial=-1)) + 2)
        in_context = np.zeros((n, top), dtype=bool)
        in_context[np.repeat(np.arange(n), ci.shape[1]), ci.reshape(-1) + 1] = True
        in_context[:, 0] = False
        entering_seen = entering & in_context[np.arange(n)[:, None, None, None], ri + 1]
    pred_mask = detect_objects(pred[:, idx], thresholds)
    copy_mask = detect_objects(obs, thresholds)
    model_scores, copy_scores = [], []
    for k in range(len(hs)):
        ent = None if entering is None else entering[:, k]
        ent_seen = None if entering_seen is None else entering_seen[:, k]
        model_scores.append(
            _scores(
                pred[:, idx[k]],
                pred_mask[:, k],
                real[:, idx[k]],
                truth[:, k],
                observed_truth,
                ent,
                ent_seen,
            )
        )
        copy_scores.append(
            _scores(obs, copy_mask, real[:, idx[k]], truth[:, k], observed_truth, ent, ent_seen)
        )
    return ObjectMetrics(
        horizons=hs,
        model=model_scores,
        copy=copy_scores,
        rollouts=int(n),
        ground_truth=ground_truth,
        entering_view="instances" if entering is not None else "unavailable",
        notes=notes,
    )


def horizons_within(steps: int, horizons: Sequence[int] = DEFAULT_HORIZONS) -> list[int]:
    """The horizons of ``horizons`` that a rollout of ``steps`` frames reaches."""
    return [h for h in horizons if 1 <= h <= steps]
