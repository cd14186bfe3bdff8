"""Prints how many fuzz cases each parser got in this session (the figure the fuzz report quotes)."""

from __future__ import annotations

import fuzzhelp


def pytest_terminal_summary(terminalreporter) -> None:
    if fuzzhelp.CASES:
        counts = ", ".join(f"{name} {n}" for name, n in sorted(fuzzhelp.CASES.items()))
        terminalreporter.write_line(f"fuzz cases per parser: {counts} (total {sum(fuzzhelp.CASES.values())})")
