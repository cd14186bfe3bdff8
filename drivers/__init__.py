"""Device drivers: KUKA FRI + Sunrise, ultrasound frame grabber, NDI tracker, CAN force/torque sensor."""

# This folder is installed as `spinemotion.drivers` (see setup.py); importing it under its folder name
# would give a second copy of every module, with its own globals, so refuse that early.
if __name__ != "spinemotion.drivers":
    raise ImportError("import spinemotion.drivers, not drivers: "
                      "the layer folders are mapped into the spinemotion package")
