"""``request3d pipeline ...``: the whole ReQueST loop end to end, and the scaling study."""

from __future__ import annotations

import contextlib
import os
import platform
import shlex
import signal
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from backend.core.config import settings_error_message
from backend.pipeline.client import ServiceError
from backend.pipeline.config import PRESETS, parse_settings, preset

app = typer.Typer(help="Run the paper's whole procedure against the service.", no_args_is_help=True)


def _overrides(pairs: list[str]) -> dict[str, Any]:
    """The ``--set KEY=VALUE`` pairs, each parsed as its setting's type (ValueError naming
    the setting otherwise); nothing is checked against a service here."""
    raw: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise typer.BadParameter(f"--set takes KEY=VALUE, got {pair!r}")
        key = key.strip()
        if key == "variant":
            raise ValueError(f"set the arena with --variant {value}, not --set variant=...")
        raw[key] = value
    return parse_settings(raw)


def _machine() -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()} ({model or platform.processor()}, {os.cpu_count()} cores)"


def _add_elapsed(work: Path, seconds: float) -> None:
    from backend.pipeline.run import STATE_FILE, PipelineState

    if (work / STATE_FILE).exists():
        state = PipelineState(work / STATE_FILE)
        state.data["elapsed"] = state.data.get("elapsed", 0.0) + seconds
        state.save()


@contextlib.contextmanager
def _service(
    service: str | None, token: str | None, service_dir: Path, workers: int, *, echo: bool = False
) -> Iterator[tuple[str, str | None]]:
    """The service to talk to, as ``(url, admin token)``: ``service`` if given, else an
    embedded one in ``service_dir`` (stopped on exit, SIGTERM included). A ServiceError or
    ValueError inside becomes a readable error and exit code 1."""
    from backend.pipeline.service import EmbeddedService

    # Stop cleanly on SIGTERM too (the embedded service and its workers with us).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    embedded = None
    try:
        if service is None:
            embedded = EmbeddedService(service_dir, workers=workers)
            embedded.start()
            service, token = embedded.url, embedded.admin_token()
            if echo:
                typer.echo(f"embedded service at {service}")
        yield service, token
    except (ServiceError, ValueError) as exc:
        from pydantic import ValidationError

        message = str(exc)
        if isinstance(exc, ValidationError) and exc.title == "Settings":
            message = settings_error_message(exc)
        typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=1) from exc
    finally:
        if embedded is not None:
            embedded.stop()


@app.command("run")
def run_command(
    variant: Annotated[str, typer.Option(help="Arena variant.")] = "cliff-small",
    preset_name: Annotated[
        str, typer.Option("--preset", help=f"Sizes: one of {', '.join(PRESETS)}.")
    ] = "tiny",
    service: Annotated[
        str | None, typer.Option(help="URL of a running service (default: start an embedded one).")
    ] = None,
    token: Annotated[
        str | None,
        typer.Option(envvar="REQUEST3D_TOKEN", help="Admin API token for --service."),
    ] = None,
    work_dir: Annotated[
        Path | None,
        typer.Option(help="Folder for the state and report (reuse it to resume a run)."),
    ] = None,
    workers: Annotated[int, typer.Option(help="Job workers of the embedded service.")] = 1,
    name: Annotated[str, typer.Option(help="Prefix of the run's datasets and accounts.")] = "",
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override a pipeline setting (repeat the option), e.g. --set demonstrations=20;"
            " docs/pipeline.md lists them.",
        ),
    ] = None,
) -> None:
    """Run the whole ReQueST loop and its baselines; write the report."""
    from backend.pipeline.run import Pipeline

    # Every setting is parsed and checked (types, ranges, the job kinds' schemas) before
    # anything is created, here or on the service.
    try:
        config = preset(preset_name, variant, **_overrides(set_ or []))
    except ValueError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=2) from exc
    if service is not None and not token:
        typer.secho("error: --service needs --token (an admin's API token)", err=True, fg="red")
        raise typer.Exit(code=2)
    work = work_dir or Path(tempfile.mkdtemp(prefix=f"request3d-pipeline-{variant}-"))
    work.mkdir(parents=True, exist_ok=True)
    typer.echo(f"pipeline {variant} preset {preset_name}: work folder {work}")
    run_name = name or f"pipeline-{variant}-{preset_name}-{work.name}"[:48]
    started = time.monotonic()
    try:
        with _service(service, token, work / "service", workers, echo=True) as (url, key):
            assert key is not None
            pipeline = Pipeline(
                config, service_url=url, admin_token=key, work_dir=work, name=run_name
            )
            outcome = pipeline.run()
            run_info = {
                "name": run_name,
                "config": config.to_dict(),
                "command": shlex.join(["request3d", "pipeline", *sys.argv[2:]]),
                "machine": _machine(),
                # All sessions of the run (a resumed run adds to the time of the earlier ones).
                "seconds": pipeline.state.data.get("elapsed", 0.0) + time.monotonic() - started,
                "record": outcome["record"],
                "dynamics_checks": outcome.get("dynamics_checks", {}),
                "timings": pipeline.state.data.get("timings", {}),
            }
            report = pipeline.report(outcome, run_info, work / "report")
    finally:
        _add_elapsed(work, time.monotonic() - started)
    typer.echo(f"report: {report}")


@app.command("scaling")
def scaling_command(
    work_dir: Annotated[Path, typer.Option(help="Work folder of a finished `pipeline run`.")],
    service: Annotated[
        str | None,
        typer.Option(help="URL of the run's service (default: restart the embedded one)."),
    ] = None,
    token: Annotated[
        str | None, typer.Option(envvar="REQUEST3D_TOKEN", help="Admin API token for --service.")
    ] = None,
    workers: Annotated[int, typer.Option(help="Job workers of the embedded service.")] = 1,
    dynamics_fractions: Annotated[
        str | None, typer.Option(help="Comma-separated dataset fractions (default: per preset).")
    ] = None,
    sketch_fractions: Annotated[
        str | None, typer.Option(help="Comma-separated sketch fractions (default: per preset).")
    ] = None,
) -> None:
    """Dynamics test loss vs dataset size, agent performance vs fraction of sketches."""
    from backend.pipeline.config import PipelineConfig
    from backend.pipeline.run import STATE_FILE, Pipeline, PipelineState
    from backend.pipeline.scaling import DEFAULT_FRACTIONS, run_scaling

    state_path = work_dir / STATE_FILE
    if not state_path.exists():
        typer.secho(f"error: no pipeline run in {work_dir}", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=2)
    saved = PipelineState(state_path).data
    raw = dict(saved["config"])
    raw["baselines"] = tuple(raw["baselines"])
    config = PipelineConfig(**raw)
    defaults = DEFAULT_FRACTIONS[config.preset]

    def fractions(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
        if text is None:
            return tuple(default)
        values = tuple(float(x) for x in text.split(","))
        if not all(0 < v <= 1 for v in values):
            raise typer.BadParameter(f"fractions must be in (0, 1], got {text!r}")
        return values

    dyn = fractions(dynamics_fractions, defaults["dynamics"])
    sk = fractions(sketch_fractions, defaults["sketches"])
    if service is not None and not token:
        typer.secho("error: --service needs --token", fg=typer.colors.RED, err=True)
        raise typer.Exit(code=2)
    started = time.monotonic()
    with _service(service, token, work_dir / "service", workers) as (url, key):
        assert key is not None
        name = saved["accounts"]["operator"]["username"].removesuffix("-operator")
        pipeline = Pipeline(config, service_url=url, admin_token=key, work_dir=work_dir, name=name)
        pipeline.accounts()
        run_scaling(
            pipeline, dynamics_fractions=dyn, sketch_fractions=sk, out_dir=work_dir / "scaling"
        )
    typer.echo(
        f"scaling: {work_dir / 'scaling' / 'scaling.md'} ({time.monotonic() - started:.0f} s)"
    )
