"""What a finished study writes besides its tables: figures and the rerun recording."""

from __future__ import annotations

from typing import Any

__all__ = ["finish_study"]


def finish_study(results: Any, *, recording: bool = True) -> None:
    """Write ``figures/*.png`` and ``recording.rrd``, then re-render report.md with figures."""
    from studies.montecarlo import write_outputs

    if recording:
        from studies.figures import write_figures
        from studies.recording import write_recording

        write_figures(results)
        write_recording(results)
    write_outputs(results)
