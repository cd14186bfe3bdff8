"""`spinemotion calibrate hand-eye | probe | temporal`: the operator's calibrations (docs/operator.md).

hand-eye moves the robot through the running node graph; probe and temporal read a recording of the
water-bath procedure. Each writes a calibration file (fusion.calibration.save_calibration) that the rig
config references, and prints its residuals as JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

CONFIG_HELP = "Rig config YAML (default: the mock rig)."


def register(groups) -> None:
    @groups.calibrate.command("hand-eye")
    def hand_eye_command(
        out: Path = typer.Option(..., "--out", help="File to write (T_O_R), e.g. calib/T_O_R.json."),
        config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
        poses: int = typer.Option(12, "--poses", min=4, max=40, help="Robot poses to visit."),
        max_tilt_deg: float = typer.Option(12.0, "--max-tilt-deg", min=3.0, max=25.0,
                                           help="Largest tilt about the probe tip."),
        marker: str = typer.Option("probe", "--marker", help="Tracker tool on the probe holder."),
        yes: bool = typer.Option(False, "--yes", help="Do not ask before the robot moves."),
    ) -> None:
        """Robot visits tilted poses around where it is; the tracker sees the probe marker; solves T_O_R."""
        import threading

        from spinemotion.bus import Bus
        from spinemotion.control.calibrate import calibrate_hand_eye
        from spinemotion.core_cli import config_or_default
        from spinemotion.fusion.calibration import save_calibration

        rig = config_or_default(config)
        if not yes:
            typer.confirm(f"The robot will visit {poses} poses tilted up to {max_tilt_deg:g} deg about the "
                          "probe tip and lifted 1-2 cm, then return. Workspace clear, probe off the phantom?",
                          abort=True)
        with Bus.from_config(rig, "calibrate") as bus:
            T_O_R, residuals = calibrate_hand_eye(bus, rig, poses, threading.Event(), marker=marker,
                                                  max_tilt_deg=max_tilt_deg)
        path = save_calibration(out, "hand-eye (robot_world, OpenCV)", residuals, T_O_R)
        typer.echo(json.dumps({"file": str(path), **residuals}, indent=2))
        typer.echo(f"set calibration.T_O_R: {path} in the rig config", err=True)

    @groups.calibrate.command("probe")
    def probe_command(
        recording: Path = typer.Argument(..., help="MCAP of the water-bath sweep (us/frame + robot/state)."),
        out: Path = typer.Option(..., "--out", help="File to write (T_F_U), e.g. calib/T_F_U.json."),
        config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
    ) -> None:
        """Single-wall probe calibration: the bath's flat bottom in every frame, tilts about several axes."""
        from spinemotion.control.robot_service import probe_calibration
        from spinemotion.core_cli import config_or_default
        from spinemotion.drivers.kuka.node import tool_transform
        from spinemotion.fusion.calibration import save_calibration
        from spinemotion.fusion.calibration_recording import probe_calibration_from_recording

        rig = config_or_default(config)
        guess = probe_calibration(rig, tool_transform(rig.robot.tool_xyz, rig.robot.tool_rpy))
        T_F_U, plane, report = probe_calibration_from_recording(recording, guess, rig.us.latency_s)
        report["plane_R"] = plane.tolist()
        path = save_calibration(out, "probe (single wall)", report, T_F_U)
        typer.echo(json.dumps({"file": str(path), **report}, indent=2))
        typer.echo(f"set calibration.T_F_U: {path} in the rig config", err=True)

    @groups.calibrate.command("temporal")
    def temporal_command(
        recording: Path = typer.Argument(..., help="MCAP of the up-and-down motion over the bath's bottom."),
        out: Path = typer.Option(..., "--out", help="File to write the latency to, e.g. calib/latency.json."),
        config: Path | None = typer.Option(None, "--config", "-c", help=CONFIG_HELP),
        max_lag_s: float = typer.Option(0.2, "--max-lag-s", min=0.01, max=2.0, help="Lags searched, +/-."),
    ) -> None:
        """The frame grabber's latency from the bottom's depth against the probe's height."""
        from spinemotion.control.robot_service import probe_calibration
        from spinemotion.core_cli import config_or_default
        from spinemotion.drivers.kuka.node import tool_transform
        from spinemotion.fusion.calibration import save_calibration
        from spinemotion.fusion.calibration_recording import temporal_calibration_from_recording

        rig = config_or_default(config)
        T_F_U = probe_calibration(rig, tool_transform(rig.robot.tool_xyz, rig.robot.tool_rpy))
        result = temporal_calibration_from_recording(recording, T_F_U, max_lag_s)
        path = save_calibration(out, "temporal (frame grabber latency)", result,
                                latency_s=result["latency_s"])
        typer.echo(json.dumps({"file": str(path), **result}, indent=2))
        typer.echo(f"set us.latency_s: {result['latency_s']:.4f} in the rig config", err=True)
