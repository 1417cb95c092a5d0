"""Kill rate of the last ``mutmut run`` (``make mutation``), per module and overall.

Reads mutmut's result files (``mutants/<module>.py.meta``) and prints, for each
mutated module, killed / total and the surviving mutants, and then the same with the
mutants listed in ``equivalent.txt`` (beside this file) left out of the total.

``killed`` counts what mutmut counts as killed (a test failed) plus timeouts (the
mutant made a test hang, e.g. an endless loop) and crashes; ``survived`` counts every
other outcome, including mutants that no selected test calls.

Usage: ``python tests/mutation/report.py [--min PERCENT] [mutants-dir]``; with
``--min`` it exits 1 when the overall kill rate (killed / total) is below PERCENT.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# mutmut 3.10's exit codes (mutmut.stats.status_by_exit_code)
_KILLED = {1: "killed", 3: "killed", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout"}
_KILLED |= {36: "timeout", -11: "segfault", -9: "segfault"}
_NAMES = {0: "survived", 5: "no tests", 33: "no tests", 34: "skipped", None: "not checked"}

HERE = Path(__file__).resolve().parent


def load_equivalent(path: Path = HERE / "equivalent.txt") -> set[str]:
    """Mutant names judged equivalent: the first word of each non-comment line."""
    if not path.exists():
        return set()
    names = set()
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            names.add(line.split()[0])
    return names


def _diff(name: str, module: str) -> str:
    from mutmut.mutation.diff_apply import get_diff_for_mutant

    try:
        return get_diff_for_mutant(name, path=module)
    except Exception as exc:  # a stale mutants/ directory: say so, keep listing
        return f"    (no diff: {exc})"


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:5.1f} %" if b else "    - "


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mutants", nargs="?", default="mutants", type=Path)
    ap.add_argument("--min", type=float, default=None, help="fail below this kill rate (%%)")
    ap.add_argument("--quiet", action="store_true", help="do not list the survivors")
    ap.add_argument("--diffs", action="store_true", help="print each listed survivor's diff")
    args = ap.parse_args(argv)

    metas = sorted(args.mutants.rglob("*.py.meta"))
    if not metas:
        print(f"no mutmut results under {args.mutants}/: run `make mutation`", file=sys.stderr)
        return 2
    equivalent = load_equivalent()
    rows, survivors = [], []
    for meta in metas:
        module = meta.relative_to(args.mutants).as_posix().removesuffix(".meta")
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        if not codes:
            continue
        killed = sum(1 for c in codes.values() if c in _KILLED)
        lived = sorted(k for k, c in codes.items() if c not in _KILLED)
        n_eq = sum(1 for k in lived if k in equivalent)
        rows.append((module, killed, len(codes), n_eq))
        survivors += [
            (k, _NAMES.get(codes[k], f"exit {codes[k]}"), k in equivalent, module) for k in lived
        ]

    print()
    head = ("module", "killed", "total", "rate", "equiv", "rate ex. equiv")
    print(f"{head[0]:28} {head[1]:>7} {head[2]:>6} {head[3]:>8} {head[4]:>6} {head[5]:>15}")
    for module, killed, total, n_eq in rows:
        print(
            f"{module:28} {killed:7d} {total:6d} {_pct(killed, total):>8} {n_eq:6d}"
            f" {_pct(killed, total - n_eq):>15}"
        )
    K = sum(r[1] for r in rows)
    N = sum(r[2] for r in rows)
    E = sum(r[3] for r in rows)
    print(f"{'overall':28} {K:7d} {N:6d} {_pct(K, N):>8} {E:6d} {_pct(K, N - E):>15}")
    if not args.quiet:
        unexplained = [s for s in survivors if not s[2]]
        print(f"\n{len(survivors)} surviving, {len(unexplained)} not judged equivalent:")
        for name, status, _, module in unexplained:
            print(f"  {name}  ({status})")
            if args.diffs:
                print(_diff(name, module))
        if not args.diffs:
            print("(`mutmut show NAME` prints a mutant's diff; --diffs prints them all)")
    if args.min is not None and N and 100.0 * K / N < args.min:
        print(f"kill rate {100.0 * K / N:.1f} % is below {args.min:g} %", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
