"""What a lab has on disk before a scan, made for the mock rig: the neutral CBCT model and calibration.

On a real rig the operator acquires the neutral CBCT (its spine model comes from `spinemotion
cbct-model`) and has calibrated the chain beforehand (fusion.calibration writes the files). On the
mock rig `spinemotion scan` makes the same files once, when the config names none: the CBCT simulator
(mock_hw.cbct) scans the neutral phantom and the project's own extraction segments it, exactly as a
real volume would be; the calibration files hold the mock rig's true mounting (mock_hw.device_world,
noise-free: the calibration procedures themselves are the fusion layer's). Like the launcher starting
emulators, this is the one place the scan command reaches into mock_hw, and only on request.
"""

from __future__ import annotations

import logging
from pathlib import Path

from spinemotion.config import RigConfig

log = logging.getLogger(__name__)


def needs_mock_inputs(config: RigConfig) -> bool:
    """A mock rig (it runs the phantom emulator) whose config lacks the model or calibration files."""
    mock = any(spec.name == "mock_phantom" for spec in config.nodes)
    calibration = config.calibration
    missing = config.scan.model is None or None in (calibration.T_C_O, calibration.T_O_R, calibration.T_F_U)
    return mock and missing


def prepare_mock_inputs(config: RigConfig, folder: Path) -> RigConfig:
    """Writes (or reuses) the neutral CBCT model and calibration files; returns the config using them."""
    from spinemotion.control.robot_service import image_width_m
    from spinemotion.fusion.calibration import save_calibration
    from spinemotion.mock_hw.device_world import RigTruth, image_frame_in_flange

    folder = Path(folder)
    key = f"{Path(config.phantom.anatomy).name}-seed{config.phantom.seed}"
    model_dir, cbct_dir, calib_dir = (folder / key / name for name in ("model", "cbct", "calibration"))
    truth = RigTruth()
    T_C_O = _neutral_cbct(config, cbct_dir, model_dir, truth)
    files = {
        "T_C_O": save_calibration(calib_dir / "T_C_O.json", "mock CBCT intrinsic", {}, T_C_O),
        "T_O_R": save_calibration(calib_dir / "T_O_R.json", "mock rig truth (hand-eye)", {}, truth.T_O_R),
        "T_F_U": save_calibration(calib_dir / "T_F_U.json", "mock rig truth (probe)", {},
                                  image_frame_in_flange(image_width_m(config))),
    }
    updated = config.model_copy(deep=True)
    for name, path in files.items():
        setattr(updated.calibration, name, path.resolve())
    updated.scan.model = model_dir.resolve()
    updated.source = config.source
    return updated


def _neutral_cbct(config: RigConfig, cbct_dir: Path, model_dir: Path, truth: object):
    """The simulated neutral scan (cached) and its extracted model; returns the scan's T_C_O."""
    import json

    import numpy as np

    from spinemotion.fusion.cbct_model import extract_model
    from spinemotion.fusion.spine_model import save_model
    from spinemotion.mock_hw import cbct
    from spinemotion.mock_hw.phantom import phantom_from_config

    meta = cbct_dir / "cbct.json"
    if not meta.exists():
        log.info("mock rig: simulating the neutral CBCT of the %s phantom (seed %d)", config.phantom.anatomy,
                 config.phantom.seed)
        phantom = phantom_from_config(config.phantom)
        T_O_P = truth.T_O_R @ phantom.T_R_P  # type: ignore[attr-defined]
        cbct.simulate(phantom, phantom.neutral(), T_O_P=T_O_P, state={"direction": "neutral"}).write(cbct_dir)
    if not (model_dir / "frames.json").exists():
        log.info("mock rig: extracting the neutral spine model from %s", cbct_dir)
        model, report = extract_model(cbct_dir / "cbct.nii.gz")
        save_model(model, model_dir, extra={"extraction": report, "volume": str(cbct_dir / "cbct.nii.gz")})
    return np.asarray(json.loads(meta.read_text())["T_C_O"], dtype=float)
