"""OpenCV's DIS optical flow (Kroeger et al. 2016): the fallback and the baseline RAFT is judged by."""

from __future__ import annotations

import cv2
import numpy as np

from spinemotion.perception.flow.base import check_pair

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class DisFlow:
    method = "dis"

    def __init__(self, preset: str = "medium", patch_stride: int | None = None) -> None:
        """`patch_stride` overrides the preset's (pixels between patches; None keeps the preset's)."""
        if preset not in PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; expected one of {list(PRESETS)}")
        self.preset = preset
        self._dis = cv2.DISOpticalFlow_create(PRESETS[preset])
        if patch_stride is not None:
            if not 1 <= patch_stride <= self._dis.getPatchSize():
                raise ValueError(f"DIS patch stride {patch_stride} outside 1..{self._dis.getPatchSize()} "
                                 f"(the {preset} preset's patch size)")
            self._dis.setPatchStride(int(patch_stride))
        self.patch_stride = self._dis.getPatchStride()

    def flow(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        check_pair(previous, current)
        return self._dis.calc(previous, current, None)
