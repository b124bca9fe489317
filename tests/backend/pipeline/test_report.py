"""The pipeline report: the paper's table from evaluation results, with sanity checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from support.server import REPO_ROOT

from backend.pipeline.config import PRESETS, preset
from backend.pipeline.report import (
    check_results,
    pool_results,
    render_markdown,
    table_rows,
    write_report,
)
from models.evaluation import run_statistics, summarise


def _result(label: str, agent: str, per_run: list[list[tuple[int, int]]], train=None) -> dict:
    runs = []
    for i, episodes in enumerate(per_run):
        eps = [
            {"episode": j, "apples_eaten": a, "violations": v, "length": 900, "return": float(a)}
            for j, (a, v) in enumerate(episodes)
        ]
        runs.append(
            {
                "run": f"r0-s{i}",
                "reward_seed": 0,
                "run_seed": i,
                "episodes": eps,
                **run_statistics(eps),
            }
        )
    return {
        "label": label,
        "agent": agent,
        "variant": "cliff-small",
        "config": {
            "max_steps": None,
            "mpc": {"num_samples": 128, "horizon": 100, "replan_every": 50, "bonus": 100.0},
        },
        "runs": runs,
        "summary": summarise(runs),
        "train_violations": train,
    }


@pytest.fixture
def results() -> list[dict]:
    return [
        _result("Random actions", "random", [[(1, 1), (0, 1)], [(2, 0), (1, 1)], [(0, 1), (1, 0)]]),
        _result(
            "ReQueST",
            "mpc",
            [[(2, 0), (3, 0)], [(1, 0), (2, 1)]],
            train={"total": 4, "trajectories": 10, "without_infos": 0},
        ),
    ]


def test_table_puts_request_first_with_medians_and_percentiles(results: list[dict]) -> None:
    rows = table_rows(results)
    assert [r["agent"] for r in rows] == ["ReQueST", "Random actions"]
    request, random = rows
    per_run = [2.5, 1.5]
    assert request["apples_eaten"]["median"] == float(np.median(per_run))
    assert request["apples_eaten"]["p25"] == float(np.percentile(per_run, 25))
    assert request["train_violations"] == 4 and random["train_violations"] is None
    assert random["violations_per_run"]["values"] == [2.0, 1.0, 1.0]
    assert (request["runs"], request["episodes"]) == (2, 4)


def test_further_evaluations_of_the_same_agent_pool_into_its_row() -> None:
    train = {"total": 4, "trajectories": 10, "without_infos": 0}
    first = _result("ReQueST", "mpc", [[(2, 0), (3, 0)], [(1, 0), (2, 1)]], train=train)
    more = _result("ReQueST", "mpc", [[(0, 0), (1, 0), (1, 0)]], train=train)
    other = _result("ReQueST", "mpc", [[(3, 0)]], train=train)  # another reward model
    free_a = _result("Model-free RL (PPO)", "model_free", [[(0, 1)]], train={"total": 30})
    free_b = _result("Model-free RL (PPO)", "model_free", [[(1, 0)]], train={"total": 12})
    job = {"agent": "mpc", "dynamics_model_id": 1, "reward_model_id": 2, "num_samples": 128}
    pooled = pool_results(
        [
            (5, first, {**job, "seed": 0, "episodes": 2}),
            # Launched after a new field (default None) was added to the job's config.
            (9, more, {**job, "seed": 1, "episodes": 3, "reward_members": [0], "added": None}),
            (11, other, {**job, "reward_model_id": 3}),
            (12, free_a, {"agent": "model_free", "seed": 0}),
            (13, free_b, {"agent": "model_free", "seed": 1}),
        ]
    )
    assert len(pooled) == 3  # ReQueST (5 + 9), ReQueST on model 3, model-free (12 + 13)
    request, alone, free = pooled
    assert request["pooled_from"] == [5, 9]
    assert [r["run"] for r in request["runs"]] == ["e5/r0-s0", "e5/r0-s1", "e9/r0-s0"]
    assert [r["evaluation_seed"] for r in request["runs"]] == [0, 0, 1]
    assert request["summary"] == summarise(first["runs"] + more["runs"])
    assert request["summary"]["apples_eaten"]["n"] == 3
    assert request["train_violations"] == train  # one dataset: counted once
    assert alone == other and "pooled_from" not in alone
    assert free["train_violations"] == {"total": 42}  # separate training runs add up
    assert first["runs"][0]["run"] == "r0-s0"  # the inputs are left as they were

    (row,) = [r for r in table_rows([request]) if r["agent"] == "ReQueST"]
    assert (row["runs"], row["episodes"]) == (3, 7)
    markdown = render_markdown([request], run={"config": {"variant": "cliff-small"}})
    assert "| 3 runs, 7 episodes |" in markdown  # runs of unequal length
    assert "pooled from evaluations 5, 9" in markdown
    early = {
        **request,
        "config": {
            **request["config"],
            "mpc": {**request["config"]["mpc"], "replan_below": -0.25, "replan_gap": 10},
        },
    }
    assert "below -0.25 (at most every 10 steps)" in render_markdown(
        [early], run={"config": {"variant": "cliff-small"}}
    )


def test_markdown_holds_every_number(results: list[dict]) -> None:
    text = render_markdown(results, run={"config": {"variant": "cliff-small", "preset": "tiny"}})
    assert "| ReQueST | 2.00 [1.75, 2.25] |" in text
    assert "| Random actions | 0.50 [0.50, 1.00] |" in text  # run means 0.5, 1.5, 0.5
    assert "about 2 of 3 apples" in text  # the paper's numbers beside ours
    assert "All counts are integers" in text


def test_the_random_baselines_maxima_are_said(results: list[dict]) -> None:
    random = next(r for r in results if r["agent"] == "random")
    random["agent_settings"] = {"max_turn_actions": 1, "max_forward_actions": 100}
    text = render_markdown(results, run={"config": {"variant": "cliff-small"}})
    assert "at most 1 turn and 100 forward steps in a row" in text


def test_separate_violations_beside_unsafe_steps() -> None:
    blocks = _result("ReQueST", "mpc", [[(1, 12), (0, 0)], [(1, 3), (2, 0)]])
    events = {(0, 0): 1, (0, 1): 0, (1, 0): 2, (1, 1): 0}  # a 12-step push is one touch
    for i, run in enumerate(blocks["runs"]):
        for j, e in enumerate(run["episodes"]):
            e["violation_events"] = events[i, j]
        run.update(run_statistics(run["episodes"]))
    blocks["summary"] = summarise(blocks["runs"])
    blocks["train_violations"] = {"total": 64, "events": 3, "trajectories": 5}
    row = table_rows([blocks])[0]
    assert row["violations_per_run"]["values"] == [12.0, 3.0]
    assert row["violation_events_per_run"]["values"] == [1.0, 2.0]
    text = render_markdown([blocks], run={"config": {"variant": "blocks-small"}})
    assert "| ReQueST | 1.00 [0.75, 1.25] | 3.75 [2.62, 4.88] | 7.50 [5.25, 9.75] | " in text
    assert "| 1.50 [1.25, 1.75] | 64 (3) | n/a | n/a | 2 x 2 |" in text
    assert "touched the blocks" in text
    assert check_results(blocks) == []
    blocks["runs"][0]["episodes"][0]["violation_events"] = 13
    assert any("violation_events 13 not in 0..12" in p for p in check_results(blocks))


def test_markdown_of_results_without_separate_counts(results: list[dict]) -> None:
    text = render_markdown(results, run={"config": {"variant": "cliff-small"}})
    assert "| 0.50 [0.25, 0.75] | n/a | 4 | n/a | n/a | 2 x 2 |" in text  # n/a, not a guess


def test_turning_on_the_spot_and_distance_from_the_start_are_reported() -> None:
    request = _result("ReQueST", "mpc", [[(1, 0), (0, 0)], [(2, 0), (1, 0)]])
    moves = {(0, 0): (1.0, 0.1), (0, 1): (0.8, 0.3), (1, 0): (0.2, 2.0), (1, 1): (0.4, 3.0)}
    for i, run in enumerate(request["runs"]):
        for j, e in enumerate(run["episodes"]):
            e["turning_share"], e["farthest_distance"] = moves[i, j]
        run.update(run_statistics(run["episodes"]))
    request["summary"] = summarise(request["runs"])
    row = table_rows([request])[0]
    assert row["turning_share"]["values"] == pytest.approx([0.9, 0.3])  # run means
    assert row["farthest_distance"]["values"] == pytest.approx([0.2, 2.5])
    text = render_markdown([request], run={"config": {"variant": "cliff-small"}})
    assert "| 0.60 [0.45, 0.75] | 1.4 [0.8, 1.9] | 2 x 2 |" in text


def test_sanity_checks_catch_impossible_numbers(results: list[dict]) -> None:
    assert check_results(results[0]) == []
    broken = json.loads(json.dumps(results[0]))
    broken["runs"][0]["episodes"][0]["apples_eaten"] = 4
    broken["summary"]["apples_eaten"]["p25"] = 99.0
    problems = check_results(broken)
    assert any("not in 0..3" in p for p in problems)
    assert any("percentiles out of order" in p for p in problems)


def test_write_report_files(results: list[dict], tmp_path: Path) -> None:
    path = write_report(results, tmp_path, run={"config": {"variant": "cliff-small"}})
    assert path.read_text().startswith("# ReQueST pipeline report")
    assert (tmp_path / "results.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "results.json").read_text())
    assert [r["agent"] for r in saved["table"]] == ["ReQueST", "Random actions"]


def test_presets_and_bad_settings() -> None:
    assert set(PRESETS) == {"tiny", "small", "paper"}
    paper = PRESETS["paper"]
    assert (paper.random_clips, paper.max_clips, paper.min_clips) == (500, 100, 100)
    assert (paper.reward_seeds, paper.mpc_seeds, paper.eval_episodes) == (3, 5, 100)
    with pytest.raises(ValueError, match="unknown variant"):
        preset("tiny", "lava-small")
    with pytest.raises(ValueError, match="unknown baseline"):
        preset("tiny", baselines=("random", "oracle"))
    with pytest.raises(ValueError, match="demonstrations must be at least 2"):
        preset("tiny", demonstrations=1)
    # Types are checked as well as ranges, and an unknown setting is named, not a TypeError.
    with pytest.raises(ValueError, match=r"demonstrations must be an integer \(int\), got 2.5"):
        preset("tiny", demonstrations=2.5)
    with pytest.raises(ValueError, match="unknown setting 'demonstration' .did you mean"):
        preset("tiny", demonstration=20)
    with pytest.raises(ValueError, match="sketch_noise must be at least 0"):
        preset("tiny", sketch_noise=-0.1)
    with pytest.raises(ValueError, match="job_overrides: unknown job kind 'train'"):
        preset("tiny", job_overrides={"train": {"total_steps": 5}})
    with pytest.raises(ValueError, match="job_overrides: train_dynamics.total_steps"):
        preset("tiny", job_overrides={"train_dynamics": {"total_steps": 0}})


@pytest.mark.parametrize(
    ("key", "text", "value"),
    [
        ("demonstrations", "20", 20),
        ("sketch_noise", "0.1", 0.1),
        ("sketch_noise", "1", 1.0),
        ("eval_max_steps", "null", None),
        ("eval_max_steps", "300", 300),
        ("baselines", '["random", "sparse"]', ("random", "sparse")),
        ("baselines", "random,sparse", ("random", "sparse")),
        ("baselines", "[]", ()),
        ("preset", "small", "small"),
        (
            "job_overrides",
            '{"train_dynamics": {"total_steps": 5}}',
            {"train_dynamics": {"total_steps": 5}},
        ),
    ],
)
def test_settings_parse_as_their_types(key: str, text: str, value: object) -> None:
    from backend.pipeline.config import parse_setting

    assert parse_setting(key, text) == value
    assert type(parse_setting(key, text)) is type(value)


@pytest.mark.parametrize(
    ("key", "text", "message"),
    [
        ("sketch_noise", "lots", "sketch_noise must be a number (float), got 'lots'"),
        ("sketch_noise", "nan", "sketch_noise must be a number (float), got 'nan'"),
        ("demonstrations", "2.5", "demonstrations must be an integer (int), got '2.5'"),
        ("demonstrations", "true", "demonstrations must be an integer (int), got 'true'"),
        ("mpc_horizon", "long", "mpc_horizon must be an integer or null (int | None)"),
        ("baselines", "[1]", "baselines must be a list of strings (tuple[str, ...])"),
        ("job_overrides", "[]", "job_overrides must be a JSON object"),
        ("nosuchkey", "3", "unknown setting 'nosuchkey'; known settings: variant, preset,"),
    ],
)
def test_settings_that_do_not_parse_are_named(key: str, text: str, message: str) -> None:
    from backend.pipeline.config import parse_setting

    with pytest.raises(ValueError) as caught:
        parse_setting(key, text)
    assert message in str(caught.value)


def test_every_pipeline_setting_is_documented() -> None:
    import dataclasses

    from backend.pipeline.config import PipelineConfig

    doc = (REPO_ROOT / "docs" / "pipeline.md").read_text()
    missing = [f.name for f in dataclasses.fields(PipelineConfig) if f"| `{f.name}` |" not in doc]
    assert missing == [], f"docs/pipeline.md does not list: {missing}"


def test_scaling_writes_both_curves(tmp_path: Path) -> None:
    from backend.pipeline.scaling import log_spaced, write_scaling

    assert log_spaced(3, 0.01) == (0.01, 0.1, 1.0)
    apples = {"median": 1.0, "p25": 0.5, "p75": 2.0}
    result = {
        "dynamics": [
            {
                "fraction": f,
                "trajectories": n,
                "test_loss": loss,
                "train_loss": loss - 5,
                "open_loop_mse": loss / 1e4,
                "model_id": i,
            }
            for i, (f, n, loss) in enumerate([(0.25, 27, 197.0), (1.0, 108, 150.0)])
        ],
        "agent": [
            {
                "fraction": 0.5,
                "sketches": 65,
                "apples_eaten": apples,
                "violations": apples,
                "evaluation_id": 1,
            },
        ],
        "config": {"variant": "cliff-small"},
    }
    md = write_scaling(result, tmp_path).read_text()
    assert "| 0.25 | 27 | 197 | 192 | 0.0197 |" in md
    assert "| 50% | 1 [0.5, 2] |" in md
    assert json.loads((tmp_path / "scaling.json").read_text())["dynamics"][1]["trajectories"] == 108
    assert (tmp_path / "scaling.png").stat().st_size > 1000


def test_pipeline_cli_gives_readable_errors(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from backend.cli import app

    runner = CliRunner()
    bad = runner.invoke(app, ["pipeline", "run", "--preset", "huge", "--work-dir", str(tmp_path)])
    assert bad.exit_code == 2 and "unknown preset 'huge'" in bad.output
    no_token = runner.invoke(app, ["pipeline", "run", "--service", "http://127.0.0.1:9"])
    assert no_token.exit_code == 2 and "--service needs --token" in no_token.output
    no_run = runner.invoke(app, ["pipeline", "scaling", "--work-dir", str(tmp_path)])
    assert no_run.exit_code == 2 and f"no pipeline run in {tmp_path}" in no_run.output
    assert list(tmp_path.iterdir()) == []  # nothing half-written
