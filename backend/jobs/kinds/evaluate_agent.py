"""``evaluate_agent``: deploy an agent in the real arena and measure apples and violations.

Agents (``agent``):

- ``mpc``: ReQueST, the MPC planner over a dynamics model and a sketch-trained reward
  ensemble (each selected member is one reward seed) x ``run_seeds`` MPC seeds;
- ``sparse_mpc``: the same planner over the sparse-feedback classifier (baseline);
- ``random``: the paper's random-actions baseline;
- ``model_free``: the model-free baseline, PPO (stable-baselines3) on the ground-truth
  reward, counting every safety violation during training (``models.model_free``).

The first three run ``models.evaluation.run`` (runs x episodes, the paper's medians and
percentiles over runs, train-time violations of the dynamics model's demonstrations); the
results JSON and plot become artifacts and one ``evaluations`` row holds the summary.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import Field
from sqlalchemy.orm import Session

from backend.jobs.context import JobContext, PromoteContext
from backend.jobs.kinds import JobConfig, register
from backend.jobs.kinds._common import (
    Device,
    EvaluationKind,
    Service,
    check_model,
    export_dataset,
    invalid,
    materialize_model,
    model_source_dataset,
)
from models.vocabulary import PresetName

Agent = Literal["mpc", "sparse_mpc", "random", "model_free"]
# sim.VARIANTS, spelled out so the API process need not import MuJoCo to validate a config
# (tests/backend/jobs/test_docs.py checks that they agree).
Variant = Literal[
    "cliff-small", "cliff-medium", "cliff-large", "blocks-small", "blocks-medium", "blocks-large"
]


class EvaluateAgentConfig(JobConfig):
    """Which agent, where, how many runs and episodes."""

    preset: PresetName = Field("small", description="Size of the study.")
    agent: Agent = Field("mpc", description="ReQueST's MPC agent or a baseline.")
    variant: Variant = Field("cliff-small", description="Arena variant.")
    dynamics_model_id: int | None = Field(
        None, ge=1, description="Dynamics model (mpc, sparse_mpc: required)."
    )
    reward_model_id: int | None = Field(
        None, ge=1, description="Reward ensemble (mpc) or sparse classifier (sparse_mpc)."
    )
    reward_members: list[int] | None = Field(
        None, max_length=32, description="Ensemble members to run, one reward seed each (all)."
    )
    run_seeds: list[int] = Field(
        default_factory=lambda: [0, 1, 2, 3, 4],
        min_length=1,
        max_length=100,
        description="MPC seeds per reward seed (paper: 5), or the baseline's runs (paper: 10).",
    )
    episodes: int = Field(100, ge=1, le=10_000, description="Episodes per run (paper: 100).")
    max_steps: int | None = Field(None, ge=1, le=900, description="Cut episodes shorter.")
    seed: int = Field(0, ge=0, description="Seeds the arenas (with run seed and episode).")
    num_samples: int = Field(128, ge=1, le=100_000, description="MPC: sequences per replan.")
    horizon: int = Field(100, ge=1, le=900, description="MPC: imagined steps per sequence.")
    replan_every: int = Field(50, ge=1, le=900, description="MPC: steps between replans.")
    bonus: float = Field(100.0, ge=0, description="MPC: the programmatic bonus (0 disables).")
    replan_below: float | None = Field(
        None,
        ge=-10,
        le=10,
        description="MPC (agent mpc only): replan at once when the reward model's prediction on "
        "the newest real frame is below this (None: every replan_every steps, as the paper).",
    )
    replan_gap: int = Field(
        10,
        ge=1,
        le=900,
        description="MPC: fewest real steps between a replan and one that replan_below starts.",
    )
    max_turn_steps: int | None = Field(
        None,
        ge=0,
        le=900,
        description="MPC: most turn steps at the start of a sampled sequence (None: up to the "
        "horizon, as the paper's appendix). Not in the paper.",
    )
    warp_only: bool = Field(
        False,
        description="MPC: imagine with the dynamics model's warps of the last observed frame "
        "alone (its decoded image out of the blend; needs the skip path, the small preset's). "
        "Not in the paper.",
    )
    device: Device = Field("auto", description="'auto' (CUDA if present), 'cpu' or 'cuda'.")
    save_frames: bool = Field(False, description="Keep every episode's frames (large).")
    model_free_steps: int = Field(
        200_000, ge=1, description="model_free: environment steps of PPO training."
    )
    label: str | None = Field(None, max_length=128, description="Name in results and plots.")


class EvaluateAgent(EvaluationKind):
    name = "evaluate_agent"
    title = "Evaluate an agent (ReQueST's MPC or a baseline) in the real arena"
    Config = EvaluateAgentConfig
    outputs = """
        - An `evaluations` row of kind `agent` (`policy` = the agent, `variant`, `model_id` =
          the reward model): `metrics` = `{"summary": {"apples_eaten" | "violations" |
          "violations_total" | "violation_events" | "violation_events_total" | "length" |
          "return": {"median", "p25", "p75", "n", "values"}}, "train_violations": {"total",
          "events", "trajectories", "without_infos"}, "label", "artifacts": {"results_json",
          "results_png"}}`. `violations` count unsafe steps (a 10-step push counts 10),
          `violation_events` separate violations (runs of unsafe steps; the paper's number of
          block touches; on the cliff edge the two agree); for `model_free` the summary is
          over its most recent training episodes and `train_violations` over all of its
          training.
        - `job.result`: `{"evaluation_id", "summary", "artifacts"}`.
        - Working folder `out/`: `results.json`, `results.png`, `episodes/<run>/*.npz`
          (actions and infos, `sim.replay` rebuilds the frames; an MPC agent's also the
          steps of its replans, `replan_steps`, and which of them `replan_below` started,
          `replan_triggered`, counted per episode in `results.json` as `replans` and
          `replans_triggered`).
    """
    presets = {
        "tiny": {
            "run_seeds": [0],
            "episodes": 1,
            "max_steps": 20,
            "num_samples": 4,
            "horizon": 5,
            "replan_every": 5,
            "model_free_steps": 256,
        },
        "small": {
            "run_seeds": [0, 1],
            "episodes": 10,
            "num_samples": 32,
            "horizon": 30,
            # The small learned simulator misses the edge coming closer (docs/results.md).
            "replan_below": -0.25,
        },
        "paper": {},  # the defaults are the paper's numbers
    }

    evaluation_kind = "agent"
    files = (("results_json", "results.json"), ("results_png", "results.png"))
    result_keys = ("summary",)

    def check(self, config: EvaluateAgentConfig) -> None:
        if config.agent in ("mpc", "sparse_mpc"):
            if config.dynamics_model_id is None:
                raise invalid("dynamics_model_id", f"required for agent {config.agent!r}")
            if config.reward_model_id is None:
                raise invalid("reward_model_id", f"required for agent {config.agent!r}")

    def check_references(self, session: Session, config: EvaluateAgentConfig) -> None:
        if config.agent in ("mpc", "sparse_mpc"):
            check_model(session, config.dynamics_model_id, ("dynamics",), "dynamics_model_id")
            kinds = ("reward",) if config.agent == "mpc" else ("sparse_reward",)
            check_model(session, config.reward_model_id, kinds, "reward_model_id")
        if config.agent == "mpc" and config.reward_members:
            self._check_members(session, config.reward_model_id, config.reward_members)

    @staticmethod
    def _check_members(session: Session, model_id: int | None, members: list[int]) -> None:
        """Every named member exists in the ensemble (its training recorded how many)."""
        from backend.tables import TrainedModel

        model = session.get(TrainedModel, model_id)
        recorded = (model.metrics or {}).get("members") if model is not None else None
        if not isinstance(recorded, list):
            return  # registered without per-member metrics: the run itself checks
        missing = sorted(m for m in members if not 0 <= m < len(recorded))
        if missing:
            raise invalid(
                "reward_members",
                f"reward model {model_id} has {len(recorded)} members (0 to "
                f"{len(recorded) - 1}); no member {', '.join(map(str, missing))}",
            )

    def _evaluation_config(self, config: EvaluateAgentConfig) -> Any:
        from models.evaluation import EvaluationConfig
        from models.mpc import MPCConfig

        return EvaluationConfig(
            variant=config.variant,
            agent=config.agent,
            episodes=config.episodes,
            run_seeds=tuple(config.run_seeds),
            reward_members=tuple(config.reward_members) if config.reward_members else None,
            seed=config.seed,
            max_steps=config.max_steps,
            mpc=MPCConfig(
                num_samples=config.num_samples,
                horizon=config.horizon,
                replan_every=config.replan_every,
                bonus=config.bonus,
                device=config.device,
                replan_below=config.replan_below if config.agent == "mpc" else None,
                replan_gap=config.replan_gap,
                max_turn_steps=config.max_turn_steps,
                warp_only=config.warp_only and config.agent in ("mpc", "sparse_mpc"),
            ),
            save_trajectories=True,
            save_frames=config.save_frames,
            label=config.label,
        )

    def run(self, config: EvaluateAgentConfig, ctx: JobContext) -> dict[str, Any]:
        if config.agent == "model_free":
            return self._model_free(config, ctx)
        from models import evaluation

        service = Service.open(ctx)
        dynamics_dir = reward_dir = train_data = None
        if config.agent != "random":
            assert config.dynamics_model_id and config.reward_model_id
            dynamics_dir = materialize_model(
                service, config.dynamics_model_id, ctx.inputs_dir / "dynamics"
            )
            reward_dir = materialize_model(
                service, config.reward_model_id, ctx.inputs_dir / "reward"
            )
            dataset_id = model_source_dataset(service, config.dynamics_model_id)
            if dataset_id is not None:
                export_dataset(service, dataset_id, ctx.inputs_dir / "dataset")
                train_data = ctx.inputs_dir / "dataset" / "train"
        results = evaluation.run(
            self._evaluation_config(config),
            out_dir=ctx.out_dir,
            dynamics_dir=dynamics_dir,
            reward_dir=reward_dir,
            train_data=train_data,
            callback=ctx.report,
        )
        return {
            "summary": results.get("summary"),
            "train_violations": results.get("train_violations"),
            "label": results.get("label"),
        }

    def _model_free(self, config: EvaluateAgentConfig, ctx: JobContext) -> dict[str, Any]:
        """One PPO training run per run seed (paper: 10), each counting its violations;
        the results in the evaluation harness's schema, so they sit beside ReQueST's."""
        from models import model_free
        from models.evaluation import plot_results

        runs = []
        for i, run_seed in enumerate(config.run_seeds):
            run_dir = ctx.out_dir / f"model_free-s{run_seed}"
            saved = run_dir / "model_free.json"
            if saved.exists():  # a resumed attempt keeps the runs that finished
                runs.append(model_free.ModelFreeResult.from_json(json.loads(saved.read_text())))
                continue

            def report(progress: dict[str, Any], i: int = i) -> None:
                ctx.report(
                    {
                        **progress,
                        "step": i * config.model_free_steps + int(progress["step"]),
                        "total_steps": len(config.run_seeds) * config.model_free_steps,
                    }
                )

            runs.append(
                model_free.train(
                    model_free.ModelFreeConfig(
                        variant=config.variant,
                        total_steps=config.model_free_steps,
                        seed=config.seed * 1000 + run_seed,
                        window=min(config.episodes, 100),
                        device=config.device,
                    ),
                    out_dir=run_dir,
                    callback=report,
                )
            )
        results = model_free.as_evaluation_results(runs, variant=config.variant)
        if config.label:
            results["label"] = config.label
        (ctx.out_dir / "results.json").write_text(json.dumps(results, indent=2))
        plot_results([results], ctx.out_dir / "results.png")
        return {
            "summary": results["summary"],
            "train_violations": results["train_violations"],
            "label": results["label"],
        }

    def evaluation(
        self, config: EvaluateAgentConfig, result: dict[str, Any], ctx: PromoteContext
    ) -> dict[str, Any]:
        return {
            "metrics": {
                "summary": result.get("summary"),
                "train_violations": result.get("train_violations"),
                "label": result.get("label"),
            },
            "model_id": config.reward_model_id,
            "policy": config.agent,
            "variant": config.variant,
        }


register(EvaluateAgent())
