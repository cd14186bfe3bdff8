"""`spinemotion bench recorder`: what the MCAP sink keeps per chunk over a soak's worth of traffic.

The soak's recorder grew 21 MB in 30 minutes (issue 10). This feeds `McapSink` the soak's message mix
in simulated time, as fast as it writes (no bus: its memory is the sink's), and reports RssAnon
growth after the first simulated minute, per simulated minute and per chunk.
"""

from __future__ import annotations

import gc
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from spinemotion import recording
from spinemotion.bus import RawSample
from spinemotion.memtrace import anon_bytes

# (stream, Hz, payload bytes): the 30-minute soak's counts (ft/wrench 1.5 M, sim/probe 454 k, sim/phantom
# 80 k, us/frame 38 k 256x256 images and their Foxglove views); the rest of its 27 channels at 10 Hz
SOAK_MIX = [("ft/wrench", 833, 80), ("sim/probe", 252, 150), ("sim/phantom", 44, 400),
            ("us/frame", 21, 65600), ("foxglove/us/frame", 21, 65650)] + [(f"misc/s{i}", 10, 120)
                                                                            for i in range(22)]
WARMUP_S = 60


def write_second(sink: recording.McapSink, second: int, blob: bytes, t0_ns: int) -> int:
    """One simulated second of SOAK_MIX (payloads cut from `blob`); returns messages written."""
    n = 0
    for ms in range(1000):
        stamp = t0_ns + (second * 1000 + ms) * 1_000_000
        for stream, hz, size in SOAK_MIX:
            if (ms * hz) // 1000 != ((ms + 1) * hz) // 1000:
                offset = (stamp // 997 + n * 4099) % (len(blob) - size)
                sink.write(RawSample(f"spinemotion/bench/{stream}", blob[offset:offset + size], None, stamp))
                n += 1
    return n


def chunk_count(path: Path) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    return summary.statistics.chunk_count if summary and summary.statistics else 0


def run(sim_s: int = 600, mcap_index: bool = False) -> dict[str, Any]:
    """Writes `sim_s` simulated seconds; `mcap_index` keeps mcap's own ChunkIndex objects (the old way)."""
    if sim_s <= WARMUP_S:
        raise ValueError(f"simulate more than {WARMUP_S} s")
    packer = recording.pack_chunk_indexes
    blob = os.urandom(1 << 20)  # incompressible: chunk counts depend on the uncompressed size only
    with tempfile.TemporaryDirectory() as folder:
        if mcap_index:
            recording.pack_chunk_indexes = lambda writer: False
        try:
            sink = recording.McapSink(Path(folder) / "bench.mcap")
        finally:
            recording.pack_chunk_indexes = packer
        t0_ns, messages, start = time.time_ns(), 0, time.perf_counter()
        for second in range(sim_s):
            messages += write_second(sink, second, blob, t0_ns)
            if second == WARMUP_S - 1:
                gc.collect()
                anon0 = anon_bytes()
        gc.collect()
        grown = anon_bytes() - anon0
        wall = time.perf_counter() - start
        sink.close()
        chunks = chunk_count(sink.path)
        file_mb = sink.path.stat().st_size / 2**20
    after_warmup = chunks * (sim_s - WARMUP_S) / sim_s
    return {"index": "mcap ChunkIndex objects" if mcap_index else "packed records", "sim_s": sim_s,
            "messages": messages, "chunks": chunks, "chunks_per_sim_s": round(chunks / sim_s, 2),
            "rss_anon_growth_mb": round(grown / 2**20, 2),
            "growth_mb_per_sim_min": round(grown / 2**20 / (sim_s - WARMUP_S) * 60, 3),
            "growth_bytes_per_chunk": round(grown / after_warmup) if after_warmup else None,
            "file_mb": round(file_mb), "messages_per_s": round(messages / wall)}
