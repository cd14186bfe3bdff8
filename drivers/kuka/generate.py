"""Regenerates the committed `fri_pb2.py` from `fri.proto` (run: python -m spinemotion.drivers.kuka.generate).

The generated module is committed so that a plain install needs no protoc; tests compare it with a
fresh generation and fail while it is stale.
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO = HERE / "fri.proto"


def generate(out_dir: Path = HERE) -> Path:
    """Runs grpc_tools' protoc on fri.proto into `out_dir`; returns the generated file's path."""
    from grpc_tools import protoc

    from spinemotion.errors import ConfigError

    code = protoc.main(["protoc", f"--proto_path={HERE}", f"--python_out={out_dir}", str(PROTO)])
    if code != 0:
        raise ConfigError(f"protoc failed on {PROTO} (exit {code})")
    return Path(out_dir) / "fri_pb2.py"


if __name__ == "__main__":
    generate()
