"""Shared helpers of the training scripts: threads, time budget, checkpoints, ONNX export."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch


def setup(seed: int, threads: int) -> None:
    """Seeded and bounded: the training machine's cores are shared."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)


class Budget:
    """Stops a training loop after `minutes` of wall time or `max_steps`, whichever comes first."""

    def __init__(self, minutes: float, max_steps: int) -> None:
        self.deadline = time.monotonic() + 60.0 * minutes
        self.max_steps = max_steps
        self.start = time.monotonic()

    def done(self, step: int) -> bool:
        return step >= self.max_steps or time.monotonic() >= self.deadline

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.start


def export_onnx(
    model: torch.nn.Module,
    inputs: tuple[torch.Tensor, ...],
    path: Path,
    input_names: list[str],
    output_name: str,
    metadata: dict[str, str] | None = None,
) -> Path:
    """ONNX (opset 17) with dynamic height and width, through the TorchScript exporter, which gives
    plain static graphs that ONNX Runtime optimises well; `metadata` goes into the model's
    metadata_props (the runner reads e.g. the padding multiple from there)."""
    model.eval()
    axes = {name: {2: "height", 3: "width"} for name in [*input_names, output_name]}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model,
        inputs,
        str(path),
        dynamo=False,
        opset_version=17,
        input_names=input_names,
        output_names=[output_name],
        dynamic_axes=axes,
        do_constant_folding=True,
    )
    if metadata:
        import onnx

        proto = onnx.load(str(path))
        for key, value in metadata.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, str(value)
        onnx.save(proto, str(path))
    return path


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=str))


def load_init(model: torch.nn.Module, path: Path, prefix: str = "") -> int:
    """Starts from earlier weights: a torch state dict (.pt), or the initializers of an exported
    ONNX file (the TorchScript exporter keeps parameter names, with `prefix` for wrapped models).
    Returns how many tensors were loaded; shapes must match."""
    path = Path(path)
    if path.suffix == ".pt":
        state = torch.load(path, map_location="cpu")
    else:
        import onnx
        from onnx import numpy_helper

        graph = onnx.load(str(path)).graph
        state = {
            i.name[len(prefix) :]: torch.from_numpy(numpy_helper.to_array(i).copy())
            for i in graph.initializer
            if i.name.startswith(prefix)
        }
    own = model.state_dict()
    matched = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(matched, strict=False)
    return len(matched)
