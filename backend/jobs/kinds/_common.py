"""Helpers the job kinds share: the models' presets, inputs from the service, outputs to it.

Nothing here imports torch or ``models`` at module level: the API process loads every kind
to validate configs, and only a job's subprocess (or a preset lookup) needs the models.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, ClassVar, Literal

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext
from backend.jobs.errors import InvalidJobConfig
from backend.jobs.kinds import JobKind
from models.vocabulary import PRESET_NAMES

Device = Literal["auto", "cpu", "cuda"]
TRAINING_PRESETS: dict[str, dict[str, Any]] = {name: {} for name in PRESET_NAMES}
"""Job-level presets of the training kinds; the numbers come from ``models.presets``."""


def invalid(loc: str, message: str) -> InvalidJobConfig:
    """A config error at ``config.<loc>`` in the API's error detail format."""
    return InvalidJobConfig(
        f"invalid config: {loc}: {message}",
        errors=[{"loc": ["config", *loc.split(".")], "msg": message, "type": "value_error"}],
    )


def models_preset(name: str) -> Any:
    """``models.presets.get(name)`` (imports torch the first time)."""
    from models import presets

    return presets.get(name)


def deep_merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes`` applied; nested dicts merge key by key."""
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def with_changes(config: Any, changes: dict[str, Any], *, loc: str = "overrides") -> Any:
    """A models config dataclass with ``changes`` (nested dicts allowed) applied.

    Raises ``InvalidJobConfig`` naming the field when the models' config rejects them.
    """
    from models.configs import from_dict, to_dict

    try:
        return from_dict(type(config), deep_merge(to_dict(config), changes))
    except (TypeError, ValueError, KeyError) as exc:
        raise invalid(loc, str(exc)) from exc


def fill_from(values: dict[str, Any], source: Any, names: Iterable[str]) -> dict[str, Any]:
    """Fill the ``None`` entries of ``values`` named in ``names`` from dataclass ``source``."""
    out = dict(values)
    for name in names:
        if out.get(name) is None:
            out[name] = getattr(source, name)
    return out


def explicit(config: Any, names: Iterable[str]) -> dict[str, Any]:
    """The job config's values for ``names`` that are set (not None)."""
    return {n: getattr(config, n) for n in names if getattr(config, n) is not None}


class TrainingKind(JobKind):
    """A job kind that runs one of ``models``' training configs (``Preset.<preset_part>``).

    The job config names a preset and overrides its ``knobs`` (fields left None come from the
    preset), ``seed``, ``device``, ``num_threads`` and, through ``overrides``, any other field.
    """

    presets = TRAINING_PRESETS
    distributed = True
    preset_part: ClassVar[str]
    """The ``models.presets.Preset`` attribute with the training config (``reward_train``)."""
    knobs: ClassVar[tuple[str, ...]]
    """Fields of the job config that override the preset's field of the same name."""
    model_kind: ClassVar[str]
    """The registry kind of the trained model (``dynamics``)."""
    model_name: ClassVar[str]
    """The model's registry name when the config names none: ``"<model_name> (job <id>)"``."""
    result_keys: ClassVar[tuple[str, ...]] = ()
    """Entries of the run's result that ``job.result`` repeats after the model id and metrics."""

    def _base(self, config: Any) -> Any:
        return getattr(models_preset(config.preset), self.preset_part)

    def _train_config(self, config: Any) -> Any:
        """The ``models`` training config this job runs."""
        changes = {
            **explicit(config, self.knobs),
            "seed": config.seed,
            "device": config.device,
            "num_threads": config.num_threads,
            "progress": False,  # the job reports progress itself; tqdm would flood the log
        }
        return with_changes(self._base(config), {**changes, **config.overrides})

    def fill(self, config: Any) -> Any:
        base = self._base(config)
        with_changes(base, config.overrides)  # refuse unknown override fields at launch
        return self.Config.model_validate(fill_from(config.model_dump(), base, self.knobs))

    def check(self, config: Any) -> None:
        self._train_config(config)

    def _fit(
        self,
        trainer: Callable[..., Any],
        config: Any,
        ctx: JobContext,
        *,
        callback: Callable[[dict[str, Any]], None] | None = None,
        **data: Any,
    ) -> dict[str, Any]:
        """Run ``trainer`` (a ``models`` module's ``train``) on ``data`` (its sources) into
        ``out/model``, the checkpoint ``promote`` registers, resuming from an earlier attempt's;
        progress goes to ``callback`` (default: the job's). Returns the trainer's metrics."""
        report = callback or ctx.report
        return trainer(config, **data, out_dir=ctx.out_dir / "model", callback=report, resume=True)

    def sources(self, config: Any, result: dict[str, Any]) -> dict[str, Any]:
        """What the model was trained on: ``register_checkpoint``'s ``source_dataset_id`` and
        ``source_sketches``."""
        return {}

    def promote(
        self, session: Session, config: Any, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        metrics = result.get("metrics") or {}
        model = register_checkpoint(
            session,
            ctx,
            config,
            kind=self.model_kind,
            name=self.model_name,
            metrics=metrics,
            **self.sources(config, result),
        )
        return {
            "model_id": model.id,
            "metrics": metrics,
            **{key: result.get(key) for key in self.result_keys},
        }


class EvaluationKind(JobKind):
    """A job kind whose outputs are files in ``out/``, kept as artifacts, and one
    ``evaluations`` row whose ``metrics.artifacts`` names them."""

    evaluation_kind: ClassVar[str]
    """The row's ``kind`` (``agent``)."""
    files: ClassVar[tuple[tuple[str, str], ...]]
    """(artifact name, file in ``out/``) pairs."""
    required_files: ClassVar[bool] = False
    """Whether a file missing from ``out/`` fails the promotion (else it is left out)."""
    result_keys: ClassVar[tuple[str, ...]] = ()
    """Entries of the run's result that ``job.result`` repeats between the evaluation id and
    the artifacts."""

    def evaluation(
        self, config: Any, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        """The row's ``metrics`` (but the artifacts) and any other ``record_evaluation`` field
        (``model_id``, ``policy``, ``variant``; ``config`` is the job's unless given)."""
        raise NotImplementedError

    def promote(
        self, session: Session, config: Any, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        from backend.artifacts import ArtifactStore
        from backend.store.registry import record_evaluation

        store = ArtifactStore.from_settings(ctx.settings)
        artifacts = {
            name: store.put_file(ctx.out_dir / file)
            for name, file in self.files
            if self.required_files or (ctx.out_dir / file).exists()
        }
        fields = {"config": config.model_dump(mode="json"), **self.evaluation(config, result, ctx)}
        metrics = fields.pop("metrics")
        evaluation = record_evaluation(
            session,
            kind=self.evaluation_kind,
            metrics={**metrics, "artifacts": artifacts},
            job_id=ctx.job_id,
            created_by=ctx.created_by,
            **fields,
        )
        return {
            "evaluation_id": evaluation.id,
            **{key: result.get(key) for key in self.result_keys},
            "artifacts": artifacts,
        }


# -- reference checks at launch (API process) -----------------------------------------------


def check_dataset(session: Session, dataset_id: int | None, loc: str = "dataset_id") -> None:
    """The dataset exists."""
    from backend.tables import Dataset

    if dataset_id is None:
        raise invalid(loc, "required")
    if session.get(Dataset, dataset_id) is None:
        raise invalid(loc, f"no dataset {dataset_id}")


def check_model(session: Session, model_id: int | None, kinds: tuple[str, ...], loc: str) -> None:
    """The model exists and is of one of ``kinds``."""
    from backend.tables import TrainedModel

    if model_id is None:
        raise invalid(loc, "required")
    model = session.get(TrainedModel, model_id)
    if model is None:
        raise invalid(loc, f"no model {model_id}")
    if model.kind not in kinds:
        raise invalid(loc, f"model {model_id} is a {model.kind!r} model; need {' or '.join(kinds)}")


def check_rounds(session: Session, round_ids: list[int] | None, loc: str = "round_ids") -> None:
    """Every named query round exists."""
    from backend.tables import QueryRound

    for round_id in round_ids or ():
        if session.get(QueryRound, round_id) is None:
            raise invalid(loc, f"no query round {round_id}")


# -- inputs (job subprocess) ----------------------------------------------------------------


@dataclasses.dataclass
class Service:
    """The database and artifact store, as a job's subprocess reads them."""

    sessions: Any
    store: Any

    @classmethod
    def open(cls, ctx: JobContext) -> Service:
        from backend.artifacts import ArtifactStore

        return cls(ctx.sessionmaker(), ArtifactStore.from_settings(ctx.settings))


def _link(src: Path, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        return
    tmp = dest.with_name(f".{dest.name}.tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(src, tmp)  # artifacts are immutable, so a hard link is a safe copy
    except OSError:
        shutil.copyfile(src, tmp)
    tmp.replace(dest)


def export_dataset(service: Service, dataset_id: int, dest: Path) -> dict[str, int]:
    """Write a dataset's trajectories as ``dest/{train,test}/<demonstration id>.npz``.

    Files already there (from an earlier attempt) are kept. Returns the counts per split.
    """
    from backend.exports import trajectory_path
    from backend.tables import DatasetMember, Demonstration

    counts = {"train": 0, "test": 0}
    with service.sessions() as session:
        rows = session.execute(
            select(Demonstration, DatasetMember.split)
            .join(DatasetMember, DatasetMember.demonstration_id == Demonstration.id)
            .where(DatasetMember.dataset_id == dataset_id)
            .order_by(Demonstration.id)
        ).all()
        for demo, split in rows:
            _link(trajectory_path(service.store, demo), dest / split / f"{demo.id}.npz")
            counts[split] = counts.get(split, 0) + 1
    for split in ("train", "test"):
        (dest / split).mkdir(parents=True, exist_ok=True)
    return counts


def materialize_model(service: Service, model_id: int, dest: Path) -> Path:
    """Unpack a registered model's checkpoint folder into ``dest`` (once)."""
    from backend.tables import TrainedModel

    with service.sessions() as session:
        model = session.get(TrainedModel, model_id)
        if model is None:
            raise ValueError(f"no model {model_id}")
        digest = model.checkpoint_artifact
    marker = dest / ".complete"
    if not marker.exists():
        shutil.rmtree(dest, ignore_errors=True)
        service.store.materialize_dir(digest, dest)
        marker.write_text(digest)
    return dest


def model_source_dataset(service: Service, model_id: int) -> int | None:
    """The dataset a model was trained on."""
    from backend.tables import TrainedModel

    with service.sessions() as session:
        model = session.get(TrainedModel, model_id)
        return None if model is None else model.source_dataset_id


def sketch_rows(session: Session, round_ids: list[int] | None) -> list[tuple[Any, Any]]:
    """(sketch, clip) pairs of the named rounds (all sketches when None), oldest first."""
    from backend.tables import Clip, Sketch

    query = select(Sketch, Clip).join(Clip, Clip.id == Sketch.clip_id).order_by(Sketch.id)
    if round_ids:
        query = query.where(Clip.round_id.in_(round_ids))
    return [(s, c) for s, c in session.execute(query).all()]


# -- outputs (worker, inside the settling transaction) --------------------------------------

SKIPPED_IN_CHECKPOINTS = ("train_state", "tb", "events.out")


def store_checkpoint(store: Any, folder: Path, staging: Path) -> str:
    """Put a checkpoint folder into the artifact store without its resume state (optimiser,
    RNG) and TensorBoard logs; returns the manifest hash for ``register_model``."""
    shutil.rmtree(staging, ignore_errors=True)
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if any(part.startswith(SKIPPED_IN_CHECKPOINTS) for part in rel.parts):
            continue
        if path.is_file():
            _link(path, staging / rel)
    digest = store.put_dir(staging)
    shutil.rmtree(staging, ignore_errors=True)
    return digest


def register_checkpoint(
    session: Session,
    ctx: Any,
    config: Any,
    *,
    kind: str,
    name: str,
    metrics: dict[str, Any],
    source_dataset_id: int | None = None,
    source_sketches: dict[str, Any] | None = None,
) -> Any:
    """Promote a training job's ``out/model`` checkpoint: store it (without resume state) and
    register it in the model registry; returns the ``models`` row."""
    from backend.artifacts import ArtifactStore
    from backend.store.registry import register_model

    store = ArtifactStore.from_settings(ctx.settings)
    digest = store_checkpoint(store, ctx.out_dir / "model", ctx.job_dir / "staging")
    return register_model(
        session,
        kind=kind,
        checkpoint_artifact=digest,
        preset=config.preset,
        name=config.name or f"{name} (job {ctx.job_id})",
        config=config.model_dump(mode="json"),
        metrics=metrics,
        source_dataset_id=source_dataset_id,
        source_sketches=source_sketches,
        job_id=ctx.job_id,
        created_by=ctx.created_by,
    )
