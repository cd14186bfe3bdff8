"""What the recorder keeps per chunk until the summary (issue 10: the soak's recorder grew 21 MB)."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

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
