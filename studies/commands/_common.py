"""Helpers shared by the subcommands: option types, output paths and plant options."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from plant import validation
from plant.errors import ConfigError

__all__ = [
    "add_executor_arguments",
    "add_plant_arguments",
    "check_sensor_options",
    "count",
    "dose_error",
    "finite",
    "fraction",
    "nonnegative",
    "plant_from_args",
    "positive",
    "relative_error",
    "seed",
    "std",
]


def _option_type(check: Callable[[str, object], object], parse: type, what: str):
    """An argparse ``type=`` that parses the text, then applies a :mod:`plant.validation` check.

    The check gets the name ``"value"``; argparse puts the option's name in front,
    so a rejection reads ``argument --seed: value must be an integer >= 0, got -1``.
    """

    def convert(text: str) -> object:
        try:
            value = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        try:
            return check("value", value)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = what
    return convert


#: Option types: the same checks as the dataclasses behind each option.
seed = _option_type(validation.check_seed, int, "an integer seed >= 0")
finite = _option_type(validation.check_finite, float, "a number")
positive = _option_type(validation.check_positive, float, "a number > 0")
nonnegative = _option_type(validation.check_nonnegative, float, "a number >= 0")
fraction = _option_type(validation.check_fraction, float, "a probability in [0, 1)")
std = _option_type(validation.check_std, float, "a standard deviation >= 0")
relative_error = _option_type(validation.check_relative_error, float, "a relative error > -1")


def count(minimum: int = 1, maximum: int | None = None):
    """An argparse ``type=`` for an integer in ``[minimum, maximum]``."""

    def check(name: str, value: object) -> int:
        return validation.check_count(name, value, minimum=minimum, maximum=maximum)

    return _option_type(check, int, "an integer")


def dose_error(text: str) -> float:
    """``--r-error``: the relative error of R_high, which must keep R_high below 1."""
    from plant.dose import CemParameters

    value = finite(text)
    try:
        CemParameters().with_errors(value)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("d_R", "value")) from None
    return value


def check_sensor_options(random: float, shift: float, noise: str) -> None:
    """The sensor's joint rule on ``--random`` and ``--shift`` (doses stay positive)."""
    validation.check_sensor_factors(random, shift, noise, names=("--random", "--shift"))


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Where Monte Carlo runs execute: ``--executor``, ``--workers``, ``--address``."""
    parser.add_argument(
        "--executor",
        choices=("local", "process", "ray"),
        default="process",
        help="where runs execute (default: process pool)",
    )
    parser.add_argument(
        "--workers",
        type=count(1, 1024),
        default=None,
        help="worker processes (default: all cores)",
    )
    parser.add_argument("--address", default=None, help="Ray cluster address (ray executor)")


def add_plant_arguments(parser: argparse.ArgumentParser) -> None:
    """Options that define the plant (tissue and mesh)."""
    g = parser.add_argument_group("plant")
    g.add_argument(
        "--dim", type=int, choices=(1, 2), default=2, help="FEM domain: 1D line or 2D (default)"
    )
    g.add_argument(
        "--cells-x",
        type=count(2, 5000),
        default=200,
        help="cells along the depth (default 200)",
    )
    g.add_argument(
        "--conductivity",
        type=positive,
        default=0.51,
        metavar="K",
        help="tissue conductivity k in W/m/C (default 0.51, brain)",
    )
    g.add_argument(
        "--perfusion",
        type=nonnegative,
        default=0.0,
        metavar="W",
        help="blood perfusion w_b in kg/m3/s (default 0)",
    )


def plant_from_args(args: argparse.Namespace, d_alpha: float = 0.0, d_R: float = 0.0):
    """Build a :class:`plant.PlantConfig` from the plant options."""
    import dataclasses

    from plant import BRAIN
    from plant.error_models import Diffusivity, DoseConstant, build_plant

    tissue = dataclasses.replace(
        BRAIN, k_W_per_m_C=args.conductivity, perfusion_kg_per_m3_s=args.perfusion
    )
    errors = (Diffusivity(d_alpha), DoseConstant(d_R))
    return build_plant(dim=args.dim, cells_x=args.cells_x, tissue=tissue, errors=errors)
