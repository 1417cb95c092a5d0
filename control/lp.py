"""Small dense linear programs, solved with HiGHS through its own Python binding.

The MPC's SLP solves an LP of a few variables and rows per iteration, a dozen per
decision. ``scipy.optimize.linprog(method="highs")`` runs the same solver but checks
and converts its arguments on every call: 1.4 ms per LP of 7 variables and 9 rows
on this machine, against 0.2 ms through ``highspy`` with one reused ``Highs``
object (measured, same solutions).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["DenseLP"]

FloatArray = NDArray[np.float64]


class DenseLP:
    """``min c.x`` subject to ``A x <= b`` and ``lo <= x <= hi`` (``hi`` may be ``inf``).

    One solver instance, reused from solve to solve (not shared between threads;
    a copy made by pickling starts a fresh one).
    """

    def __init__(self) -> None:
        self._highs: Any = None

    def __getstate__(self) -> dict[str, Any]:
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._highs = None

    def solve(
        self, c: FloatArray, A: FloatArray, b: FloatArray, lo: FloatArray, hi: FloatArray
    ) -> FloatArray | None:
        """The optimal ``x``, or None when HiGHS reports anything but an optimum."""
        import highspy

        if self._highs is None:
            self._highs = highspy.Highs()
            self._highs.setOptionValue("output_flag", False)
            # a few variables and rows: presolve costs more than it saves (0.22 against
            # 0.16 ms per LP of 7 variables and 9 rows, measured, same solutions)
            self._highs.setOptionValue("presolve", "off")
        h = self._highs
        rows, cols = A.shape
        inf = highspy.kHighsInf
        lp = highspy.HighsLp()
        lp.num_col_ = cols
        lp.num_row_ = rows
        lp.col_cost_ = np.asarray(c, dtype=np.float64)
        lp.col_lower_ = np.asarray(lo, dtype=np.float64)
        lp.col_upper_ = np.where(np.isfinite(hi), hi, inf).astype(np.float64)
        lp.row_lower_ = np.full(rows, -inf)
        lp.row_upper_ = np.asarray(b, dtype=np.float64)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
        lp.a_matrix_.start_ = np.arange(0, rows * cols + 1, cols, dtype=np.int32)
        lp.a_matrix_.index_ = np.tile(np.arange(cols, dtype=np.int32), rows)
        lp.a_matrix_.value_ = np.ascontiguousarray(A, dtype=np.float64).ravel()
        h.clearModel()
        h.passModel(lp)
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return None
        return np.array(h.getSolution().col_value, dtype=np.float64)
