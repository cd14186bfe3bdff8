"""The bone U-Net, run by ONNX Runtime (trained by perception/training/train_unet.py).

Model contract: input `image` float32 (N, 1, H, W), pixel / 255; output `logits` float32 (N, 1, H, W),
bone-surface logit per pixel. H and W must be multiples of 16 (four poolings); frames are padded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinemotion.errors import DeviceInitError
from spinemotion.perception.onnx_runtime import MODELS_DIR, crop, open_session, pad_to_multiple
from spinemotion.perception.segmentation.base import BoneSegmentation, check_frame, clean_mask

DEFAULT_MODEL = MODELS_DIR / "unet" / "unet_bone.onnx"
MULTIPLE = 16


class UNetSegmenter:
    method = "unet"

    def __init__(
        self, model_path: Path | None = None, threshold: float = 0.5, threads: int = 1, min_area_px: int = 6
    ) -> None:
        self.model_path = Path(model_path or DEFAULT_MODEL)
        self.threshold = float(threshold)
        self.min_area_px = int(min_area_px)
        self.session = open_session(self.model_path, threads)
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) < 1:
            raise DeviceInitError(
                f"{self.model_path}: expected 1 input and 1 output, got {len(inputs)} and {len(outputs)}"
            )
        self._input = inputs[0].name
        self._output = outputs[0].name

    def probability(self, image: np.ndarray) -> np.ndarray:
        x = image.astype(np.float32)[None, None] / 255.0
        x, pads = pad_to_multiple(x, MULTIPLE)
        logits = self.session.run([self._output], {self._input: x})[0]
        logits = np.clip(logits[0, 0], -30.0, 30.0)  # float32 exp overflows beyond ~88
        return crop(1.0 / (1.0 + np.exp(-logits)), pads).astype(np.float32)

    def segment(self, image: np.ndarray, spacing_m: tuple[float, float] = (0.0, 0.0)) -> BoneSegmentation:
        """Spacing is unused: the network was trained at the rig's spacing (see the model card)."""
        image = check_frame(image)
        prob = self.probability(image)
        mask = clean_mask(prob > self.threshold, self.min_area_px)
        return BoneSegmentation(mask=mask, probability=prob, method=self.method)
