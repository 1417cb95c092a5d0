"""``necrotherm errors``: list the registered error models (built-in and plug-ins)."""

from __future__ import annotations

import argparse

HELP = "list the error models a study condition can apply, with one-line summaries"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This command has no options."""


def run(args: argparse.Namespace) -> int:
    """Print ``name  summary`` per error model, built-ins first."""
    from plant.error_models import ERROR_MODELS
    from studies.commands.list_estimators import print_summaries

    print_summaries(ERROR_MODELS.available())
    return 0
