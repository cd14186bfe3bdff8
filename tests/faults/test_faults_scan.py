"""The scan protocol's own steps under a fault: 20 % FRI loss mid-sweep ends the scan in a clear error
carrying the robot's trip; after the operator's reset and retract the same scan runs to the end."""

from __future__ import annotations

from faultcase import run_and_check

from spinemotion.control.fault_rigs import ScanRig
from spinemotion.control.faults_robot import scan_cases


def test_scan_protocol_under_fri_loss() -> None:
    (case,) = scan_cases()
    with ScanRig() as rig:
        run_and_check(case, rig)
