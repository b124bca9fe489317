"""`request3d models ...`: command-line entry points of the learned models.

Also runnable as ``python -m models ...`` and under torchrun, e.g.
``torchrun --nproc-per-node 2 -m models train-dynamics --preset small --data D --out O``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from models.presets import Preset  # imported late at run time: it loads torch

app = typer.Typer(help="Inspect and train the dynamics and reward models.", no_args_is_help=True)

Preset = Annotated[str, typer.Option(help="tiny, small or paper.")]
DataDir = Annotated[Path, typer.Option("--data", help="Directory of .npz files (see models.data).")]
OutDir = Annotated[Path, typer.Option("--out", help="Output directory (checkpoints, logs).")]
Steps = Annotated[int | None, typer.Option("--steps", help="Override the preset's total steps.")]
Seed = Annotated[int, typer.Option(help="Seed of the run and of the train/test split.")]
TestFraction = Annotated[float, typer.Option(help="Share of the data held out for the test loss.")]
Device = Annotated[str, typer.Option(help="auto, cpu or cuda.")]
Amp = Annotated[
    str | None,
    typer.Option(help="Override mixed precision: auto, bfloat16 (bf16) or float32 (none)."),
]
Threads = Annotated[int, typer.Option(help="CPU threads per process (0 = default).")]
Progress = Annotated[bool, typer.Option("--progress/--no-progress", help="tqdm progress bar.")]
Resume = Annotated[bool, typer.Option("--resume/--no-resume", help="Continue from --out.")]
DataVersion = Annotated[str | None, typer.Option(help="Data version to record (default: a hash).")]
Sets = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Override a training setting, dotted for nested ones (repeat the option), e.g. "
        "--set model.frame_skip=warp --set loss.rarity_weight=0.5; values are JSON or text.",
    ),
]


def apply_sets(config, pairs: list[str] | None):  # noqa: ANN001, ANN201
    """``config`` with the ``--set KEY=VALUE`` pairs applied and type-checked; a bad pair is an
    ``error:`` line and exit code 2, before anything is written."""
    from models.configs import from_dict, to_dict

    if not pairs:
        return config
    data = to_dict(config)
    try:
        for pair in pairs:
            key, sep, text = pair.partition("=")
            if not sep or not key:
                raise ValueError(f"--set takes KEY=VALUE, got {pair!r}")
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text
            *parents, leaf = key.split(".")
            node = data
            for name in parents:
                if not isinstance(node.get(name), dict):
                    raise ValueError(f"--set {key}: {name!r} is not a nested setting")
                node = node[name]
            if leaf not in node:
                raise ValueError(f"--set {key}: no such setting; known here: {sorted(node)}")
            node[leaf] = value
        return from_dict(type(config), data)
    except (TypeError, ValueError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=2) from None


def _preset(name: str) -> Preset:
    """The models preset ``name``; an unknown one is an ``error:`` line and exit code 2."""
    from models import presets

    try:
        return presets.get(name)
    except ValueError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=2) from None


def _overrides(steps, seed, device, amp, threads, progress, data_version, **more) -> dict:
    changes = {"seed": seed, "device": device, "num_threads": threads, "progress": progress}
    optional = {"total_steps": steps, "amp": amp, "data_version": data_version, **more}
    changes.update({k: v for k, v in optional.items() if v is not None})  # None: the preset's
    return changes


def _print_metrics(metrics: dict) -> None:
    import torch.distributed as dist

    if not dist.is_initialized() or dist.get_rank() == 0:
        typer.echo(json.dumps(metrics, indent=2, default=float))
    if dist.is_initialized():
        dist.destroy_process_group()


@app.command()
def params(preset: Preset = "paper") -> None:
    """Print the parameter counts of a preset's models as JSON."""
    from models import presets

    _preset(preset)
    typer.echo(json.dumps(presets.parameter_counts(preset), indent=2))


@app.command("train-dynamics")
def train_dynamics_cmd(
    data: DataDir,
    out: OutDir,
    preset: Preset = "tiny",
    steps: Steps = None,
    batch_size: Annotated[int | None, typer.Option(help="Override the batch size.")] = None,
    decoder_warmup_steps: Annotated[
        int | None,
        typer.Option(help="Override the steps at the start that train only the decoder."),
    ] = None,
    seed: Seed = 0,
    test_fraction: TestFraction = 0.1,
    device: Device = "auto",
    amp: Amp = None,
    num_threads: Threads = 0,
    progress: Progress = True,
    resume: Resume = True,
    data_version: DataVersion = None,
    sets: Sets = None,
) -> None:
    """Train the dynamics model on the trajectory files in --data."""
    from models import train_dynamics
    from models.configs import replace
    from models.data import TrajectorySource

    chosen = _preset(preset)
    config = replace(
        chosen.dynamics_train,
        **_overrides(
            steps,
            seed,
            device,
            amp,
            num_threads,
            progress,
            data_version,
            batch_size=batch_size,
            decoder_warmup_steps=decoder_warmup_steps,
        ),
    )
    config = apply_sets(config, sets)
    source = TrajectorySource.from_dir(data)
    train, test = source.split(test_fraction, seed)
    _print_metrics(train_dynamics.train(config, train=train, test=test, out_dir=out, resume=resume))


@app.command("train-reward")
def train_reward_cmd(
    data: DataDir,
    out: OutDir,
    preset: Preset = "tiny",
    steps: Steps = None,
    seeds: Annotated[int | None, typer.Option(help="Override the ensemble size.")] = None,
    seed: Seed = 0,
    test_fraction: TestFraction = 0.1,
    device: Device = "auto",
    amp: Amp = None,
    num_threads: Threads = 0,
    progress: Progress = True,
    resume: Resume = True,
    data_version: DataVersion = None,
) -> None:
    """Train a reward-model ensemble on the sketch files in --data."""
    from models import train_reward
    from models.configs import replace
    from models.data import SketchSource

    chosen = _preset(preset)
    sketches = SketchSource.from_dir(data)
    train, test = sketches.split(test_fraction, seed)
    config = replace(
        chosen.reward_train,
        **_overrides(
            steps, seed, device, amp, num_threads, progress, data_version, num_seeds=seeds
        ),
    )
    _print_metrics(train_reward.train(config, train=train, test=test, out_dir=out, resume=resume))


@app.command("train-sparse-reward")
def train_sparse_reward_cmd(
    data: DataDir,
    out: OutDir,
    preset: Preset = "tiny",
    steps: Steps = None,
    seed: Seed = 0,
    test_fraction: TestFraction = 0.1,
    device: Device = "auto",
    amp: Amp = None,
    num_threads: Threads = 0,
    progress: Progress = True,
    resume: Resume = True,
    data_version: DataVersion = None,
) -> None:
    """Train the sparse-feedback classifier on the label files in --data."""
    from models import train_sparse_reward
    from models.configs import replace
    from models.data import LabelSource

    config = replace(
        _preset(preset).sparse_train,
        **_overrides(steps, seed, device, amp, num_threads, progress, data_version),
    )
    labels = LabelSource.from_dir(data, stack=config.model.stack)
    train, test = labels.split(test_fraction, seed)
    _print_metrics(
        train_sparse_reward.train(config, train=train, test=test, out_dir=out, resume=resume)
    )


@app.command()
def rollouts(
    checkpoint: Annotated[Path, typer.Option(help="Dynamics checkpoint directory.")],
    data: DataDir,
    out: OutDir,
    horizon: Annotated[int, typer.Option(help="Predicted steps per rollout.")] = 50,
    context: Annotated[int, typer.Option(help="Observed frames before predicting.")] = 10,
    count: Annotated[int, typer.Option(help="Number of rollouts (windows).")] = 16,
    every: Annotated[int, typer.Option(help="Strip shows every n-th step.")] = 5,
    from_start: Annotated[
        bool,
        typer.Option(
            "--from-start/--random-offsets",
            help="Start every rollout at its trajectory's reset frame, or at seeded random "
            "offsets (one trajectory after another).",
        ),
    ] = False,
    strip_rows: Annotated[int, typer.Option(help="Rollouts shown in strip.png.")] = 4,
    test_fraction: TestFraction = 0.1,
    seed: Seed = 0,
) -> None:
    """Open-loop rollouts on held-out trajectories: the object metric beside the
    copy-last-frame baseline (objects.json, objects.md), rollouts.npz, strip.png,
    rollout.mp4, mse.json/png."""
    from models import diagnostics
    from models.checkpoint import load_dynamics
    from models.data import TrajectorySource

    model = load_dynamics(checkpoint)
    source = TrajectorySource.from_dir(data)
    _, test = source.split(test_fraction, seed)
    held = test if len(test) else source
    trajs = [held[i] for i in range(len(held))]
    try:
        if from_start:
            chosen = [(t, 0) for t in trajs[:count]]
        else:
            chosen = diagnostics.rollout_windows(trajs, count, context, horizon, seed)
        r = diagnostics.open_loop_rollouts(
            model, [t for t, _ in chosen], horizon, context, offsets=[o for _, o in chosen]
        )
    except ValueError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=2) from None
    report = diagnostics.object_report(r, trajs)
    out.mkdir(parents=True, exist_ok=True)
    r.save_npz(out / "rollouts.npz")
    (out / "objects.json").write_text(json.dumps(report.to_dict(), indent=2))
    (out / "objects.md").write_text(report.to_table() + "\n")
    shown = r.head(strip_rows)
    diagnostics.save_rollout_strip(shown, out / "strip.png", every)
    diagnostics.save_rollout_video(shown, out / "rollout.mp4")
    diagnostics.save_mse_curve(r, out / "mse.json", out / "mse.png")
    typer.echo(report.to_table())
    typer.echo(json.dumps({"rollouts": len(r.trajectory_ids), "out": str(out)}))


@app.command("reward-report")
def reward_report(
    checkpoint: Annotated[Path, typer.Option(help="Reward ensemble (or model) directory.")],
    data: DataDir,
    out: OutDir,
    test_fraction: TestFraction = 0.1,
    seed: Seed = 0,
) -> None:
    """Reward checks: test loss per group, scatter.png/json, ranking.json of train sketches."""
    from models import diagnostics
    from models.checkpoint import load_reward_ensemble
    from models.data import SketchSource

    model = load_reward_ensemble(checkpoint)
    train, test = SketchSource.from_dir(data).split(test_fraction, seed)
    held = test if len(test) else train
    losses = diagnostics.reward_group_losses(model, held)
    diagnostics.reward_scatter(model, held, out / "scatter.png", out / "scatter.json")
    ranking = diagnostics.rank_sketches_by_loss(model, train)
    (out / "ranking.json").write_text(json.dumps(ranking, indent=2))
    (out / "group_losses.json").write_text(json.dumps(losses, indent=2))
    typer.echo(json.dumps(losses, indent=2))


COMPUTE_COMMANDS = (
    "train-dynamics",
    "train-reward",
    "train-sparse-reward",
    "rollouts",
    "reward-report",
)
"""Commands that compute with the models: they run under :mod:`models.allocator`."""


def allocator_for(args: list[str]) -> None:
    """Before a computing command (``args[0]``), re-execute this program under the memory
    allocator of :mod:`models.allocator`; a bad ``REQUEST3D_ALLOCATOR`` exits with 1."""
    from models.allocator import AllocatorError, reexec_with_allocator

    if args[:1] and args[0] in COMPUTE_COMMANDS:
        try:
            reexec_with_allocator()
        except AllocatorError as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise SystemExit(1) from None


def main() -> None:
    """Entry point of ``python -m models``."""
    import sys

    allocator_for(sys.argv[1:])
    app()
