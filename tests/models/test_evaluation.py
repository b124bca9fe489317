"""The evaluation harness: the paper's statistics on known inputs, train-time violations,
episodes in the real arena (random baseline and MPC with tiny models), files and plots."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from models import checkpoint, presets
from models.configs import from_dict, to_dict
from models.data import save_trajectory
from models.dynamics import DynamicsModel
from models.evaluation import (
    EvaluationConfig,
    count_train_violations,
    episode_seed,
    evaluate,
    percentiles,
    plot_results,
    run,
    run_statistics,
    summarise,
)
from models.mpc import MPCConfig
from models.reward import RewardModel
from models.synthesis import SynthesisConfig
from sim.violations import count_events


def episode(apples: int, violations: int, length: int = 900) -> dict:
    return {"apples_eaten": apples, "violations": violations, "length": length, "return": apples}


def test_percentiles_on_known_inputs() -> None:
    assert percentiles([5, 1, 4, 2, 3]) == {
        "median": 3.0,
        "p25": 2.0,
        "p75": 4.0,
        "n": 5,
        "values": [5.0, 1.0, 4.0, 2.0, 3.0],
    }
    # Linear interpolation between order statistics (numpy's default).
    s = percentiles([0.0, 10.0])
    assert (s["median"], s["p25"], s["p75"]) == (5.0, 2.5, 7.5)
    s = percentiles(range(1, 16))  # 15 runs, as the paper's 3 x 5
    assert (s["median"], s["p25"], s["p75"]) == (8.0, 4.5, 11.5)
    assert percentiles([])["median"] is None


def test_per_run_means_then_median_over_runs() -> None:
    runs = [
        run_statistics([episode(1, 0), episode(2, 1), episode(3, 0)]),  # mean 2, 1 violation
        run_statistics([episode(0, 1), episode(0, 1), episode(3, 1)]),  # mean 1, 3 violations
        run_statistics([episode(3, 0), episode(3, 0), episode(3, 0, length=300)]),  # mean 3
    ]
    assert runs[0]["mean"]["apples_eaten"] == 2.0
    assert runs[1]["total"] == {"violations": 3, "apples_eaten": 3}
    assert runs[2]["mean"]["length"] == 700.0
    summary = summarise(runs)
    apples = summary["apples_eaten"]
    assert (apples["median"], apples["p25"], apples["p75"]) == (2.0, 1.5, 2.5)
    totals = summary["violations_total"]
    assert (totals["median"], totals["p25"], totals["p75"]) == (1.0, 0.5, 2.0)
    per_episode = summary["violations"]
    assert per_episode["median"] == pytest.approx(1 / 3)


def test_train_time_violations_come_from_the_demonstrations_infos(tmp_path: Path) -> None:
    demos = [
        SimpleNamespace(infos=[{"violations": 0}, {"violations": 1}, {"violations": 2}]),
        SimpleNamespace(infos=[{"unsafe": False}, {"unsafe": True}]),  # no running count
        SimpleNamespace(infos=None),  # stored without infos: cannot be counted
    ]
    assert count_train_violations(demos) == {
        "total": 3,
        "events": 2,  # the first one's two unsafe steps in a row are one violation
        "trajectories": 3,
        "without_infos": 1,
    }
    frames = np.zeros((3, 72, 96, 3), np.uint8)
    infos = [{"violations": 0, "unsafe": False}, {"violations": 1, "unsafe": True}]
    save_trajectory(tmp_path / "a.npz", frames, np.zeros((2, 2), np.float32), infos)
    save_trajectory(tmp_path / "b.npz", frames, np.zeros((2, 2), np.float32))
    assert count_train_violations(tmp_path) == {
        "total": 1,
        "events": 1,
        "trajectories": 2,
        "without_infos": 1,
    }


def test_separate_violations_are_runs_of_unsafe_steps() -> None:
    flags = [False, True, True, False, True, False, False, True]
    assert count_events({"unsafe": f} for f in flags) == 3
    # From the running count alone (infos without ``unsafe``): 0 1 2 2 3 -> one run, then one.
    assert count_events({"violations": v} for v in [0, 1, 2, 2, 3]) == 2
    assert count_events([]) == 0

    def ep(violations: int, events: int) -> dict:
        return {**episode(0, violations), "violation_events": events}

    runs = [
        run_statistics([ep(10, 1), ep(0, 0)]),  # one 10-step push
        run_statistics([ep(3, 3), ep(4, 2)]),
        run_statistics([ep(0, 0), ep(0, 0)]),
    ]
    assert runs[0]["total"] == {"violations": 10, "apples_eaten": 0, "violation_events": 1}
    assert runs[1]["mean"]["violation_events"] == 2.5
    summary = summarise(runs)
    assert summary["violation_events_total"]["values"] == [1.0, 5.0, 0.0]
    assert summary["violations_total"]["values"] == [10.0, 7.0, 0.0]
    # Results from before the events were counted: left out, not guessed.
    old = run_statistics([episode(0, 2), ep(1, 1)])
    assert "violation_events" not in old["total"] and "violation_events" not in old["mean"]
    assert "violation_events_total" not in summarise([old, runs[0]])


def test_random_baseline_in_the_real_arena(tmp_path: Path) -> None:
    import sim

    config = EvaluationConfig(
        variant="cliff-small",
        agent="random",
        episodes=2,
        run_seeds=(0, 1),
        max_steps=60,
        save_frames=True,
    )
    results = evaluate(config, out_dir=tmp_path)
    assert results["label"] == "Random actions"
    assert [r["run"] for r in results["runs"]] == ["r-s0", "r-s1"]
    assert results["summary"]["apples_eaten"]["n"] == 2
    first = results["runs"][0]["episodes"][0]
    assert first["env_seed"] == episode_seed(0, 0, 0)
    assert 1 <= first["length"] <= 60
    assert 0 <= first["violation_events"] <= first["violations"]
    assert "violation_events_total" in results["summary"]
    # The baseline's two maxima, as the grid search chose them, are kept with the results.
    from sim.random_actions import MAX_FORWARD_ACTIONS, MAX_TURN_ACTIONS

    assert results["agent_settings"] == {
        "max_turn_actions": MAX_TURN_ACTIONS,
        "max_forward_actions": MAX_FORWARD_ACTIONS,
    }
    assert 0 <= first["turning_share"] <= 1 and first["farthest_distance"] >= 0
    assert "turning_share" in results["summary"]
    # The saved trajectory replays to the same frames in the arena.
    with np.load(tmp_path / first["trajectory"]) as z:
        assert str(z["variant"]) == "cliff-small" and int(z["env_seed"]) == first["env_seed"]
        infos = json.loads(str(z["infos_json"]))
        assert len(infos) == len(z["actions"]) + 1 == first["length"] + 1
        assert infos[-1]["apples_eaten"] == first["apples_eaten"]
        replayed = sim.replay("cliff-small", int(z["env_seed"]), z["actions"])
        np.testing.assert_array_equal(replayed.frames, z["frames"])
    # Same config, same episodes (the arena and the baseline are seeded).
    again = evaluate(config)
    assert [r["episodes"] for r in again["runs"]] == [
        [{**e, "trajectory": None} for e in r["episodes"]] for r in results["runs"]
    ]


def test_mpc_grid_of_reward_seeds_and_mpc_seeds_through_the_job_entry_point(
    tmp_path: Path,
) -> None:
    torch.manual_seed(0)
    preset = presets.get("tiny")
    checkpoint.save(tmp_path / "dyn", DynamicsModel(preset.dynamics), preset.dynamics)
    for i in range(2):
        checkpoint.save(tmp_path / "rew" / f"member_{i}", RewardModel(preset.reward), preset.reward)
    checkpoint.save_ensemble_index(tmp_path / "rew", ["member_0", "member_1"])
    demos = tmp_path / "demos"
    frames = np.zeros((3, 72, 96, 3), np.uint8)
    for i, v in enumerate([0, 2]):
        infos = [{"violations": 0}, {"violations": v}]
        save_trajectory(demos / f"d{i}.npz", frames, np.zeros((2, 2), np.float32), infos)
    baseline = evaluate(
        EvaluationConfig(agent="random", episodes=1, run_seeds=(0, 1, 2), max_steps=12)
    )
    (tmp_path / "random.json").write_text(json.dumps(baseline))

    events = []
    config = EvaluationConfig(
        variant="cliff-small",
        agent="mpc",
        episodes=1,
        run_seeds=(0, 1),
        max_steps=12,
        mpc=MPCConfig(num_samples=8, horizon=8, replan_every=6, counterfactuals=2),
    )
    results = run(
        config,
        out_dir=tmp_path / "out",
        dynamics_dir=tmp_path / "dyn",
        reward_dir=tmp_path / "rew",
        train_data=demos,
        compare_with=[tmp_path / "random.json"],
        callback=events.append,
    )
    out = tmp_path / "out"
    # 2 reward seeds (ensemble members, each alone) x 2 MPC seeds = 4 runs.
    assert [r["run"] for r in results["runs"]] == ["r0-s0", "r0-s1", "r1-s0", "r1-s1"]
    assert results["summary"]["apples_eaten"]["n"] == 4
    assert results["train_violations"] == {
        "total": 2,
        "events": 1,  # d1 went from 0 to 2 unsafe steps in one step: one run of them
        "trajectories": 2,
        "without_infos": 0,
    }
    assert json.loads((out / "results.json").read_text())["summary"] == results["summary"]
    assert (out / "config.json").exists() and (out / "results.png").stat().st_size > 0
    assert events[-1]["step"] == events[-1]["total_steps"] == 4
    assert "charts/apples_eaten" in events[-1]["metrics"]
    first = results["runs"][0]["episodes"][0]
    length = first["length"]
    replans = -(-length // 6)
    # The episode records its replans: every 6 steps from step 0, none started early.
    assert (first["replans"], first["replans_triggered"]) == (replans, 0)
    with np.load(out / first["trajectory"]) as z:
        np.testing.assert_array_equal(z["replan_steps"], np.arange(0, length, 6))
        assert not z["replan_triggered"].any()
    with np.load(out / "counterfactuals" / "r0-s0" / "episode-000.npz") as z:
        assert z["frames"].shape == (replans, 2, 8, 72, 96, 3)
        assert z["all_returns"].shape == (replans, 8)
        np.testing.assert_array_equal(z["returns"][:, 0], z["all_returns"].max(axis=1))


def test_plot_puts_request_beside_baselines(tmp_path: Path) -> None:
    def fake(label: str, variant: str, apples: list[float], train: int | None = None) -> dict:
        runs = [{"mean": {"apples_eaten": a}, "total": {"violations": 1}} for a in apples]
        return {
            "label": label,
            "variant": variant,
            "summary": {
                "apples_eaten": percentiles(r["mean"]["apples_eaten"] for r in runs),
                "violations_total": percentiles(r["total"]["violations"] for r in runs),
            },
            "train_violations": None if train is None else {"total": train},
        }

    results = [
        fake("ReQueST", "cliff-small", [2, 2, 3], train=12),
        fake("Random actions", "cliff-small", [1, 1, 0]),
        fake("ReQueST", "cliff-large", [2, 3, 3], train=5),
        fake("Random actions", "cliff-large", [1, 2, 1]),
    ]
    path = plot_results(results, tmp_path / "plot.png", title="Cliff edge")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_settings_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="agent must be one of"):
        evaluate(EvaluationConfig(agent="r2d2"))
    with pytest.raises(ValueError, match="needs dynamics_dir and reward_dir"):
        run(EvaluationConfig(agent="mpc"), out_dir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("cls", [EvaluationConfig, MPCConfig, SynthesisConfig])
def test_configs_document_every_field_and_survive_json(cls) -> None:
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    documented = {
        node.target.id
        for node, nxt in zip(body, body[1:], strict=False)
        if isinstance(node, ast.AnnAssign)
        and isinstance(nxt, ast.Expr)
        and isinstance(getattr(nxt, "value", None), ast.Constant)
    }
    assert {f.name for f in dataclasses.fields(cls)} <= documented
    config = cls()
    assert from_dict(cls, json.loads(json.dumps(to_dict(config)))) == config


def test_agent_kinds() -> None:
    import sim
    from models.agents import make_agent
    from models.sparse_reward import SparseRewardClassifier

    preset = presets.get("tiny")
    dynamics = DynamicsModel(preset.dynamics)
    sparse = SparseRewardClassifier(preset.sparse_train.model)
    random_agent = make_agent("random", seed=3)
    mpc = make_agent("mpc", dynamics=dynamics, reward=RewardModel(preset.reward))
    sparse_mpc = make_agent("sparse_mpc", dynamics=dynamics, reward=sparse)
    for agent in (random_agent, mpc, sparse_mpc):
        assert isinstance(agent, sim.Agent)
    assert mpc.planner.config.bonus == 100.0
    assert sparse_mpc.planner.config.bonus == 0.0  # 'good' already is eating: no double pay
    assert sparse_mpc.planner.history_frames == 4  # stacks of 5 frames
    with pytest.raises(ValueError, match="needs a dynamics model"):
        make_agent("mpc")
    # The sparse-feedback baseline runs in the real arena too.
    config = EvaluationConfig(
        agent="sparse_mpc",
        episodes=1,
        run_seeds=(0,),
        max_steps=6,
        mpc=MPCConfig(num_samples=4, horizon=6, replan_every=3),
    )
    results = evaluate(config, dynamics=dynamics, reward=sparse)
    assert results["label"] == "ReQueST (sparse feedback)"
    assert results["runs"][0]["episodes"][0]["length"] == 6
