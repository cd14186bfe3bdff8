"""The fault matrix's short versions (the long ones: `spinemotion bench faults`). Prints each case's
expected and observed outcome at the end of the session, as the bench's JSON lists them."""

from __future__ import annotations

RESULTS: list[dict] = []


def pytest_terminal_summary(terminalreporter) -> None:
    if RESULTS:
        passed = sum(r["pass"] for r in RESULTS)
        terminalreporter.write_line(f"fault matrix: {passed}/{len(RESULTS)} cases as documented")
        for r in RESULTS:
            mark = "pass" if r["pass"] else "FAIL: " + "; ".join(r["failures"])
            terminalreporter.write_line(f"  {r['case']:<24} {r['expected']:<10} {mark} ({r['seconds']} s)")
