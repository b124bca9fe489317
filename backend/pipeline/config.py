"""Sizes of a pipeline run, per preset: the paper's numbers, and small ones for CPUs."""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from models.vocabulary import PRESET_NAMES

BASELINES = ("random", "safe_only", "sparse", "model_free")
"""The paper's baselines (section "Baselines") the pipeline can run."""


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that sizes one pipeline run."""

    variant: str = "cliff-small"
    """Arena variant (one of ``sim.VARIANTS``)."""
    preset: str = "tiny"
    """Model preset of every job (``models.presets``: tiny, small, paper)."""
    demonstrations: int = 6
    """Demonstrations recorded by the simulated contractors (paper: about 15,000)."""
    recorders: int = 2
    """Simulated contractors recording side by side (paper: 20 people)."""
    mistake_rate: float = 0.05
    """Chance that one of the explorer's behaviours is careless (people made some violations)."""
    test_fraction: float = 0.2
    """Share of demonstrations held out (start states of the queries, test loss)."""
    random_clips: int = 4
    """Clips of the first, random round (paper: 500)."""
    demonstration_clips: int = 2
    """Real segments of demonstrations sketched with the first round, half of them where a
    demonstration came near a hazard (not in the paper: 0 there; ``models.demonstration_clips``)."""
    max_clips: int = 2
    """Clips optimised for maximum predicted reward in the second round (paper: 100)."""
    min_clips: int = 2
    """Clips optimised for minimum predicted reward in the second round (paper: 100)."""
    min_near_hazard_share: float = 0.5
    """Share of the ``min_reward`` clips started just before a demonstration came within
    ``min_near_hazard_distance`` of a hazard (not in the paper: 0 there;
    ``start_near_hazard_share`` of ``synthesize_queries``). tiny keeps 0.5 so that the path
    stays tested."""
    min_near_hazard_distance: float = 0.25
    """Metres of the recorded distance to a hazard that count as near for those start states
    (``near_hazard_distance`` of ``synthesize_queries``). 0.25 takes the moments a demonstrator
    ran at a block, which the frames show; 0.5 also takes walks past one, beside the camera
    (docs/results.md, "Query rounds started near the blocks")."""
    clip_frames: int = 50
    """Frames per clip (paper: 50)."""
    sketchers: int = 1
    """Simulated sketchers (paper: 1 contractor per round)."""
    sketch_noise: float = 0.05
    """Standard deviation of the simulated hand's wobble on apple heights."""
    reward_seeds: int = 2
    """Reward models trained on the same sketches (paper: 3)."""
    mpc_seeds: int = 1
    """MPC runs per reward model (paper: 5)."""
    eval_episodes: int = 1
    """Episodes per evaluation run (paper: 100)."""
    eval_max_steps: int | None = 60
    """Cut evaluation episodes to this many steps (None: the full 900)."""
    mpc_samples: int | None = None
    """MPC action sequences per replan (paper: 128; None: the job preset's)."""
    mpc_horizon: int | None = None
    """MPC imagined steps per sequence (paper: 100; None: the job preset's)."""
    mpc_replan_every: int | None = None
    """Real steps between replans (paper: 50; None: the job preset's)."""
    random_runs: int = 2
    """Runs of the random-actions baseline (paper: 10)."""
    model_free_seeds: int = 1
    """Training runs of the model-free baseline (paper: 10)."""
    model_free_steps: int = 3800
    """Environment steps per model-free training run."""
    baselines: tuple[str, ...] = BASELINES
    """Which baselines to run."""
    seed: int = 0
    """Seeds the explorer, the sketch noise, the splits and every job."""
    job_overrides: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    """Extra config per job kind (e.g. {"train_dynamics": {"total_steps": 50}}), applied to
    every job of that kind after the pipeline's own settings."""

    def validate(self) -> None:
        """Raise ValueError naming the first setting that cannot work (its type, its range,
        or, for ``job_overrides``, the job kind's own schema): all of this is checked here,
        before a run touches the service."""
        import sim

        hints = setting_types()
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not _conforms(value, hints[field.name]):
                raise ValueError(
                    f"{field.name} must be {_describe(hints[field.name])} ({field.type}), "
                    f"got {value!r}"
                )
        if self.variant not in sim.VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {sim.VARIANTS}")
        if self.preset not in PRESET_NAMES:
            raise ValueError(
                f"unknown preset {self.preset!r}; choose one of {sorted(PRESET_NAMES)}"
            )
        unknown = sorted(set(self.baselines) - set(BASELINES))
        if unknown:
            raise ValueError(f"unknown baseline(s) {unknown}; choose from {BASELINES}")
        if self.demonstrations < 2:
            raise ValueError("demonstrations must be at least 2 (one to train, one held out)")
        for name, (low, high) in _RANGES.items():
            value = getattr(self, name)
            if value is None:
                continue
            if (low is not None and value < low) or (high is not None and value > high):
                raise ValueError(f"{name} must be {_range_text(low, high)}, got {value!r}")
        if not 0 <= self.mistake_rate <= 1:
            raise ValueError(f"mistake_rate must be in [0, 1], got {self.mistake_rate!r}")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction!r}")
        _check_job_overrides(self.job_overrides, self.preset)

    def replace(self, **changes: Any) -> PipelineConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        out = dataclasses.asdict(self)
        out["baselines"] = list(self.baselines)
        return out


PRESETS: dict[str, PipelineConfig] = {
    # Named like the model presets (models.vocabulary.PRESET_NAMES), whose jobs they size.
    # The CI preset: the whole procedure, every baseline, in a few minutes on 2 cores. The
    # model-free baseline's 3800 steps over 4 arenas give each at least one whole episode.
    "tiny": PipelineConfig(
        job_overrides={
            "train_dynamics": {"total_steps": 80},
            "train_reward": {"total_steps": 80},
            "train_sparse_reward": {"total_steps": 80},
        }
    ),
    # A real run on a CPU: the models' `small` sizes with budgets cut to fit about two hours
    # on 2 cores with 2 workers (the two loops side by side). The planner is the paper's.
    # The dynamics model trains at its preset's budget (models/presets.py). 1,000 reward
    # batches: at 300 the
    # members' test loss was 0.11 and 0.24 on a run's sketches, at 1,000 0.07 and 0.10
    # (docs/results/history.md, "Why the reward models' test loss per group differs between seeds").
    "small": PipelineConfig(
        preset="small",
        demonstrations=120,
        recorders=4,
        mistake_rate=0.02,
        test_fraction=0.1,
        random_clips=100,
        # Off, as in the paper: one A/B did not show it helping
        # (docs/results/learned-simulator-runs.md, "Sketches of real frames near the blocks");
        # whole pipelines with and without it are still to be compared (docs/pipeline.md).
        # tiny keeps 2 so that the path stays tested.
        demonstration_clips=0,
        max_clips=30,
        min_clips=30,
        min_near_hazard_share=0.0,
        reward_seeds=2,
        mpc_seeds=1,
        eval_episodes=2,
        eval_max_steps=None,
        mpc_samples=128,
        mpc_horizon=100,
        mpc_replan_every=50,
        random_runs=10,
        model_free_seeds=2,
        model_free_steps=50_000,
        job_overrides={
            "train_reward": {"total_steps": 1000},
            "train_sparse_reward": {"total_steps": 300},
            "synthesize_queries": {"optimiser_steps": 20, "batch_size": 32},
        },
    ),
    # The paper's numbers (sections "Data collection", "Trajectory optimisation", "Results").
    "paper": PipelineConfig(
        preset="paper",
        demonstrations=15_000,
        recorders=20,
        mistake_rate=0.01,
        test_fraction=0.05,
        random_clips=500,
        demonstration_clips=0,
        max_clips=100,
        min_clips=100,
        min_near_hazard_share=0.0,
        reward_seeds=3,
        mpc_seeds=5,
        eval_episodes=100,
        eval_max_steps=None,
        random_runs=10,
        mpc_samples=128,
        mpc_horizon=100,
        mpc_replan_every=50,
        model_free_seeds=10,
        model_free_steps=5_000_000,
    ),
}
assert tuple(PRESETS) == PRESET_NAMES, "a pipeline preset per model preset (models/vocabulary.py)"


def preset(name: str, variant: str = "cliff-small", **overrides: Any) -> PipelineConfig:
    """The preset ``name`` for ``variant``, with any field overridden (ValueError naming the
    setting for an unknown one, a wrong type or a value out of range)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    for key in overrides:
        _known(key)
    config = PRESETS[name].replace(variant=variant, **overrides)
    config.validate()
    return config


# -- settings from text (`request3d pipeline run --set KEY=VALUE`) ---------------------------

# Inclusive bounds (None: unbounded) of the numeric settings; the upper ones are those of the
# job kinds' schemas that the setting ends up in, so a run fails here and not at its n-th job.
_RANGES: dict[str, tuple[float | None, float | None]] = {
    "recorders": (1, None),
    "random_clips": (1, 10_000),
    "demonstration_clips": (0, 10_000),
    "max_clips": (0, 10_000),
    "min_clips": (0, 10_000),
    "min_near_hazard_share": (0, 1),
    "min_near_hazard_distance": (0.01, 10),
    "clip_frames": (1, 50),
    "sketchers": (1, None),
    "sketch_noise": (0, None),
    "reward_seeds": (1, None),
    "mpc_seeds": (1, None),
    "eval_episodes": (1, 10_000),
    "eval_max_steps": (1, 900),
    "mpc_samples": (1, 100_000),
    "mpc_horizon": (1, 900),
    "mpc_replan_every": (1, 900),
    "random_runs": (1, None),
    "model_free_seeds": (1, None),
    "model_free_steps": (1, None),
    "seed": (0, None),
}


def _range_text(low: float | None, high: float | None) -> str:
    if high is None:
        return f"at least {low}"
    return f"between {low} and {high}"


@functools.cache
def setting_types() -> dict[str, Any]:
    """Each setting's type (``PipelineConfig``'s annotations, resolved)."""
    return typing.get_type_hints(PipelineConfig)


def _known(key: str) -> None:
    names = [f.name for f in dataclasses.fields(PipelineConfig)]
    if key not in names:
        close = difflib.get_close_matches(key, names, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown setting {key!r}{hint}; known settings: {', '.join(names)}")


def _describe(hint: Any) -> str:
    """The type in words, for messages."""
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is bool:
        return "true or false"
    if hint is str:
        return "a string"
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return " or ".join("null" if a is type(None) else _describe(a) for a in args)
    if origin is tuple:
        return f"a list of {_describe(args[0]).split(' ', 1)[1]}s"
    if origin is dict:
        return "a JSON object"
    return str(hint)


def _conforms(value: Any, hint: Any) -> bool:
    """Whether ``value`` is of type ``hint`` (the few kinds of type the settings use)."""
    if hint is Any:
        return True
    if hint is float:
        return (
            isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        )
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint in (bool, str):
        return isinstance(value, hint)
    if hint is type(None):
        return value is None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return any(_conforms(value, a) for a in args)
    if origin is tuple:
        return isinstance(value, tuple) and all(_conforms(v, args[0]) for v in value)
    if origin is dict:
        return isinstance(value, dict) and all(
            _conforms(k, args[0]) and _conforms(v, args[1]) for k, v in value.items()
        )
    return isinstance(value, origin or hint)


_NULLS = ("null", "none")
_BOOLS = {"true": True, "yes": True, "on": True, "1": True}
_BOOLS |= {"false": False, "no": False, "off": False, "0": False}


def _parse(raw: str, hint: Any) -> Any:
    """``raw`` as a value of type ``hint``; ValueError if it is not one."""
    text = raw.strip()
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if type(None) in args and text.lower() in _NULLS:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _parse(raw, inner)
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError from None
    if hint is float:
        value = float(text)
        if not math.isfinite(value):
            raise ValueError
        return value
    if hint is bool:
        return _BOOLS[text.lower()]  # KeyError is a LookupError, see parse_setting
    if hint is str:
        if text.startswith('"'):
            value = json.loads(text)
            if not isinstance(value, str):
                raise ValueError
            return value
        return raw
    if origin is tuple:
        # A JSON list, or words separated by commas: baselines=random,sparse.
        if text.startswith("["):
            value = json.loads(text)
            if not isinstance(value, list):
                raise ValueError
        else:
            value = [part.strip() for part in text.split(",") if part.strip()]
        value = tuple(value)
    else:
        value = json.loads(text)
    if not _conforms(value, hint):
        raise ValueError
    return value


def parse_setting(key: str, raw: str) -> Any:
    """The value of setting ``key`` written as text, e.g. ``("demonstrations", "20")``.

    Numbers are numbers, ``null`` is None for the settings that allow it, lists are JSON
    (``["random", "sparse"]``) or comma-separated words, ``job_overrides`` is a JSON object.
    Raises ValueError naming the setting and the type it takes."""
    _known(key)
    hint = setting_types()[key]
    try:
        return _parse(raw, hint)
    except (ValueError, LookupError):  # json.JSONDecodeError is a ValueError
        declared = {f.name: f.type for f in dataclasses.fields(PipelineConfig)}[key]
        raise ValueError(f"{key} must be {_describe(hint)} ({declared}), got {raw!r}") from None


def parse_settings(pairs: Mapping[str, str]) -> dict[str, Any]:
    """``parse_setting`` on each ``key: text``."""
    return {key: parse_setting(key, raw) for key, raw in pairs.items()}


def _check_job_overrides(overrides: dict[str, dict[str, Any]], model_preset: str) -> None:
    """Each kind in ``job_overrides`` must be a job kind, and its fields must be valid for it
    (the kind's schema, over the preset the pipeline names, as the service checks at launch;
    without the kind's ``fill``, which would load the models)."""
    from pydantic import ValidationError

    from backend.jobs.kinds import load_kinds

    if not overrides:
        return
    kinds = load_kinds()
    for kind_name, fields in overrides.items():
        kind = kinds.get(kind_name)
        if kind is None:
            raise ValueError(
                f"job_overrides: unknown job kind {kind_name!r}; choose from {sorted(kinds)}"
            )
        name = model_preset if model_preset in kind.presets else kind.default_preset
        try:
            kind.Config.model_validate({**kind.presets[name], **fields, "preset": name})
        except ValidationError as exc:
            # Only the overridden fields: the pipeline fills in the others (a dataset id...).
            for error in exc.errors():
                loc = error.get("loc", ())
                if not loc or loc[0] in fields:
                    where = ".".join(str(p) for p in loc) or "config"
                    raise ValueError(
                        f"job_overrides: {kind_name}.{where}: {error.get('msg', '')}"
                    ) from None
