"""Validations of a net during training, in a thread of their own beside the training.

A validation rolls the validation episodes out five times (torch, no gradients); on
two cores it costs the training nothing when it runs beside the next epoch. Each
validation evaluates a copy of the net taken when it was asked for, so what it
measures is the net of that epoch, whatever the training does meanwhile.
"""

from __future__ import annotations

import copy
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from torch import nn

__all__ = ["ValidationQueue"]


class ValidationQueue:
    """Validations run one after another in a background thread, taken in order.

    The record is what a loop validating in line would produce: the history in the
    order asked, the best net the earliest with the lowest score, and the count of
    validations since the best (for patience).

    Parameters
    ----------
    evaluate
        The figures of a net (an :class:`~nss.model.NSSNet`), with a ``score``
        (lower is better).
    t_start
        ``time.perf_counter()`` at the start of the training (for ``elapsed_s``).

    Examples
    --------
    >>> import torch
    >>> net = torch.nn.Linear(2, 1)
    >>> with ValidationQueue(lambda n: {"score": 1.0}, 0.0) as q:
    ...     q.submit(net, "init", 0, float("nan"))
    ...     figures = q.collect(wait=True)
    >>> figures["score"], q.best_score, len(q.history)
    (1.0, 1.0, 1)
    """

    def __init__(self, evaluate: Callable[[nn.Module], dict[str, float]], t_start: float) -> None:
        self._evaluate = evaluate
        self._t_start = t_start
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="nss-validation")
        self._pending: deque[Future[tuple[dict[str, Any], dict[str, float], nn.Module]]] = deque()
        #: One row per validation taken: phase, epoch, training loss, figures, elapsed_s.
        self.history: list[dict[str, float]] = []
        self.best_score = math.inf
        self.best_state: dict[str, Any] | None = None
        self.best_figures: dict[str, float] | None = None
        self.since_best = 0
        #: The figures of the latest validation taken.
        self.latest: dict[str, float] | None = None

    def __enter__(self) -> ValidationQueue:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def submit(self, net: nn.Module, phase: str, epoch: int, loss: float) -> None:
        """Validate ``net`` as it is now (a copy), after the validations already asked for."""
        snapshot = copy.deepcopy(net)
        row = {"phase_rollout": float(phase == "rollout"), "epoch": epoch, "loss": loss}
        self._pending.append(self._pool.submit(self._run, snapshot, row))

    def _run(
        self, net: nn.Module, row: dict[str, Any]
    ) -> tuple[dict[str, Any], dict[str, float], nn.Module]:
        figures = self._evaluate(net)
        return {**row, **figures, "elapsed_s": time.perf_counter() - self._t_start}, figures, net

    def collect(self, wait: bool = False) -> dict[str, float] | None:
        """Take the validations that have finished, in order (with ``wait``, all of them).

        Returns the figures of the latest one taken, or None if none was. A validation
        that raised raises here.
        """
        latest = None
        while self._pending and (wait or self._pending[0].done()):
            row, figures, net = self._pending.popleft().result()
            self.history.append(row)
            if figures["score"] < self.best_score:
                self.best_score = figures["score"]
                self.best_state = net.state_dict()  # the snapshot is ours alone
                self.best_figures = figures
                self.since_best = 0
            else:
                self.since_best += 1
            self.latest = latest = figures
        return latest

    def close(self) -> None:
        """Stop the thread (after the validation in progress; the others are dropped)."""
        for fut in self._pending:
            fut.cancel()
        self._pool.shutdown(wait=True)
