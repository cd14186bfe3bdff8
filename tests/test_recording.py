"""MCAP recording: every channel with its schema, payloads byte-identical; replay keeps the timing."""

from __future__ import annotations

import time

import numpy as np
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from spinemotion.bus import Bus
from spinemotion.errors import SpinemotionError
from spinemotion.msgs import BendState, RobotState, UsFrame, Wrench
from spinemotion.recording import Recorder, read_recording, replay


def _publish_some(bus: Bus) -> dict[str, list[bytes]]:
    rng = np.random.default_rng(3)
    pubs = {
        "robot/state": bus.publisher("state", RobotState, node="robot"),
        "ft/wrench": bus.publisher("wrench", Wrench, node="ft"),
        "us/frame": bus.publisher("frame", UsFrame, node="us"),
    }
    time.sleep(0.4)
    sent: dict[str, list[bytes]] = {k: [] for k in pubs}
    for i in range(30):
        msgs = {
            "robot/state": RobotState(stamp_ns=time.time_ns(), sequence=i, joint_position=rng.normal(size=7)),
            "ft/wrench": Wrench(stamp_ns=time.time_ns(), device_counter=i, valid=True),
            "us/frame": UsFrame(stamp_ns=time.time_ns(), frame_counter=i, width=64, height=32,
                                data=rng.integers(0, 255, 64 * 32, dtype=np.uint8).tobytes()),
        }
        for stream, msg in msgs.items():
            pubs[stream].put(msg)
            sent[stream].append(msg.SerializeToString())
        time.sleep(0.005)
    time.sleep(0.4)
    return sent


def test_recording_round_trips_byte_identical_payloads_with_schemas(rig_config, tmp_path):
    out = tmp_path / "session.mcap"
    with Bus.from_config(rig_config, "recorder") as rec_bus, Bus.from_config(rig_config, "src") as src:
        recorder = Recorder(rec_bus, out)
        time.sleep(0.3)
        sent = _publish_some(src)
        recorder.close()
    # 90 bus messages, plus a Foxglove view of each frame (RawImage) and robot state (FrameTransforms)
    assert recorder.messages == 150 and recorder.dropped == 0 and recorder.view_errors == 0

    with open(out, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 150
        assert summary.chunk_indexes, "the file is chunked"
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        by_topic: dict[str, list[bytes]] = {}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append(message.data)
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            assert type(decoded).DESCRIPTOR.full_name == schema.name
    for stream, payloads in sent.items():
        assert by_topic[f"spinemotion/{rig_config.rig}/{stream}"] == payloads
    images = [RawImage.FromString(d) for d in by_topic["/foxglove/us/frame"]]
    assert len(images) == 30 and images[0].encoding == "mono8"
    assert images[5].data == UsFrame.FromString(sent["us/frame"][5]).data
    assert len(by_topic["/foxglove/robot/state"]) == 30


def test_replay_republishes_with_the_original_timing(rig_config, tmp_path):
    out = tmp_path / "bend.mcap"
    with Bus.from_config(rig_config, "recorder") as rec_bus, Bus.from_config(rig_config, "src") as src:
        recorder = Recorder(rec_bus, out)
        pub = src.publisher("bend", BendState, node="fusion")
        time.sleep(0.4)
        for i in range(10):
            pub.put(BendState(stamp_ns=time.time_ns(), s=0.1 * i))
            time.sleep(0.05)
        time.sleep(0.3)
        recorder.close()
    recorded = list(read_recording(out))
    assert len(recorded) == 10

    with Bus.from_config(rig_config, "replay") as player, Bus.from_config(rig_config, "listener") as listener:
        got, arrival = [], []

        def on_bend(msg):
            got.append(msg.SerializeToString())
            arrival.append(time.monotonic())

        listener.subscriber("fusion/bend", BendState, on_bend)
        time.sleep(0.4)
        assert replay(player, out, rate=2.0) == 10
        time.sleep(0.3)
    assert got == [m.data for m in recorded]
    span = arrival[-1] - arrival[0]
    assert span == pytest.approx(0.45 / 2.0, abs=0.1)  # nine 50 ms gaps at double speed


def test_reading_a_corrupt_file_names_it(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00garbage" * 10)
    with pytest.raises(SpinemotionError, match=r"bad\.mcap"):
        list(read_recording(bad))
    with pytest.raises(SpinemotionError, match="cannot open"):
        list(read_recording(tmp_path / "missing.mcap"))


def test_a_starved_writer_queues_no_more_than_its_byte_bound(rig_config, tmp_path):
    """The writer thread held (a recorder starved of CPU): samples beyond `max_queue_bytes` are dropped
    and counted, what was queued is written once the writer runs again, and health shows the depth."""
    import threading

    frame_bytes = UsFrame(stamp_ns=1, frame_counter=1, width=64, height=32, data=bytes(64 * 32)).ByteSize()
    with Bus.from_config(rig_config, "recorder") as rec_bus, Bus.from_config(rig_config, "src") as src:
        recorder = Recorder(rec_bus, tmp_path / "starved.mcap", max_queue_bytes=10 * frame_bytes)
        held, write = threading.Event(), recorder.sink.write
        recorder.sink.write = lambda sample, publish_ns=None: (held.wait(), write(sample, publish_ns))
        pub = src.publisher("frame", UsFrame, node="us")
        time.sleep(0.4)
        for i in range(30):
            pub.put(UsFrame(stamp_ns=time.time_ns(), frame_counter=i, width=64, height=32,
                            data=bytes(64 * 32)))
            time.sleep(0.005)
        time.sleep(0.3)
        counters = recorder.counters()
        assert recorder.max_queued_bytes <= 10 * frame_bytes and counters["queued"] >= 8
        assert counters["max_queued_kb"] == recorder.max_queued_bytes // 1024
        held.set()
        recorder.close()
    assert recorder.dropped == 30 - counters["queued"] - 1  # one more was with the writer when it stopped
    assert recorder.queued_bytes == 0
    # each frame written, and its Foxglove view
    assert message_count_of(tmp_path / "starved.mcap") == 2 * (30 - recorder.dropped)


def message_count_of(path) -> int:
    with open(path, "rb") as stream:
        return make_reader(stream).get_summary().statistics.message_count


def test_the_writer_wakes_for_batches_not_for_every_sample(rig_config, tmp_path):
    """A sample every 4 ms: the writer, asleep for WRITER_IDLE_S (20 ms) once the queue is empty,
    writes them in bursts of ~5. Woken for each sample (as before) it wrote ~100 bursts of one."""
    from spinemotion import recording

    with Bus.from_config(rig_config, "recorder") as rec_bus, Bus.from_config(rig_config, "src") as src:
        recorder = Recorder(rec_bus, tmp_path / "batched.mcap")
        written: list[int] = []
        write = recorder.sink.write
        recorder.sink.write = lambda sample, publish_ns=None: (written.append(time.monotonic_ns()),
                                                              write(sample, publish_ns))
        pub = src.publisher("wrench", Wrench, node="ft")
        time.sleep(0.4)
        for i in range(100):
            pub.put(Wrench(stamp_ns=time.time_ns(), device_counter=i, valid=True))
            time.sleep(0.004)
        time.sleep(0.1)
        recorder.close()
    assert recorder.messages == 100 and recorder.dropped == 0
    bursts = 1 + int(np.sum(np.diff(written) > 2_000_000))  # a new burst after a 2 ms pause
    assert bursts <= 100 * 0.004 / recording.WRITER_IDLE_S * 2, bursts
