"""``python -m models ...`` (also under ``torchrun -m models ...``): the models CLI."""

from models.cli import main

main()
