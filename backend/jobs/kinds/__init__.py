"""The job kinds: one module each, registered by name.

A kind is a :class:`JobKind` with

- ``Config``: a pydantic model (``extra="forbid"``) with a description on every field; it is
  the schema ``POST /api/v1/jobs`` validates against and ``GET /api/v1/jobs/kinds`` publishes;
- ``presets``: named partial configs (``tiny``, ``small``, ``paper``); a submitted config names
  one with ``preset`` and overrides any field; the job row stores the *resolved* config, so
  what ran is recorded exactly (CleanRL: save the resolved config next to the outputs);
- ``run(config, ctx)``: runs in the job's subprocess and returns a JSON-able result;
- ``promote(session, config, result, ctx)``: runs in the worker inside the transaction that
  settles the job as succeeded (fenced by the lease): registers models, publishes clips.
  Nothing a job produces is visible before that transaction commits.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext
from backend.jobs.errors import InvalidJobConfig, UnknownJobKind

BUILTIN_KIND_MODULES = (
    "backend.jobs.kinds.train_dynamics",
    "backend.jobs.kinds.evaluate_dynamics",
    "backend.jobs.kinds.synthesize_queries",
    "backend.jobs.kinds.train_reward",
    "backend.jobs.kinds.train_sparse_reward",
    "backend.jobs.kinds.evaluate_agent",
    "backend.jobs.kinds.pipeline_report",
)


class JobConfig(BaseModel):
    """Base of every kind's config: unknown fields are rejected."""

    model_config = ConfigDict(extra="forbid")

    preset: str = Field("small", description="Named starting point; other fields override it.")


class JobKind:
    """One kind of job (subclass it, fill in the class attributes, ``register`` an instance)."""

    name: ClassVar[str]
    title: ClassVar[str]
    Config: ClassVar[type[JobConfig]]
    presets: ClassVar[dict[str, dict[str, Any]]] = {"small": {}}
    default_preset: ClassVar[str] = "small"
    distributed: ClassVar[bool] = False
    """Whether a worker with several GPUs launches it under torchrun (one process per GPU)."""
    outputs: ClassVar[str] = "Nothing but the job's result."
    """Markdown: what a successful job leaves behind (``docs/jobs/<kind>.md``)."""

    def parts(self, config: dict[str, Any]) -> tuple[str, int] | None:
        """``(name, count)`` when the job's steps run as ``count`` equal parts one after
        another and its progress counts across them (train_reward: the ensemble's members);
        the pages then say "member 2 of 3, step 400 of 1000". ``config`` is the stored one."""
        return None

    def resolve(self, raw: dict[str, Any], *, complete: bool = True) -> JobConfig:
        """Validate a submitted config: the named preset, overridden by the given fields.

        Fields left ``None`` are filled from the preset (``fill``); with ``complete``, the
        cross-field checks run too (``check``: e.g. a dataset id is required to launch,
        though a preset shown in a launch form has none).
        """
        if not isinstance(raw, dict):
            raise InvalidJobConfig(
                f"config of a {self.name} job must be a JSON object",
                errors=[{"loc": ["config"], "msg": "must be an object", "type": "dict_type"}],
            )
        preset = raw.get("preset", self.default_preset)
        if preset not in self.presets:
            raise InvalidJobConfig(
                f"unknown preset {preset!r} for {self.name}; choose one of {sorted(self.presets)}",
                errors=[
                    {
                        "loc": ["config", "preset"],
                        "msg": f"unknown preset; choose one of {sorted(self.presets)}",
                        "type": "enum",
                    }
                ],
            )
        merged = {**self.presets[preset], **raw, "preset": preset}
        try:
            config = self.Config.model_validate(merged)
        except ValidationError as exc:
            errors = [
                {
                    "loc": ["config", *e.get("loc", ())],
                    "msg": e.get("msg", ""),
                    "type": e.get("type", ""),
                }
                for e in exc.errors()
            ]
            first = errors[0]
            where = ".".join(str(p) for p in first["loc"])
            raise InvalidJobConfig(
                f"invalid config for {self.name}: {where}: {first['msg']}", errors=errors
            ) from exc
        config = self.fill(config)
        if complete:
            self.check(config)
        return config

    def fill(self, config: JobConfig) -> JobConfig:
        """Fill the fields left ``None`` from the preset (e.g. from ``models.presets``)."""
        return config

    def check(self, config: JobConfig) -> None:
        """Cross-field checks beyond the schema; raise ``InvalidJobConfig`` to refuse."""

    def check_references(self, session: Session, config: JobConfig) -> None:
        """At launch: check that the datasets and models the config names exist (and are of
        the right kind); raise ``InvalidJobConfig`` to refuse."""

    def run(self, config: JobConfig, ctx: JobContext) -> dict[str, Any]:
        """Do the work in the job's subprocess; return a JSON-able result for ``promote``."""
        raise NotImplementedError(
            f"{type(self).__name__}.run(self, config, ctx: JobContext) -> dict[str, Any]"
        )

    def promote(
        self, session: Session, config: JobConfig, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        """Make the outputs visible (inside the settling transaction); returns ``job.result``."""
        return result

    def describe(self) -> dict[str, Any]:
        """Schema and resolved presets, for ``GET /api/v1/jobs/kinds``."""
        presets = {}
        for name in self.presets:
            presets[name] = self.resolve({"preset": name}, complete=False).model_dump(mode="json")
        return {
            "kind": self.name,
            "title": self.title,
            "distributed": self.distributed,
            "default_preset": self.default_preset,
            "schema": self.Config.model_json_schema(),
            "presets": presets,
        }


_REGISTRY: dict[str, JobKind] = {}
_loaded: set[str] = set()


def register(kind: JobKind) -> JobKind:
    """Add a kind to the registry (kind modules call this at import)."""
    _REGISTRY[kind.name] = kind
    return kind


def load_kinds(extra_modules: Iterable[str] = ()) -> dict[str, JobKind]:
    """Import the built-in kind modules and ``extra_modules``; returns the registry."""
    for module in (*BUILTIN_KIND_MODULES, *extra_modules):
        if module not in _loaded:
            importlib.import_module(module)
            _loaded.add(module)
    return _REGISTRY


def get_kind(name: str) -> JobKind:
    """The registered kind called ``name``; ``UnknownJobKind`` otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownJobKind(
            f"unknown job kind {name!r}; choose one of {sorted(_REGISTRY)}"
        ) from None
