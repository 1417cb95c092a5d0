"""Prints how many cases each fuzz test tried (``make fuzz`` reads it)."""

from __future__ import annotations

from tests.fuzz.strategies import CASES, FUZZ_SECONDS


def pytest_terminal_summary(terminalreporter) -> None:
    """List the per-test case counters after the run."""
    if not CASES:
        return
    mode = f"{FUZZ_SECONDS:g} s budget" if FUZZ_SECONDS else "default suite"
    terminalreporter.section(f"fuzz cases tried ({mode})")
    for name in sorted(CASES):
        terminalreporter.write_line(f"{CASES[name]:>9}  {name}")
    terminalreporter.write_line(f"{sum(CASES.values()):>9}  total")
