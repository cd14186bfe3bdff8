"""Shared pieces of the fuzz tests: bounded deterministic settings, byte mutations of valid seeds, and a
per-parser count of the cases run (printed at the end of the session by tests/fuzz/conftest.py)."""

from __future__ import annotations

from collections import Counter

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from spinemotion import fuzzing

CASES: Counter[str] = Counter()


def fuzz_settings(max_examples: int) -> settings:
    """Deterministic (derandomize) and bounded, so `make test` stays short and never flaky."""
    return settings(max_examples=max_examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


def run(parser: str, data: bytes) -> None:
    """One case through the parser's harness (spinemotion.fuzzing), counted."""
    CASES[parser] += 1
    fuzzing.HARNESSES[parser].target(data)


@st.composite
def mutated(draw: st.DrawFn, seeds: list[bytes], keep_prefix: int = 0) -> bytes:
    """A valid seed with a few byte-level edits: overwrite, bit flip, insert, delete, truncate, repeat.

    `keep_prefix` bytes (a harness's selector byte) stay as they are.
    """
    seed = draw(st.sampled_from(seeds))
    head, data = seed[:keep_prefix], bytearray(seed[keep_prefix:])
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.integers(0, 5))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == 0 and data:
            data[at] = draw(st.integers(0, 255))
        elif op == 1 and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == 2:
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == 3:
            del data[at:at + draw(st.integers(1, 16))]
        elif op == 4:
            del data[at:]
        else:
            data[at:at] = data[at:at + draw(st.integers(1, 64))] * draw(st.integers(1, 8))
    return head + bytes(data)


def nasty_floats() -> st.SearchStrategy[float]:
    """Floats a parser must not pass on silently: NaN, infinities, huge, tiny, and plain ones."""
    return st.one_of(st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 5e-324, 0.0]),
                     st.floats(allow_nan=True, allow_infinity=True))
