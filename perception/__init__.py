"""Perception: bone segmentation, 3D compounding, optical flow."""

# This folder is installed as `spinemotion.perception` (see setup.py); importing it under its folder name
# would give a second copy of every module, with its own globals, so refuse that early.
if __name__ != "spinemotion.perception":
    raise ImportError(
        "import spinemotion.perception, not perception: "
        "the layer folders are mapped into the spinemotion package"
    )
