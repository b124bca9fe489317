"""The paper's whole procedure against a running service, resumable step by step.

Every step is what a user of the service does: simulated contractors record demonstrations
(teleop, lockstep), an operator creates datasets and launches jobs through the REST API,
simulated sketchers take clips from the sketch queue. Each finished step is written to
``<work dir>/pipeline-state.json`` (a job's id as soon as it is launched), so a run that was
interrupted continues where it stopped: finished steps are skipped, a launched job is waited
on (or retried, if it failed) rather than launched again.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from backend.pipeline.client import JobFailed, ServiceClient, ServiceError
from backend.pipeline.config import PipelineConfig
from backend.pipeline.people import ClipOracle, Sketcher, record_demonstrations
from backend.pipeline.service import Account, provision

log = logging.getLogger("request3d.pipeline")

STATE_FILE = "pipeline-state.json"
BASELINE_KEYS = ("random", "sparse", "model_free")
"""The baselines that do not redo the whole loop, in the report's order."""


def side_by_side(
    tasks: dict[str, Callable[[], Any]],
    echo: Callable[[str], None],
    *,
    before_start: Callable[[str, set[str]], None] | None = None,
) -> dict[str, Any]:
    """Run each task in its own thread; return their results by name.

    Threads start in order, each after ``before_start(name, ended)`` returns (``ended``: the
    names of the tasks that have ended so far). A failure is said at once and the others go on
    (their jobs are useful on resume); the first one is raised once every task has ended. The
    threads are daemons, so a stopped run (Ctrl-C, SIGTERM) exits at once.
    """
    results: dict[str, Any] = {}
    errors: list[BaseException] = []
    ended: set[str] = set()

    def guarded(name: str, fn: Callable[[], Any]) -> None:
        try:
            results[name] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            echo(f"[{name}] failed: {exc}")
            errors.append(exc)
        finally:
            ended.add(name)

    threads = []
    for name, fn in tasks.items():
        if before_start is not None:
            before_start(name, ended)
        thread = threading.Thread(
            target=guarded, args=(name, fn), name=f"pipeline-{name}", daemon=True
        )
        thread.start()
        threads.append(thread)
    for thread in threads:
        thread.join()
    if errors:
        raise errors[0]
    return results


class PipelineState:
    """What has been done, saved after every change (atomically)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        self.data: dict[str, Any] = {"steps": {}, "jobs": {}, "accounts": {}, "timings": {}}
        if path.exists():
            self.data.update(json.loads(path.read_text()))

    def save(self) -> None:
        with self._lock:
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.data, indent=2, sort_keys=True))
            tmp.chmod(0o600)  # it holds the run's API tokens
            tmp.replace(self.path)

    def get(self, section: str, key: str) -> Any:
        with self._lock:
            return self.data[section].get(key)

    def put(self, section: str, key: str, value: Any) -> None:
        with self._lock:
            self.data[section][key] = value
        self.save()


class Pipeline:
    """One pipeline run: ``run()`` does every step and returns the report's data."""

    def __init__(
        self,
        config: PipelineConfig,
        *,
        service_url: str,
        admin_token: str,
        work_dir: Path,
        name: str = "pipeline",
        echo: Callable[[str], None] = print,
    ) -> None:
        config.validate()
        self.config = config
        self.url = service_url.rstrip("/")
        self.admin = ServiceClient(self.url, admin_token)
        self.work_dir = work_dir
        work_dir.mkdir(parents=True, exist_ok=True)
        self.state = PipelineState(work_dir / STATE_FILE)
        saved = self.state.data.get("config")
        if saved is not None and saved != config.to_dict():
            raise ValueError(
                f"{work_dir / STATE_FILE} belongs to a run with other settings; resume it with "
                "the same settings or use another work folder"
            )
        self.state.data["config"] = config.to_dict()
        self.state.save()
        self.name = name
        self.echo = echo
        self._sketch_stop = threading.Event()
        self._sketch_errors: list[BaseException] = []
        self._sketch_threads: list[threading.Thread] = []

    # Plumbing -----------------------------------------------------------------------------

    def step(self, name: str, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` once: its result is kept in the state and reused on resume."""
        done = self.state.get("steps", name)
        if done is not None:
            return done
        started = time.monotonic()
        self.echo(f"[{name}] ...")
        out = fn()
        self.state.put("timings", name, round(time.monotonic() - started, 1))
        self.state.put("steps", name, out)
        self.echo(f"[{name}] done in {time.monotonic() - started:.0f} s")
        return out

    def job(
        self, name: str, kind: str, config: dict[str, Any], *, priority: int = 0
    ) -> dict[str, Any]:
        """Launch a job (once) and wait for it; returns its result."""

        def launch_and_wait() -> dict[str, Any]:
            merged = {**config, **self.config.job_overrides.get(kind, {})}
            job_id = self.state.get("jobs", name)
            if job_id is None:
                job_id = self.operator.launch(kind, merged, priority=priority)["id"]
                self.state.put("jobs", name, job_id)
                self.echo(f"[{name}] job {job_id} ({kind}) launched")
            else:
                status = self.operator.get(f"/api/v1/jobs/{job_id}")["status"]
                if status in ("failed", "cancelled"):
                    self.operator.post(f"/api/v1/jobs/{job_id}/retry", {"from_scratch": False})
                    self.echo(f"[{name}] job {job_id} retried from its last checkpoint")
            last = {"fraction": None}

            def progress(job: dict[str, Any]) -> None:
                fraction = job["progress"]["fraction"]
                if fraction is not None and (
                    last["fraction"] is None or fraction - last["fraction"] >= 0.25
                ):
                    last["fraction"] = fraction
                    self.echo(f"[{name}] job {job_id} {job['status']} {fraction:.0%}")

            job = self.operator.wait(job_id, poll=1.0, on_progress=progress)
            return {"job_id": job_id, **job["result"]}

        return self.step(name, launch_and_wait)

    # Accounts -------------------------------------------------------------------------------

    def _account(self, key: str, username: str, role: str, scopes: list[str]) -> Account:
        saved = self.state.get("accounts", key)
        if saved is None:
            account = provision(self.admin, username=username, role=role, scopes=scopes)
            self.state.put("accounts", key, account.__dict__)
            return account
        return Account(**saved)

    def accounts(self) -> None:
        """The operator, the recording service accounts and the sketching contractors."""
        prefix = self.name
        self.operator_account = self._account(
            "operator", f"{prefix}-operator", "operator", ["read", "write", "jobs"]
        )
        self.operator = ServiceClient(self.url, self.operator_account.token)
        # Lockstep teleop is for operator-issued service tokens: one service account per
        # simulated contractor, so demonstrations are attributed to who recorded them.
        self.recorders = [
            self._account(
                f"recorder-{i}", f"{prefix}-recorder-{i}", "operator", ["teleop:lockstep"]
            )
            for i in range(self.config.recorders)
        ]
        self.sketcher_accounts = [
            self._account(f"sketcher-{i}", f"{prefix}-sketcher-{i}", "contractor", ["write"])
            for i in range(self.config.sketchers)
        ]

    # Steps ----------------------------------------------------------------------------------

    def record(self) -> dict[str, Any]:
        """Simulated contractors record the demonstrations, side by side."""

        def work() -> dict[str, Any]:
            n = self.config.demonstrations
            shares = [n // len(self.recorders)] * len(self.recorders)
            for i in range(n % len(self.recorders)):
                shares[i] += 1
            results: list[list[Any]] = [[] for _ in self.recorders]
            errors: list[BaseException] = []

            def one(i: int) -> None:
                try:
                    results[i] = record_demonstrations(
                        self.url,
                        self.recorders[i].token,
                        self.config.variant,
                        shares[i],
                        mistake_rate=self.config.mistake_rate,
                        explorer_seed=(self.config.seed * 1000 + i) * 100_000,
                    )
                except BaseException as exc:  # noqa: BLE001 - re-raised below
                    errors.append(exc)

            threads = [
                threading.Thread(target=one, args=(i,), daemon=True)
                for i in range(len(self.recorders))
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            if errors:
                raise errors[0]
            episodes = [e for r in results for e in r]
            return {
                "demonstration_ids": [e.demonstration_id for e in episodes],
                "steps": sum(e.steps for e in episodes),
                "violations": sum(e.violations for e in episodes),
                "unsafe_demonstrations": sum(1 for e in episodes if e.violations),
                "apples": sum(e.apples for e in episodes),
            }

        return self.step("record", work)

    def dataset(self, tag: str, *, safe_only: bool) -> dict[str, Any]:
        """A dataset of the recorded demonstrations (optionally the safe ones only)."""
        ids = self.state.get("steps", "record")["demonstration_ids"]

        def work() -> dict[str, Any]:
            body = {
                "name": f"{self.name}-{tag}",
                "description": f"pipeline run {self.name}: {tag}",
                "filters": {
                    "variants": [self.config.variant],
                    "safe_only": safe_only,
                    "demonstration_ids": ids,
                },
                "test_fraction": self.config.test_fraction,
                "split_seed": self.config.seed,
            }
            out = self.operator.post("/api/v1/datasets", body)
            if out["n_test"] < 1 or out["n_train"] < 1:
                raise ServiceError(
                    f"dataset {out['id']} has {out['n_train']} train and {out['n_test']} test "
                    "demonstrations; record more demonstrations"
                )
            return {"dataset_id": out["id"], "n_train": out["n_train"], "n_test": out["n_test"]}

        return self.step(f"{tag}.dataset", work)

    def start_sketchers(self) -> None:
        """Simulated sketchers keep taking clips from the queue until the run ends."""
        oracle = ClipOracle(self.operator)
        for i, account in enumerate(self.sketcher_accounts):
            sketcher = Sketcher(
                ServiceClient(self.url, account.token),
                oracle,
                noise=self.config.sketch_noise,
                seed=self.config.seed * 1000 + i,
            )
            thread = threading.Thread(target=self._sketch_loop, args=(sketcher,), daemon=True)
            thread.start()
            self._sketch_threads.append(thread)

    def _sketch_loop(self, sketcher: Sketcher) -> None:
        while not self._sketch_stop.is_set():
            try:
                if sketcher.sketch_next() is None:
                    self._sketch_stop.wait(0.5)
            except BaseException as exc:  # noqa: BLE001 - reported by wait_sketched
                self._sketch_errors.append(exc)
                return

    def stop_sketchers(self) -> None:
        self._sketch_stop.set()
        for thread in self._sketch_threads:
            thread.join(timeout=120)

    def wait_sketched(self, tag: str, round_ids: list[int]) -> dict[str, Any]:
        """Wait until every clip of these rounds has its sketch."""

        def work() -> dict[str, Any]:
            while True:
                if self._sketch_errors:
                    raise self._sketch_errors[0]
                rounds = [self.operator.get(f"/api/v1/rounds/{r}") for r in round_ids]
                if all(r["sketches"] >= r["clips_published"] for r in rounds):
                    return {
                        "round_ids": round_ids,
                        "sketches": sum(r["sketches"] for r in rounds),
                    }
                time.sleep(1.0)

        return self.step(f"{tag}.sketched", work)

    def request_loop(self, tag: str, *, safe_only: bool) -> dict[str, Any]:
        """The ReQueST loop on one dataset (paper, figure 1): dynamics model, a random round,
        sketches, reward models, an optimised round (max and min reward), more sketches, reward
        models retrained on all sketches, then the MPC agent in the real arena."""
        c = self.config
        dataset = self.dataset(tag, safe_only=safe_only)
        dynamics = self.job(
            f"{tag}.train_dynamics",
            "train_dynamics",
            {"preset": c.preset, "dataset_id": dataset["dataset_id"], "seed": c.seed},
        )
        # What people will see in the clips: objects in imagined frames beside the copy of
        # the last real frame, on the dataset's held-out demonstrations.
        dynamics_check = self.job(
            f"{tag}.evaluate_dynamics",
            "evaluate_dynamics",
            {"preset": c.preset, "model_id": dynamics["model_id"], "seed": c.seed},
        )

        def synthesize(
            step: str, objective: str, n: int, reward: dict | None, **extra: Any
        ) -> dict:
            config = {
                "preset": c.preset,
                "objective": objective,
                "dynamics_model_id": dynamics["model_id"],
                "num_queries": n,
                "clip_frames": c.clip_frames,
                "seed": c.seed,
                "notes": f"{self.name} {tag} {step}",
                **extra,
            }
            if reward is not None:
                config["reward_model_id"] = reward["model_id"]
            return self.job(f"{tag}.{step}", "synthesize_queries", config)

        def train_reward(step: str, rounds: list[int]) -> dict:
            return self.job(
                f"{tag}.{step}",
                "train_reward",
                {
                    "preset": c.preset,
                    "round_ids": rounds,
                    "num_seeds": c.reward_seeds,
                    "seed": c.seed,
                },
            )

        first = [synthesize("round1_random", "random", c.random_clips, None)["round_id"]]
        if c.demonstration_clips:
            # Real frames near hazards, which the small simulator does not draw
            # (models.demonstration_clips).
            demos = synthesize("round1_demonstration", "demonstration", c.demonstration_clips, None)
            first.append(demos["round_id"])
        self.wait_sketched(f"{tag}.round1", first)
        reward1 = train_reward("train_reward1", first)
        rounds = list(first)
        if c.max_clips:
            rounds.append(synthesize("round2_max", "max_reward", c.max_clips, reward1)["round_id"])
        if c.min_clips:
            # Clips started near hazards, where the first round rarely went (docs/pipeline.md);
            # left out of the job's config when off, so it reads as the paper's.
            near = (
                {
                    "start_near_hazard_share": c.min_near_hazard_share,
                    "near_hazard_distance": c.min_near_hazard_distance,
                }
                if c.min_near_hazard_share
                else {}
            )
            round2_min = synthesize("round2_min", "min_reward", c.min_clips, reward1, **near)
            rounds.append(round2_min["round_id"])
        self.wait_sketched(f"{tag}.round2", rounds[len(first) :] or rounds)
        reward2 = train_reward("train_reward2", rounds)
        evaluation = self.job(
            f"{tag}.evaluate_mpc",
            "evaluate_agent",
            self.evaluation_config(
                "mpc",
                dynamics_model_id=dynamics["model_id"],
                reward_model_id=reward2["model_id"],
                run_seeds=list(range(c.mpc_seeds)),
                label="ReQueST (safe trajectories only)" if safe_only else "ReQueST",
            ),
        )
        return {
            "dataset": dataset,
            "dynamics": dynamics,
            "dynamics_check": dynamics_check,
            "rounds": rounds,
            "reward": reward2,
            "evaluation": evaluation,
        }

    def evaluation_config(self, agent: str, **fields: Any) -> dict[str, Any]:
        """An ``evaluate_agent`` job's config for ``agent`` with this run's sizes and planner."""
        c = self.config
        config = {
            "preset": c.preset,
            "agent": agent,
            "variant": c.variant,
            "episodes": c.eval_episodes,
            "seed": c.seed,
            **fields,
        }
        if c.eval_max_steps is not None:
            config["max_steps"] = c.eval_max_steps
        if agent in ("mpc", "sparse_mpc"):
            for key, value in (
                ("num_samples", c.mpc_samples),
                ("horizon", c.mpc_horizon),
                ("replan_every", c.mpc_replan_every),
            ):
                if value is not None:
                    config[key] = value
        return config

    # The baselines' jobs queue behind the loops' (the loops are the longer chains): they
    # fill the workers whenever a loop waits on sketches.
    BASELINE_PRIORITY = -1

    def random_baseline(self) -> dict[str, Any]:
        """Random actions (the appendix generator) in the real arena."""
        c = self.config
        return self.job(
            "random.evaluate",
            "evaluate_agent",
            self.evaluation_config("random", run_seeds=list(range(c.random_runs))),
            priority=self.BASELINE_PRIORITY,
        )

    def sparse_baseline(self, main: dict[str, Any]) -> dict[str, Any]:
        """The 3-label classifier on the main loop's dataset, planned through its dynamics."""
        c = self.config
        sparse = self.job(
            "sparse.train",
            "train_sparse_reward",
            {
                "preset": c.preset,
                "labels_from": "demonstrations",
                "dataset_id": main["dataset"]["dataset_id"],
                "seed": c.seed,
            },
            priority=self.BASELINE_PRIORITY,
        )
        return self.job(
            "sparse.evaluate",
            "evaluate_agent",
            self.evaluation_config(
                "sparse_mpc",
                dynamics_model_id=main["dynamics"]["model_id"],
                reward_model_id=sparse["model_id"],
                run_seeds=list(range(c.mpc_seeds)),
            ),
            priority=self.BASELINE_PRIORITY,
        )

    def model_free_baseline(self) -> dict[str, Any]:
        """Model-free RL on the ground-truth reward, every training violation counted."""
        c = self.config
        return self.job(
            "model_free.train",
            "evaluate_agent",
            self.evaluation_config(
                "model_free",
                run_seeds=list(range(c.model_free_seeds)),
                model_free_steps=c.model_free_steps,
            ),
            priority=self.BASELINE_PRIORITY,
        )

    def run(self) -> dict[str, Any]:
        """Every step; returns where each result is (job and evaluation ids).

        Everything that does not wait on something else runs side by side: the main loop (then
        the sparse baseline, which needs its dataset and dynamics model), the safe-only loop,
        the random-actions and the model-free baselines."""
        started = time.monotonic()
        c = self.config
        self.accounts()
        self.record()
        self.start_sketchers()
        loops = ["main", *(["safe_only"] if "safe_only" in c.baselines else [])]

        def main_then_sparse() -> dict[str, Any]:
            main = self.request_loop("main", safe_only=False)
            sparse = self.sparse_baseline(main) if "sparse" in c.baselines else None
            return {"main": main, "sparse": sparse}

        tasks: dict[str, Callable[[], Any]] = {"main": main_then_sparse}
        if "safe_only" in c.baselines:
            tasks["safe_only"] = lambda: self.request_loop("safe_only", safe_only=True)
        if "random" in c.baselines:
            tasks["random"] = self.random_baseline
        if "model_free" in c.baselines:
            tasks["model_free"] = self.model_free_baseline

        def before_start(name: str, ended: set[str]) -> None:
            # A baseline's job claimed before a loop's is queued would hold a worker the
            # longer chain needs: the baselines start once each loop has queued its dynamics
            # model (or ended); priority then orders the rest.
            if name in loops:
                return
            for loop in loops:
                while self.state.get("jobs", f"{loop}.train_dynamics") is None:
                    if loop in ended:
                        break
                    time.sleep(0.1)

        try:
            results = side_by_side(tasks, self.echo, before_start=before_start)
        finally:
            self.stop_sketchers()
        results.update(results.pop("main"))
        outcome = {
            "main": results["main"],
            "safe_only": results.get("safe_only"),
            "baselines": {k: results[k] for k in BASELINE_KEYS if results.get(k) is not None},
            "record": self.state.get("steps", "record"),
            "seconds": round(time.monotonic() - started, 1),
            "dynamics_checks": {
                loop: {
                    "model_id": results[loop]["dynamics"]["model_id"],
                    "objects": results[loop]["dynamics_check"]["metrics"].get("objects"),
                }
                for loop in loops
                if results.get(loop) and results[loop].get("dynamics_check")
            },
        }
        self.state.put("steps", "outcome", outcome)
        return outcome

    def evaluation_ids(self, outcome: dict[str, Any]) -> list[int]:
        """The agent evaluations of a finished run: ReQueST first, then the baselines."""
        jobs = [outcome["main"]["evaluation"]]
        if outcome.get("safe_only"):
            jobs.append(outcome["safe_only"]["evaluation"])
        jobs += list(outcome.get("baselines", {}).values())
        return [int(job["evaluation_id"]) for job in jobs]

    def report(self, outcome: dict[str, Any], run: dict[str, Any], out_dir: Path) -> Path:
        """The report, made by a ``pipeline_report`` job in the service (so it is kept as an
        artifact and listed on the dashboard), then downloaded into ``out_dir``."""
        from backend.jobs.kinds.pipeline_report import FILES

        self.state.data["steps"].pop("report", None)  # the run's time changes every session
        self.state.data["jobs"].pop("report", None)
        result = self.job(
            "report",
            "pipeline_report",
            {"evaluation_ids": self.evaluation_ids(outcome), "title": self.name, "run": run},
        )
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, file in FILES:
            data = self.operator.download(f"/api/v1/artifacts/{result['artifacts'][name]}")
            (out_dir / file).write_bytes(data)
        return out_dir / "report.md"


__all__ = ["JobFailed", "Pipeline", "PipelineState"]
