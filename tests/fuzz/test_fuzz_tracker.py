"""Fuzzed NDI replies (TX text, BX binary, PHSR) and commands: ProtocolError/NdiError or a reply whose
every pose is rigid, finite and in metres, with a sane RMS error."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from fuzzhelp import fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.drivers.tracker import protocol as ndi
from spinemotion.errors import ProtocolError

SEEDS = fuzzing.seeds("tracker")
FIELD_CHARS = "+-0123456789ABCDEFaf MISNGDABLE\n"


@fuzz_settings(300)
@given(st.integers(0, 7), st.binary(max_size=300))
def test_tracker_random_bytes(kind: int, data: bytes) -> None:
    run("tracker", bytes([kind]) + data)


@fuzz_settings(600)
@given(mutated(SEEDS, keep_prefix=1), st.booleans())
def test_tracker_mutated_replies(data: bytes, fix_crc: bool) -> None:
    """Half of the mutations get their CRCs recomputed so that they reach the reply parsers."""
    run("tracker", bytes([data[0] % 4 + 4 * fix_crc]) + data[1:])


@fuzz_settings(300)
@given(st.lists(st.text(FIELD_CHARS, max_size=80), min_size=1, max_size=4), st.text(FIELD_CHARS, max_size=6))
def test_tx_records_of_any_text(records: list[str], status: str) -> None:
    text = f"{len(records):02X}" + "\n".join(records) + "\n" + status
    run("tracker", b"\4" + text.encode())


@fuzz_settings(300)
@given(st.lists(nasty_floats(), min_size=8, max_size=8), st.integers(0, 0xFFFFFFFF))
def test_bx_poses_of_any_float(values: list[float], port_status: int) -> None:
    with np.errstate(over="ignore"):
        f32 = np.asarray(values).astype(np.float32).tolist()
    tool = {"handle": "0A", "q_wxyz": f32[:4], "t_mm": f32[4:7], "rms_mm": f32[7],
            "port_status": port_status, "frame_number": 1}
    run("tracker", b"\1" + ndi.encode_bx([tool]))


def _bx(t_mm: list[float], rms_mm: float) -> bytes:
    tool = {"handle": "01", "q_wxyz": [1.0, 0.0, 0.0, 0.0], "t_mm": t_mm, "rms_mm": rms_mm,
            "port_status": 0x31, "frame_number": 5}
    return ndi.encode_bx([tool])[6:]


def test_regression_bx_non_finite_or_huge_translation_is_refused() -> None:
    """Bug: a BX pose with a NaN (or 1e27 mm) translation came out as a valid tool pose."""
    for t_mm in ([float("nan"), 0.0, 0.0], [1e30, 0.0, 0.0], [0.0, float("inf"), 0.0]):
        with pytest.raises(ProtocolError, match="translation"):
            ndi.parse_bx(_bx(t_mm, 0.1))
    assert ndi.parse_bx(_bx([100.0, -50.0, -1800.0], 0.1)).tools[0].T_O_T[2, 3] == pytest.approx(-1.8)


def test_regression_bx_bad_rms_error_is_refused() -> None:
    """Bug: a NaN or 1.3e8 mm RMS error passed as the pose's quality."""
    for rms_mm in (float("nan"), 131941392.0, -1.0):
        with pytest.raises(ProtocolError, match="RMS error"):
            ndi.parse_bx(_bx([0.0, 0.0, -1000.0], rms_mm))


def test_bx_header_fuzz_keeps_lengths_bounded() -> None:
    """A header's length is only trusted after its CRC; a wrong CRC never asks for a huge read."""
    head = ndi.BX_START + struct.pack("<H", 0xFFFF)
    with pytest.raises(ProtocolError, match="header CRC"):
        ndi.bx_header_length(head + b"\0\0")


def _signed(value: int, digits: int) -> str:
    return f"{'+' if value >= 0 else '-'}{abs(value):0{digits}d}"


@fuzz_settings(300)
@given(st.lists(st.integers(-99999, 99999), min_size=4, max_size=4),
       st.lists(st.integers(-999999, 999999), min_size=3, max_size=3), st.integers(-99999, 99999),
       st.integers(0, 0xFFFFFFFF))
def test_tx_records_of_any_number(q: list[int], t: list[int], err: int, port_status: int) -> None:
    record = ("01" + "".join(_signed(v, 5) for v in q) + "".join(_signed(v, 6) for v in t)
              + _signed(err, 5) + f"{port_status:08X}{7:08X}")
    run("tracker", b"\4" + f"01{record}\n0000".encode())


def test_regression_tx_negative_rms_error_is_refused() -> None:
    """Bug: TX's error field carries a sign, and a negative RMS error passed as a pose quality."""
    record = "01+10000+00000+00000+00000+001000-002000+150000-00050" + f"{0x31:08X}{5:08X}"
    with pytest.raises(ProtocolError, match="RMS error"):
        ndi.parse_tx(f"01{record}\n0000")


def test_regression_phsr_and_tx_fields_must_be_hex() -> None:
    """Bug (found by atheris): int(x, 16) takes signs and spaces, so the PHSR reply `01+0-01`
    gave a handle "+0" with status -1, and a TX count "+1" passed as 1."""
    with pytest.raises(ProtocolError, match=r"PHSR reply .* hex"):
        ndi.parse_phsr("01+0-01")
    with pytest.raises(ProtocolError, match="bad handle count"):
        ndi.parse_tx("+101DISABLED\n0000")
    with pytest.raises(ProtocolError, match="non-hex CRC"):
        ndi.decode_reply(b"OKAY A96\r")
    assert ndi.parse_phsr("0201031020A1") == [("01", 0x031), ("02", 0x0A1)]
