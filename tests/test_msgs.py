"""The committed protobuf code is current, and every message of the bus carries stamp_ns."""

from __future__ import annotations

import filecmp

from spinemotion import msgs
from spinemotion.protogen import MSGS_DIR, generate


def test_committed_generated_code_is_not_stale(tmp_path):
    generated = generate(tmp_path)
    assert generated, "protoc produced nothing"
    names = {p.name for p in generated}
    committed = {p.name for p in MSGS_DIR.glob("*_pb2.py*")}
    assert names == committed, f"generated {sorted(names)} but committed {sorted(committed)}"
    stale = [p.name for p in generated if not filecmp.cmp(p, MSGS_DIR / p.name, shallow=False)]
    assert not stale, f"run `make proto`: committed code differs for {stale}"


def test_every_own_message_has_stamp_ns():
    for name, cls in msgs.MESSAGE_TYPES.items():
        if name.startswith("spinemotion.msgs.") and name != "spinemotion.msgs.JointTarget":
            field = cls.DESCRIPTOR.fields_by_name.get("stamp_ns")
            assert field is not None, f"{name} has no stamp_ns"
            assert field.number == 1 and field.type == field.TYPE_UINT64, name


def test_every_stream_of_the_key_table_has_a_known_type():
    from spinemotion.keys import STREAMS

    for stream, schema in STREAMS.items():
        assert schema in msgs.MESSAGE_TYPES, stream
