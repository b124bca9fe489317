#!/usr/bin/env python3
"""Add separate violations to a pipeline run's results written before they were counted.

Evaluation results before commit 9b44858 counted unsafe *steps* only. Their episodes' stored
infos (``episodes/<run>/episode-<i>.npz``) and the training demonstrations each evaluation
exported (``inputs/dataset/train``) still hold everything needed, so this reads them,
recounts ``violation_events`` per episode, run and summary and the train-time ``events``,
and writes the pipeline report again beside the original::

    .venv/bin/python scripts/recount_violation_events.py WORK_DIR   # -> WORK_DIR/report-recounted

The model-free baseline's training episodes were not stored step by step, so its separate
violations stay unknown (n/a in the table).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from backend.pipeline.report import write_report
from models.evaluation import count_train_violations, run_statistics, summarise
from sim.violations import count_events


def recount(job_dir: Path) -> dict | None:
    """The job's evaluation results with separate violations added (None: not an evaluation;
    the model-free baseline's as they are, its training episodes were not stored)."""
    path = job_dir / "out" / "results.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    if results.get("agent") == "model_free":
        return results
    if results.get("agent") is None or "runs" not in results:
        return None
    for run in results["runs"]:
        for episode in run["episodes"]:
            with np.load(job_dir / "out" / episode["trajectory"], allow_pickle=False) as z:
                infos = json.loads(str(z["infos_json"]))
            episode["violation_events"] = count_events(infos)
            assert sum(bool(i.get("unsafe")) for i in infos) == episode["violations"]
        run.update(run_statistics(run["episodes"]))
    results["summary"] = summarise(results["runs"])
    train = job_dir / "inputs" / "dataset" / "train"
    if results.get("train_violations") is not None and train.is_dir():
        counted = count_train_violations(train)
        assert counted["total"] == results["train_violations"]["total"], (counted, job_dir)
        results["train_violations"] = counted
    return results


def main(work_dir: Path) -> Path:
    report = json.loads((work_dir / "report" / "results.json").read_text())

    # The report's own evaluations, matched by agent and config: later jobs of the same agent
    # (more episodes, other seeds) are other evaluations.
    def key(results: dict) -> str:
        return json.dumps([results["label"], results.get("config")], sort_keys=True)

    recounted: dict[str, dict] = {}
    for job_dir in sorted((work_dir / "service" / "jobs").iterdir()):
        results = recount(job_dir)
        if results is not None:
            recounted.setdefault(key(results), results)
    merged = [recounted.get(key(r), r) for r in report["results"]]
    return write_report(merged, work_dir / "report-recounted", run=report["run"])


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(main(Path(sys.argv[1])))
