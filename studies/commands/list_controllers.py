"""``necrotherm controllers``: list the registered controllers (built-in and plug-ins)."""

from __future__ import annotations

import argparse

HELP = "list the registered controllers with one-line summaries"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """This command has no options."""


def run(args: argparse.Namespace) -> int:
    """Print ``name  summary`` per controller, built-ins first."""
    from control import CONTROLLERS
    from studies.commands.list_estimators import print_summaries

    print_summaries(CONTROLLERS.available())
    return 0
