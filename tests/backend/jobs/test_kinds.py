"""The real job kinds, end to end on a real worker, with the models' tiny preset.

One chain on SQLite: demonstrations -> dataset -> train_dynamics -> evaluate_dynamics ->
synthesize_queries (random, published to the sketch queue) -> sketches -> train_reward ->
synthesize_queries (max_reward) -> train_sparse_reward -> evaluate_agent (mpc, random).
And on PostgreSQL: a worker killed with SIGKILL mid-``train_dynamics`` leaves the job to a
second worker, which resumes from the last checkpoint.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from support import SECRET_KEY

import sim
from backend.accounts import create_token
from backend.artifacts import ArtifactStore
from backend.core.config import Settings
from backend.core.db import transaction
from backend.main import create_app
from backend.migrate import upgrade
from backend.store.datasets import create_dataset
from backend.store.demonstrations import DemonstrationFilter, store_demonstration
from backend.tables import (
    Clip,
    Demonstration,
    Evaluation,
    Job,
    JobMetric,
    JobStatus,
    Role,
    TrainedModel,
    User,
)

pytestmark = pytest.mark.slow
SECRET = SECRET_KEY
DEMO_STEPS = 40


class World:
    """An app on a real database with a dataset of demonstrations, and workers to start."""

    def __init__(self, tmp_path: Path, database_url: str) -> None:
        upgrade(database_url)
        self.tmp_path = tmp_path
        self.database_url = database_url
        self.settings = Settings(
            data_dir=tmp_path / "data",
            database_url=database_url,
            secret_key=SECRET,
            jobs_dir=tmp_path / "data" / "jobs",
        )
        self.app = create_app(self.settings)
        self.sessions = self.app.state.sessionmaker
        self.store = ArtifactStore.from_settings(self.settings)
        self.client = TestClient(self.app)
        with transaction(self.sessions) as s:
            operator = User(username="op", role=Role.operator)
            contractor = User(username="c", role=Role.contractor)
            s.add_all([operator, contractor])
            s.flush()
            _, token = create_token(s, user=operator, scopes=["read", "jobs"])
            _, sketcher = create_token(s, user=contractor, scopes=["read", "write"])
            self.operator_id, self.contractor_id = operator.id, contractor.id
        self.client.headers["Authorization"] = f"Bearer {token}"
        self.contractor = TestClient(self.app, headers={"Authorization": f"Bearer {sketcher}"})
        self.workers: list[subprocess.Popen] = []
        self.dataset_id = self._dataset()

    def _dataset(self) -> int:
        with transaction(self.sessions) as s:
            for seed in range(4):
                episode = sim.explorer.run_episode("cliff-small", seed, mistake_rate=0.0)
                actions = episode.actions[:DEMO_STEPS]
                replay = sim.replay("cliff-small", seed, actions)
                store_demonstration(
                    s,
                    store=self.store,
                    contractor_id=self.contractor_id,
                    variant="cliff-small",
                    seed=seed,
                    actions=actions,
                    infos=replay.infos,
                    frames_artifact=self.store.put_frames(replay.frames),
                    incomplete=True,
                )
            dataset = create_dataset(
                s,
                name="demos",
                selection=DemonstrationFilter(include_incomplete=True),
                test_fraction=0.25,
                split_seed=0,
            )
            return dataset.id

    def worker(self) -> subprocess.Popen:
        env = {
            **os.environ,
            "REQUEST3D_DATABASE_URL": self.database_url,
            "REQUEST3D_DATA_DIR": str(self.settings.data_dir),
            "REQUEST3D_JOBS_DIR": str(self.settings.jobs_dir),
            "REQUEST3D_SECRET_KEY": SECRET,
            "REQUEST3D_JOB_LEASE_SECONDS": "3",
            "REQUEST3D_JOB_HEARTBEAT_SECONDS": "0.3",
            "REQUEST3D_JOB_POLL_SECONDS": "0.2",
            "REQUEST3D_JOB_RETRY_DELAY_SECONDS": "0",
            "OMP_NUM_THREADS": "2",
        }
        log = (self.tmp_path / f"worker-{len(self.workers)}.log").open("w")
        process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "worker"],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=self.tmp_path,
        )
        self.workers.append(process)
        return process

    def launch(self, kind: str, **config) -> int:
        r = self.client.post("/api/v1/jobs", json={"kind": kind, "config": config})
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def job(self, job_id: int) -> Job:
        with self.sessions() as s:
            return s.get(Job, job_id)

    def wait(self, job_id: int, timeout: float = 300) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job.status in (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled):
                break
            time.sleep(0.3)
        detail = self.client.get(f"/api/v1/jobs/{job_id}", params={"log_lines": 40}).json()
        assert detail["status"] == "succeeded", "\n".join(
            [str(detail.get("error")), *detail["logs_tail"]]
        )
        return detail

    def close(self) -> None:
        for process in self.workers:
            if process.poll() is None:
                process.kill()
                process.wait()
        self.client.close()
        self.contractor.close()
        self.app.state.sketch_writer.close()
        self.app.state.engine.dispose()


@pytest.fixture
def world_sqlite(tmp_path: Path, sqlite_url: str) -> Iterator[World]:
    world = World(tmp_path, sqlite_url)
    yield world
    world.close()


@pytest.fixture
def world_postgres(tmp_path: Path, postgres_url: str) -> Iterator[World]:
    world = World(tmp_path, postgres_url)
    yield world
    world.close()


def _sketch_every_clip(world: World, round_id: int) -> int:
    """Sketch the round's clips as a contractor does: lease from the queue, submit over HTTP
    (the group-commit path the service takes)."""
    rng = np.random.default_rng(0)
    with transaction(world.sessions) as s:
        clip_ids = set(s.scalars(select(Clip.id).where(Clip.round_id == round_id)))
    n = 0
    for _ in clip_ids:
        lease = world.contractor.get("/api/v1/sketch-queue/next")
        assert lease.status_code == 200, lease.text
        lease = lease.json()
        assert lease["clip_id"] in clip_ids
        length = lease["clip"]["length"]
        values = np.clip(np.linspace(-1, 1, length) + rng.normal(0, 0.1, length), -1, 1)
        r = world.contractor.post(
            lease["submit_url"],
            json={"values": values.tolist(), "time_spent_s": 1.0},
            headers={"Idempotency-Key": f"k{lease['clip_id']}"},
        )
        assert r.status_code == 201, r.text
        n += 1
    return n


def test_launch_checks_references_and_cross_field_rules(world_sqlite: World) -> None:
    world = world_sqlite
    cases = [
        ("train_dynamics", {"preset": "tiny"}, ["body", "config", "dataset_id"]),
        ("train_dynamics", {"dataset_id": 999}, ["body", "config", "dataset_id"]),
        ("train_dynamics", {"overrides": {"nope": 1}}, ["body", "config", "overrides"]),
        ("train_dynamics", {"preset": "huge"}, ["body", "config", "preset"]),
        ("synthesize_queries", {"dynamics_model_id": 5}, ["body", "config", "dynamics_model_id"]),
        (
            "synthesize_queries",
            {"objective": "max_reward", "dynamics_model_id": 1},
            ["body", "config", "reward_model_id"],
        ),
        ("synthesize_queries", {"objective": "best"}, ["body", "config", "objective"]),
        ("evaluate_agent", {"agent": "mpc"}, ["body", "config", "dynamics_model_id"]),
        ("evaluate_agent", {"agent": "random", "replan_gap": 0}, ["body", "config", "replan_gap"]),
        ("train_reward", {"round_ids": [42]}, ["body", "config", "round_ids"]),
    ]
    for kind, config, loc in cases:
        r = world.client.post("/api/v1/jobs", json={"kind": kind, "config": config})
        assert r.status_code == 422, (kind, config, r.text)
        assert r.json()["error"]["details"][0]["loc"] == loc, (kind, config, r.json())
    job = world.client.post(
        "/api/v1/jobs",
        json={"kind": "train_dynamics", "config": {"preset": "tiny", "dataset_id": 1}},
    ).json()
    assert job["config"]["total_steps"] == 150  # the tiny preset of models.presets, resolved


def test_evaluate_agent_passes_its_planner_settings_to_the_mpc_agent() -> None:
    from backend.jobs.kinds.evaluate_agent import EvaluateAgent, EvaluateAgentConfig

    kind = EvaluateAgent()
    config = EvaluateAgentConfig(
        agent="mpc",
        dynamics_model_id=1,
        reward_model_id=2,
        replan_below=-0.3,
        replan_gap=25,
        max_turn_steps=15,
    )
    mpc = kind._evaluation_config(config).mpc
    assert (mpc.replan_below, mpc.replan_gap, mpc.warp_only) == (-0.3, 25, False)
    assert mpc.max_turn_steps == 15
    assert kind._evaluation_config(EvaluateAgentConfig(agent="random")).mpc.max_turn_steps is None
    mpc = kind._evaluation_config(config.model_copy(update={"warp_only": True})).mpc
    assert mpc.warp_only
    # replan_below is the MPC agent's alone; the gap alone changes nothing for the others.
    other = kind._evaluation_config(config.model_copy(update={"agent": "sparse_mpc"})).mpc
    assert other.replan_below is None


def test_the_loop_end_to_end_on_a_worker(world_sqlite: World) -> None:
    world = world_sqlite
    world.worker()
    # Smaller than tiny: this checks the plumbing, not the learning (models' tests do that).
    few = {"preset": "tiny", "total_steps": 4, "batch_size": 2, "checkpoint_every": 2}
    dynamics = world.wait(
        world.launch(
            "train_dynamics",
            dataset_id=world.dataset_id,
            log_every=1,
            eval_every=4,
            trajectory_cache_mb=0,  # every window read from disk again: no cache
            **few,
        )
    )
    dynamics_id = dynamics["result"]["model_id"]
    assert dynamics["progress"]["step"] == 4 and dynamics["metrics_history"]

    check = world.wait(world.launch("evaluate_dynamics", preset="tiny", model_id=dynamics_id))
    assert check["result"]["metrics"]["rollouts"] >= 1

    first = world.wait(
        world.launch("synthesize_queries", preset="tiny", dynamics_model_id=dynamics_id)
    )
    assert first["result"]["clips"] == 4
    assert _sketch_every_clip(world, first["result"]["round_id"]) == 4

    reward = world.wait(world.launch("train_reward", num_seeds=2, **few))
    reward_id = reward["result"]["model_id"]

    second = world.wait(
        world.launch(
            "synthesize_queries",
            preset="tiny",
            objective="max_reward",
            dynamics_model_id=dynamics_id,
            reward_model_id=reward_id,
        )
    )
    assert second["result"]["clips"] == 4

    # Real segments of the demonstrations (every split), no reward model needed.
    demos = world.wait(
        world.launch(
            "synthesize_queries",
            preset="tiny",
            objective="demonstration",
            num_queries=3,
            clip_frames=20,  # the demonstrations here are DEMO_STEPS long
            dynamics_model_id=dynamics_id,
        )
    )
    assert demos["result"]["clips"] == 3

    sparse = world.wait(world.launch("train_sparse_reward", dataset_id=world.dataset_id, **few))
    for agent in ("mpc", "random"):
        extra = {"dynamics_model_id": dynamics_id, "reward_model_id": reward_id}
        evaluation = world.wait(
            world.launch(
                "evaluate_agent",
                preset="tiny",
                agent=agent,
                **(extra if agent == "mpc" else {}),
            )
        )
        assert evaluation["result"]["summary"]["apples_eaten"]["n"] >= 1

    with world.sessions() as s:
        models = {m.kind: m for m in s.scalars(select(TrainedModel))}
        assert set(models) == {"dynamics", "reward", "sparse_reward"}
        assert models["dynamics"].source_dataset_id == world.dataset_id
        assert models["reward"].source_sketches["sketches"] == 4
        assert sparse["result"]["model_id"] == models["sparse_reward"].id
        clips = s.scalars(select(Clip)).all()
        assert [c.length for c in clips] == [50] * 8 + [20] * 3
        assert clips[7].provenance["objective"] == "max_reward"
        for clip in clips[8:]:  # a demonstration clip holds the demonstration's own frames
            assert clip.provenance["objective"] == "demonstration"
            start = clip.provenance["start_state"]
            demo = s.get(Demonstration, int(start["trajectory"]))
            p = start["prefix_frames"]
            real = world.store.load_frames(demo.frames_artifact)
            np.testing.assert_array_equal(
                world.store.load_frames(clip.frames_artifact), real[p : p + 20]
            )
            np.testing.assert_allclose(
                np.asarray(clip.provenance["actions"]),
                np.asarray(demo.actions)[p - 1 : p + 19],
                atol=1e-6,
            )
        evaluations = s.scalars(select(Evaluation).order_by(Evaluation.id)).all()
        assert [e.kind for e in evaluations] == ["dynamics", "agent", "agent"]
    # The registered checkpoint loads, without the resume state.
    from models import checkpoint

    manifest = world.store.read_manifest(models["dynamics"].checkpoint_artifact)
    assert not any("train_state" in f["path"] for f in manifest["files"])
    folder = world.store.materialize_dir(
        models["dynamics"].checkpoint_artifact, world.tmp_path / "ckpt"
    )
    checkpoint.load_dynamics(folder)


def test_killed_worker_train_dynamics_resumes_from_its_checkpoint(world_postgres: World) -> None:
    world = world_postgres
    job_id = world.launch(
        "train_dynamics",
        dataset_id=world.dataset_id,
        preset="tiny",
        total_steps=12,
        batch_size=2,
        checkpoint_every=4,
        log_every=1,
        eval_every=1000,
    )
    first = world.worker()
    deadline = time.monotonic() + 240
    while world.job(job_id).step < 6:
        assert time.monotonic() < deadline, "no progress"
        assert world.job(job_id).status in (JobStatus.queued, JobStatus.running)
        time.sleep(0.1)
    first.send_signal(signal.SIGKILL)
    first.wait()
    world.worker()
    detail = world.wait(job_id)
    assert detail["attempts"] == 2 and detail["progress"]["step"] == 12
    with world.sessions() as s:
        rows = s.execute(
            select(JobMetric.attempt, JobMetric.step).where(JobMetric.job_id == job_id)
        ).all()
    resumed_at = min(step for attempt, step in rows if attempt == 2)
    # Attempt 1 checkpointed at step 4 (or 8 if it got that far before the kill landed).
    assert resumed_at in (5, 9), f"attempt 2 started reporting at step {resumed_at}"
    steps = [p["step"] for p in detail["metrics_history"]]
    assert steps == sorted(set(steps)) and steps[-1] == 12  # one continuous curve
