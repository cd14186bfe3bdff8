"""ONNX Runtime sessions for the perception models, created the same way everywhere.

Thread counts are set explicitly: the rig PC and CI share a couple of cores between many nodes, and
ONNX Runtime would otherwise spin one thread per core. A missing or broken model file fails here,
when the segmenter or flow estimator is built, with the path in the message.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinemotion.errors import DeviceInitError

MODELS_DIR = Path(__file__).resolve().parent / "models"


def open_session(path: Path, threads: int = 1):
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise DeviceInitError(f"{path}: ONNX model not found")
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own Fail/InvalidGraph types
        raise DeviceInitError(f"{path}: cannot load ONNX model: {err}") from err


def pad_to_multiple(image: np.ndarray, multiple: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Pads the last two axes by edge replication to a multiple of `multiple` (centred, as RAFT's
    InputPadder does); returns the padded array and (top, bottom, left, right) to crop it back."""
    h, w = image.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    pads = (ph // 2, ph - ph // 2, pw // 2, pw - pw // 2)
    if ph == 0 and pw == 0:
        return image, pads
    widths = [(0, 0)] * (image.ndim - 2) + [(pads[0], pads[1]), (pads[2], pads[3])]
    return np.pad(image, widths, mode="edge"), pads


def crop(array: np.ndarray, pads: tuple[int, int, int, int]) -> np.ndarray:
    top, bottom, left, right = pads
    h, w = array.shape[-2:]
    return array[..., top : h - bottom, left : w - right]
