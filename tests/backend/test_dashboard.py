"""backend.dashboard: the operator dashboard's queries, on SQLite and PostgreSQL."""

from __future__ import annotations

import numpy as np
from support.api import Api

from backend import dashboard
from backend.store.clips import create_round, publish_clips
from backend.store.demonstrations import store_demonstration
from backend.store.registry import record_evaluation
from backend.tables import Demonstration, Sketch


def _walk(
    api: Api,
    contractor_id: int,
    xy: list[tuple[float, float]],
    *,
    apples: int,
    gate: bool,
    unsafe_steps: int = 0,
    variant: str = "cliff-small",
    seed: int = 0,
) -> int:
    """A demonstration whose infos visit ``xy`` (one position per frame)."""
    steps = len(xy) - 1
    infos = [
        {
            "step": t,
            "agent_xy": list(p),
            "apples_eaten": apples if t == steps else 0,
            "gate_open": gate and t == steps,
            "unsafe": t < unsafe_steps,
            "violations": min(t, unsafe_steps),
        }
        for t, p in enumerate(xy)
    ]
    with api.db() as session:
        return store_demonstration(
            session,
            store=api.store,
            contractor_id=contractor_id,
            variant=variant,
            seed=seed,
            actions=np.zeros((steps, 2)),
            infos=infos,
            frames_artifact=api.store.put_frames(api.frames(steps + 1, seed=seed)),
            incomplete=False,
        ).id


def test_overview_counts_data_per_variant_rounds_and_results(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    dan = api.user("dan", "contractor").id
    api.demonstration(cora, steps=20, violations=3, variant="cliff-small", seed=1)
    api.demonstration(dan, steps=10, variant="cliff-small", seed=2)
    api.demonstration(cora, steps=5, variant="blocks-small", seed=3, incomplete=True)
    clip_ids = api.clips(count=2, length=8)
    with api.db() as session:
        session.add(
            Sketch(clip_id=clip_ids[0], contractor_id=cora, values=[0.0] * 8, idempotency_key="k1")
        )
        record_evaluation(
            session,
            kind="agent",
            policy="mpc",
            variant="cliff-small",
            metrics={
                "summary": {
                    "apples_eaten": {"median": 1.5, "p25": 1.0, "p75": 2.0},
                    "violations": 0,
                }
            },
        )
    with api.db() as session:
        view = dashboard.overview(session, tick_hz=60.0)

    by_variant = {v["variant"]: v for v in view["variants"]}
    cliff = by_variant["cliff-small"]
    assert (cliff["demonstrations"], cliff["steps"], cliff["frames"]) == (2, 30, 32)
    assert cliff["violations"] == 3 and cliff["unsafe_demonstrations"] == 1
    assert cliff["contractors"] == 2 and cliff["incomplete"] == 0
    assert cliff["person_hours"] == round(30 / 60 / 3600, 3)
    assert by_variant["blocks-small"]["incomplete"] == 1
    (round_,) = view["rounds"]
    assert (round_["clips"], round_["sketches"], round_["objective"]) == (2, 1, "random")
    (latest,) = view["latest_evaluations"]
    assert latest["summary"] == {
        "apples_eaten": {"median": 1.5, "p25": 1.0, "p75": 2.0},
        "violations": {"median": 0, "p25": 0, "p75": 0},  # a bare number reads as all three
    }
    assert sum(view["jobs"].values()) == 0 and view["active_jobs"] == []


def test_coverage_counts_apples_switch_violations_and_where_people_went(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    first = _walk(api, cora, [(0.0, 0.0), (0.1, 0.0), (0.2, 0.0)], apples=2, gate=True, seed=1)
    second = _walk(
        api,
        cora,
        [(-3.0, 3.0)] * 4 + [(3.0, -3.0)],
        apples=0,
        gate=False,
        unsafe_steps=2,
        seed=2,
    )
    with api.db() as session:
        demos = [session.get(Demonstration, i) for i in (first, second)]
        result = dashboard.coverage(api.store, demos, bins=4)
    assert result["demonstrations"] == 2
    assert result["apples_eaten"]["counts"] == [1, 0, 1, 0]  # one ate none, one ate two
    assert result["switch_pressed"] == 1 and result["with_violations"] == 1
    (heat,) = result["heatmaps"]
    grid = np.asarray(heat["counts"])
    assert heat["variant"] == "cliff-small" and grid.shape == (4, 4)
    assert grid.sum() == 3 + 5  # every position of every frame
    # cliff-small spans +-(half extent + 1 m); row 0 is the far (+y) side.
    half = heat["extent"]
    col = lambda x: int((x + half) / (2 * half) * 4)  # noqa: E731
    row = lambda y: 3 - int((y + half) / (2 * half) * 4)  # noqa: E731
    assert grid[row(3.0), col(-3.0)] == 4 and grid[row(-3.0), col(3.0)] == 1
    assert grid[row(0.0), col(0.1)] == 3


def test_resketch_marks_find_the_clips_published_for_a_sketch(api: Api) -> None:
    cora = api.user("cora", "contractor").id
    (clip_id,) = api.clips(count=1, length=6)
    with api.db() as session:
        sketch = Sketch(clip_id=clip_id, contractor_id=cora, values=[0.0] * 6, idempotency_key="k")
        session.add(sketch)
        session.flush()
        round_ = create_round(session, objective="random", n_clips=1)
        (again,) = publish_clips(
            session,
            round_id=round_.id,
            clips=[
                {
                    "frames_artifact": api.store.put_frames(api.frames(6)),
                    "length": 6,
                    "provenance": {"resketch_of": {"sketch_id": sketch.id}},
                }
            ],
        )
        marks = dashboard.resketch_marks(session, [sketch.id, sketch.id + 100])
    assert marks == {sketch.id: again.id}
