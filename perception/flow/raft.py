"""RAFT optical flow through ONNX Runtime: the project's RAFT-small, or any RAFT ONNX of the same face.

Model contract (perception/models/raft/MODEL_CARD.md): two float32 inputs (N, C, H, W) with pixel
values 0-255 (RAFT normalises inside), C = 1 or 3 (a grey frame is repeated for C = 3); the first
output is the final flow (N, 2, H, W) in pixels, x then y. Inputs are named by the model; the first
two are taken in order. Frames of any size are padded (edge replication, centred, as RAFT's
InputPadder) to a multiple of 8, or of the model's `pad_multiple` metadata entry, and the flow is
cropped back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinemotion.errors import DeviceInitError
from spinemotion.perception.flow.base import check_pair
from spinemotion.perception.onnx_runtime import MODELS_DIR, crop, open_session, pad_to_multiple

DEFAULT_MODEL = MODELS_DIR / "raft" / "raft_small_us.onnx"
MULTIPLE = 8  # RAFT's 1/8 features; a model may ask for more in its `pad_multiple` metadata


class RaftFlow:
    method = "raft"

    def __init__(self, model_path: Path | None = None, threads: int = 1) -> None:
        self.model_path = Path(model_path or DEFAULT_MODEL)
        self.session = open_session(self.model_path, threads)
        inputs = self.session.get_inputs()
        if len(inputs) < 2:
            raise DeviceInitError(
                f"{self.model_path}: a RAFT model takes two images, this one has {len(inputs)} input(s)"
            )
        self._names = [inputs[0].name, inputs[1].name]
        channels = inputs[0].shape[1]
        self.channels = channels if isinstance(channels, int) else 1
        if self.channels not in (1, 3):
            raise DeviceInitError(f"{self.model_path}: expected 1 or 3 input channels, got {channels}")
        self._output = self.session.get_outputs()[0].name
        meta = self.session.get_modelmeta().custom_metadata_map
        try:
            self.multiple = int(meta.get("pad_multiple", MULTIPLE))
        except ValueError as err:
            raise DeviceInitError(
                f"{self.model_path}: metadata pad_multiple must be an integer, got {meta['pad_multiple']!r}"
            ) from err
        if self.multiple < 1 or self.multiple % MULTIPLE:
            raise DeviceInitError(
                f"{self.model_path}: metadata pad_multiple must be a positive multiple of {MULTIPLE}, "
                f"got {self.multiple}"
            )

    def _tensor(self, image: np.ndarray) -> np.ndarray:
        x = np.repeat(image.astype(np.float32)[None, None], self.channels, axis=1)
        return pad_to_multiple(x, self.multiple)[0]

    def flow(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        check_pair(previous, current)
        a, b = self._tensor(previous), self._tensor(current)
        _, pads = pad_to_multiple(previous, self.multiple)
        out = self.session.run([self._output], {self._names[0]: a, self._names[1]: b})[0]
        if out.ndim != 4 or out.shape[1] != 2:
            raise DeviceInitError(f"{self.model_path}: expected a (N, 2, H, W) flow, got shape {out.shape}")
        return np.ascontiguousarray(crop(out[0], pads).transpose(1, 2, 0), dtype=np.float32)
