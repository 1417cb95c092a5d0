"""Helpers shared by the subcommands: output paths and plant options."""

from __future__ import annotations

import argparse
from pathlib import Path

from plant.errors import DataError

__all__ = ["add_executor_arguments", "add_plant_arguments", "output_path", "plant_from_args"]


def output_path(path: str | Path) -> Path:
    """Create the parent directory of an output file if needed; one-line error otherwise."""
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create directory {out.parent}: {exc.strerror}") from None
    if out.is_dir():
        raise DataError(f"output path {out} is a directory")
    return out


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Where Monte Carlo runs execute: ``--executor``, ``--workers``, ``--address``."""
    parser.add_argument(
        "--executor",
        choices=("local", "process", "ray"),
        default="process",
        help="where runs execute (default: process pool)",
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: all cores)"
    )
    parser.add_argument("--address", default=None, help="Ray cluster address (ray executor)")


def add_plant_arguments(parser: argparse.ArgumentParser) -> None:
    """Options that define the plant (tissue and mesh)."""
    g = parser.add_argument_group("plant")
    g.add_argument(
        "--dim", type=int, choices=(1, 2), default=2, help="FEM domain: 1D line or 2D (default)"
    )
    g.add_argument("--cells-x", type=int, default=200, help="cells along the depth (default 200)")
    g.add_argument(
        "--conductivity",
        type=float,
        default=0.51,
        metavar="K",
        help="tissue conductivity k in W/m/C (default 0.51, brain)",
    )
    g.add_argument(
        "--perfusion",
        type=float,
        default=0.0,
        metavar="W",
        help="blood perfusion w_b in kg/m3/s (default 0)",
    )


def plant_from_args(args: argparse.Namespace, d_alpha: float = 0.0, d_R: float = 0.0):
    """Build a :class:`plant.PlantConfig` from the plant options."""
    import dataclasses

    from plant import BRAIN, CemParameters, Domain, PlantConfig

    tissue = dataclasses.replace(
        BRAIN, k_W_per_m_C=args.conductivity, perfusion_kg_per_m3_s=args.perfusion
    ).with_errors(d_alpha)
    return PlantConfig(
        domain=Domain(dim=args.dim, cells_x=args.cells_x),
        tissue=tissue,
        cem=CemParameters().with_errors(d_R),
    )
