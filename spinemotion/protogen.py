"""Regenerates the committed protobuf code (`make proto`).

The generated `*_pb2.py` files are committed so that installing spinemotion needs no compiler;
tests/test_msgs.py regenerates into a temporary folder and fails when the committed copy is stale.
Needs the dev extra (grpcio-tools, which bundles protoc).
"""

from __future__ import annotations

import sys
from pathlib import Path

MSGS_DIR = Path(__file__).resolve().parent / "msgs"
REPO_ROOT = MSGS_DIR.parent.parent


def proto_files() -> list[Path]:
    return sorted(MSGS_DIR.glob("*.proto"))


def generate(out_dir: Path = REPO_ROOT) -> list[Path]:
    """Runs protoc on every .proto here; returns the generated files (under out_dir)."""
    import grpc_tools
    from grpc_tools import protoc  # dev-only dependency

    include = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "protoc",
        f"-I{REPO_ROOT}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        *(str(p.relative_to(REPO_ROOT)) for p in proto_files()),
    ]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed: " + " ".join(args))
    rel = MSGS_DIR.relative_to(REPO_ROOT)
    return sorted((out_dir / rel).glob("*_pb2.py*"))


if __name__ == "__main__":
    for path in generate():
        sys.stdout.write(f"{path}\n")
