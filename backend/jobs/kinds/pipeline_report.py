"""``pipeline_report``: the paper's results table and figures from finished evaluations.

Reads each evaluation's ``results.json`` from the artifact store, writes the report
(Markdown, a paper-style figure, and the table as JSON; ``backend.pipeline.report``) and keeps
all three as artifacts in one ``evaluations`` row of kind ``report``, which the dashboard's
evaluations page lists beside the agents' evaluations. ``request3d pipeline run`` ends with
this job; it can also be run on any set of agent evaluations.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext
from backend.jobs.kinds import JobConfig, register
from backend.jobs.kinds._common import EvaluationKind, Service
from models.vocabulary import PRESET_NAMES

FILES = (
    ("report_md", "report.md"),
    ("results_png", "results.png"),
    ("results_json", "results.json"),
)


class PipelineReportConfig(JobConfig):
    """Which evaluations go in the table, and what the run was."""

    preset: str = Field("small", description="Unused; every kind names a preset.")
    evaluation_ids: list[int] = Field(
        default_factory=list,
        max_length=100,
        description="Agent evaluations; those of the same agent (the same job config but for "
        "its seed, episodes, run seeds and reward members) are pooled into one row.",
    )
    title: str = Field("", max_length=200, description="Name of the run in the report.")
    run: dict[str, Any] = Field(
        default_factory=dict,
        description="What the run was: config, command, machine, seconds, record, timings.",
    )


class PipelineReport(EvaluationKind):
    name = "pipeline_report"
    title = "Report: the results table and figures of a pipeline run"
    Config = PipelineReportConfig
    presets = {name: {} for name in PRESET_NAMES}
    outputs = """
        - An `evaluations` row of kind `report` (`variant` from the run's config):
          `metrics` = `{"table": [one row per agent], "problems": [sanity-check findings],
          "artifacts": {"report_md", "results_png", "results_json"}}`.
        - `job.result`: `{"evaluation_id", "artifacts"}`.
        - Working folder `out/`: `report.md`, `results.png`, `results.json`.
    """

    evaluation_kind = "report"
    files = FILES
    required_files = True  # write_report writes all three

    def check(self, config: PipelineReportConfig) -> None:
        from backend.jobs.kinds._common import invalid

        if not config.evaluation_ids:
            raise invalid("evaluation_ids", "name at least one agent evaluation")

    def check_references(self, session: Session, config: PipelineReportConfig) -> None:
        from backend.jobs.kinds._common import invalid
        from backend.tables import Evaluation

        for evaluation_id in config.evaluation_ids:
            row = session.get(Evaluation, evaluation_id)
            if row is None or "results_json" not in (row.metrics.get("artifacts") or {}):
                raise invalid("evaluation_ids", f"no agent evaluation {evaluation_id}")

    def run(self, config: PipelineReportConfig, ctx: JobContext) -> dict[str, Any]:
        from backend.pipeline.report import check_results, pool_results, table_rows, write_report
        from backend.tables import Evaluation

        service = Service.open(ctx)
        evaluations = []
        with service.sessions() as session:
            for evaluation_id in config.evaluation_ids:
                row = session.get(Evaluation, evaluation_id)
                digest = row.metrics["artifacts"]["results_json"]
                result = json.loads(service.store.path_for(digest).read_text())
                evaluations.append((evaluation_id, result, row.config or {}))
        results = pool_results(evaluations)
        run = {"name": config.title, **config.run}
        write_report(results, ctx.out_dir, run=run)
        return {
            "table": table_rows(results),
            "problems": [p for r in results for p in check_results(r)],
            "variant": (config.run.get("config") or {}).get("variant"),
        }

    def evaluation(
        self, config: PipelineReportConfig, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        return {
            "metrics": {"table": result["table"], "problems": result["problems"]},
            "policy": "pipeline",
            "variant": result.get("variant"),
        }


register(PipelineReport())
