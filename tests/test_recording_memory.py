"""What the recorder keeps per chunk until the summary (issue 10: the soak's recorder grew 21 MB)."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import pytest
from mcap.reader import make_reader

from spinemotion import recording
from spinemotion.bus import RawSample
from spinemotion.recording import McapSink, read_recording

CHANNELS = 27      # as many as the soak's recording
CHUNK = 2048       # a chunk every ~20 messages: many chunks from few messages


def write_rounds(sink: McapSink, rounds: int, start: int = 0) -> None:
    """One 64-byte message on each channel per round, 1 ms apart."""
    for r in range(start, start + rounds):
        for c in range(CHANNELS):
            payload = (r * CHANNELS + c).to_bytes(8, "little") * 8
            sink.write(RawSample(f"spinemotion/t/n{c}/s", payload, None, 1_000_000_000 + r * 1_000_000))


def chunk_count(path: Path) -> int:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics is not None
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count
    return summary.statistics.chunk_count


def test_packed_chunk_indexes_write_the_same_file(tmp_path, monkeypatch):
    packed = McapSink(tmp_path / "packed.mcap", chunk_size=CHUNK)
    write_rounds(packed, 300)
    packed.close()
    monkeypatch.setattr(recording, "pack_chunk_indexes", lambda writer: False)
    plain = McapSink(tmp_path / "plain.mcap", chunk_size=CHUNK)
    write_rounds(plain, 300)
    plain.close()
    assert packed.path.read_bytes() == plain.path.read_bytes()
    assert chunk_count(packed.path) > 300
    with open(packed.path, "rb") as stream:  # the indexed reader seeks by the chunk indexes
        reader = make_reader(stream)
        indexed = [(m.log_time, m.data) for _, _, m in reader.iter_messages(log_time_order=True)]
    assert indexed == [(m.log_time_ns, m.data) for m in read_recording(packed.path)]
    assert len(indexed) == 300 * CHANNELS


def test_memory_kept_per_chunk_is_about_its_index_record(tmp_path):
    """mcap's own ChunkIndex objects keep ~2.2 kB per chunk of ~20 channels (measured here without
    the packing); the packed record ~300 bytes, ~350 with the buffer's slack."""
    sink = McapSink(tmp_path / "m.mcap", chunk_size=CHUNK)
    write_rounds(sink, 50)  # schemas, channels and the statistics' per-channel counts exist
    gc.collect()
    tracemalloc.start(1)
    try:
        before = tracemalloc.get_traced_memory()[0]
        write_rounds(sink, 1500, start=50)
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    sink.close()
    chunks = chunk_count(sink.path) * 1500 / 1550
    assert grown / chunks < 600, f"{grown / chunks:.0f} bytes kept per chunk"


BACKLOG_CHILD = """
import sys, threading, time
from pathlib import Path
from spinemotion import recording
from spinemotion.bus import Bus
from spinemotion.config import RigConfig, ZenohSettings
from spinemotion.memtrace import anon_bytes
from spinemotion.msgs import UsFrame

trim = sys.argv[3] == "trim"
if not trim:
    recording.release_freed_heap = lambda: False
config = RigConfig(rig=sys.argv[1], zenoh=ZenohSettings(hub=sys.argv[2]))
def frame(i):
    return UsFrame(stamp_ns=time.time_ns(), frame_counter=i, width=256, height=256,
                   data=bytes([i % 251]) * 65536)
with Bus.from_config(config, "recorder") as rec_bus, Bus.from_config(config, "src") as src:
    recorder = recording.Recorder(rec_bus, Path(sys.argv[4]), foxglove=False)
    pub = src.publisher("frame", UsFrame, node="us")
    time.sleep(0.4)
    for i in range(20):  # warm-up: the bus's and the writer's own buffers
        pub.put(frame(i)); time.sleep(0.01)
    time.sleep(1.0)
    before = anon_bytes()
    held, write = threading.Event(), recorder.sink.write
    recorder.sink.write = lambda sample, publish_ns=None: (held.wait(), write(sample, publish_ns))
    for i in range(150):  # ~10 MB waits for a writer starved of CPU
        pub.put(frame(i)); time.sleep(0.005)
    time.sleep(0.5)
    queued_mb = recorder.queued_bytes / 2**20
    held.set()
    deadline = time.monotonic() + 20
    while (recorder.queued_bytes or recorder.sink.messages < 170) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    print(queued_mb, (anon_bytes() - before) / 2**20, recorder.heap_trims, recorder.dropped)
    recorder.close()
"""


def backlog_growth(tmp_path: Path, trim: str) -> list[float]:
    import subprocess
    import sys
    import uuid

    from spinemotion.bus import free_port

    out = subprocess.run([sys.executable, "-c", BACKLOG_CHILD, f"t{uuid.uuid4().hex[:8]}",
                          f"tcp/127.0.0.1:{free_port()}", trim, str(tmp_path / f"{trim}.mcap")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    return [float(v) for v in out.stdout.split()]


def test_a_drained_backlog_is_handed_back_to_the_os(tmp_path):
    """A writer starved of CPU lets ~10 MB of frames wait; once it has written them, the recorder's
    RssAnon is back near where it was (glibc kept the freed pages: a soak's recorder grew 28.5 MB)."""
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("malloc_trim is glibc's")
    queued_mb, grown_mb, trims, dropped = backlog_growth(tmp_path, "trim")
    assert queued_mb > 8 and dropped == 0 and trims >= 1
    assert grown_mb < 0.45 * queued_mb, (queued_mb, grown_mb)  # measured 2.5 of 9.3 MB: the open chunk, Zenoh
    kept_mb = backlog_growth(tmp_path, "keep")[1]  # the same backlog without the trim: held
    assert kept_mb > 0.8 * queued_mb, (queued_mb, kept_mb)  # measured 12.6 MB
