"""The computational domain: a 2D rectangle (depth x height) or a 1D line.

The ablation surface is the edge x = 0. Readout happens on the horizontal
mid-line y = height / 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skfem import Basis, ElementLineP1, ElementTriP1, Mesh, MeshLine, MeshTri

from plant.errors import ConfigError

__all__ = ["BOUNDARIES", "Domain", "build_basis"]

#: Named boundaries of the domain. ``top`` and ``bottom`` exist in 2D only.
BOUNDARIES = ("surface", "deep", "top", "bottom")


@dataclass(frozen=True, slots=True, kw_only=True)
class Domain:
    """Geometry and mesh resolution.

    Parameters
    ----------
    depth_m
        Extent along x, away from the ablation surface (m). The paper: 20 mm.
    height_m
        Extent along y (m), 2D only. The paper: 4 mm.
    cells_x, cells_y
        Number of cells along x and y (2D: each rectangle is split into two
        P1 triangles). ``cells_y`` is ignored in 1D.
    dim
        1 for the line, 2 for the rectangle.
    """

    depth_m: float = 0.020
    height_m: float = 0.004
    cells_x: int = 200
    cells_y: int = 8
    dim: int = 2

    def __post_init__(self) -> None:
        if self.dim not in (1, 2):
            raise ConfigError(f"domain dim must be 1 or 2, got {self.dim}")
        if not (self.depth_m > 0 and self.height_m > 0):
            raise ConfigError("domain depth_m and height_m must be positive")
        if self.cells_x < 2 or (self.dim == 2 and self.cells_y < 1):
            raise ConfigError("domain needs cells_x >= 2 and cells_y >= 1")

    @property
    def n_nodes(self) -> int:
        """Number of mesh nodes (= P1 degrees of freedom)."""
        if self.dim == 1:
            return self.cells_x + 1
        return (self.cells_x + 1) * (self.cells_y + 1)

    def mesh(self) -> Mesh:
        """Build the scikit-fem mesh with named boundaries (see ``BOUNDARIES``)."""
        xs = np.linspace(0.0, self.depth_m, self.cells_x + 1)
        tol = 1e-12 * self.depth_m
        if self.dim == 1:
            mesh = MeshLine(xs)
            return mesh.with_boundaries(
                {
                    "surface": lambda x: np.abs(x[0]) < tol,
                    "deep": lambda x: np.abs(x[0] - self.depth_m) < tol,
                }
            )
        ys = np.linspace(0.0, self.height_m, self.cells_y + 1)
        mesh = MeshTri.init_tensor(xs, ys)
        return mesh.with_boundaries(
            {
                "surface": lambda x: np.abs(x[0]) < tol,
                "deep": lambda x: np.abs(x[0] - self.depth_m) < tol,
                "bottom": lambda x: np.abs(x[1]) < tol,
                "top": lambda x: np.abs(x[1] - self.height_m) < tol,
            }
        )

    def readout_points(self, depths_m: np.ndarray) -> np.ndarray:
        """Points on the mid-line at the given depths, shape (dim, D)."""
        depths = np.atleast_1d(np.asarray(depths_m, dtype=float))
        if np.any(depths < 0) or np.any(depths > self.depth_m):
            raise ConfigError(f"readout depths must lie in [0, {self.depth_m}] m, got {depths}")
        if self.dim == 1:
            return depths[None, :]
        return np.vstack([depths, np.full_like(depths, self.height_m / 2)])


def build_basis(domain: Domain) -> Basis:
    """P1 basis on the domain's mesh."""
    mesh = domain.mesh()
    element = ElementLineP1() if domain.dim == 1 else ElementTriP1()
    return Basis(mesh, element)
