"""`request3d models ...`: command-line entry points of the learned models."""

import typer

app = typer.Typer(help="Inspect and train the dynamics and reward models.", no_args_is_help=True)
