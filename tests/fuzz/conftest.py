"""After the run: command-line findings, and the cases each fuzz test tried.

The case counts are printed in a long run (``make fuzz``) or with ``-v``; the default
suite keeps its output short.
"""

from __future__ import annotations

from tests.fuzz.cli_harness import FINDINGS, WARNINGS
from tests.fuzz.strategies import CASES, FUZZ_SECONDS


def pytest_terminal_summary(terminalreporter) -> None:
    """List the per-test case counters and the command-line findings after the run."""
    if FINDINGS:
        from tests.fuzz.test_cli_fuzz import is_known

        terminalreporter.section("command-line contract broken (distinct failures)")
        for signature, (finding, n) in sorted(FINDINGS.items()):
            known = " [known, awaiting a fix]" if is_known(signature) else ""
            terminalreporter.write_line(f"{n:>6} x {signature}{known}")
            terminalreporter.write_line(f"         argv: {list(finding.argv)!r}")
            terminalreporter.write_line(f"         last: {finding.last_line}")
    if WARNINGS:
        terminalreporter.section("warnings a command-line case raised (printed on stderr)")
        for key, (argv, n) in sorted(WARNINGS.items()):
            terminalreporter.write_line(f"{n:>6} x {key}")
            terminalreporter.write_line(f"         argv: {list(argv)!r}")
    if not CASES or not (FUZZ_SECONDS or terminalreporter.config.getoption("verbose") > 0):
        return
    mode = f"{FUZZ_SECONDS:g} s budget" if FUZZ_SECONDS else "default suite"
    terminalreporter.section(f"fuzz cases tried ({mode})")
    for name in sorted(CASES):
        terminalreporter.write_line(f"{CASES[name]:>9}  {name}")
    terminalreporter.write_line(f"{sum(CASES.values()):>9}  total")
