"""Control commands of the CLI: `spinemotion scan` (the scan protocol) and `spinemotion bench sweep`.

Heavy imports stay inside the commands so that `spinemotion --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path

import typer


def register(groups) -> None:
    @groups.root.command("scan")
    def scan(
        config: Path = typer.Option(None, "--config", "-c", help="Rig config YAML (default: the mock rig)."),
        out: Path | None = typer.Option(None, "--out", help="Results folder (default: scan.out_dir/<time>)."),
        launch: bool = typer.Option(False, "--launch", help="Start the config's nodes, stop them after."),
        mock_inputs: bool = typer.Option(True, "--mock-inputs/--no-mock-inputs",
                                         help="Mock rig without model/calibration files: make them first."),
        console: bool | None = typer.Option(None, "--console/--no-console",
                                            help="Operator keys on this terminal (default: when the scan "
                                                 "is attended and stdin is a terminal)."),
    ) -> None:
        """Runs the scan protocol: calibration check, model, sweeps at each bend, registration, tracking."""
        import json
        import sys
        import threading

        from spinemotion.control.mock_inputs import needs_mock_inputs, prepare_mock_inputs
        from spinemotion.control.protocol import run_scan
        from spinemotion.core_cli import config_or_default

        rig = config_or_default(config)
        if mock_inputs and needs_mock_inputs(rig):
            rig = prepare_mock_inputs(rig, Path("runs") / rig.rig / "mock_inputs")
            typer.echo(f"mock rig: model {rig.scan.model}, calibration in {rig.calibration.T_C_O.parent}",
                       err=True)
        launcher = None
        if launch:
            from spinemotion.launch import Launcher

            launcher = Launcher(rig, log_dir=Path("runs") / rig.rig / "logs")
            launcher.start()
            launcher.wait_until_up(120.0)
        finished = threading.Event()
        if console if console is not None else (not rig.scan.unattended and sys.stdin.isatty()):
            from spinemotion.control.operator_console import run_console

            echo = lambda text: typer.echo(text, err=True)  # noqa: E731
            threading.Thread(target=run_console, args=(rig, finished, sys.stdin, echo),
                             name="operator-console", daemon=True).start()
        try:
            summary = run_scan(rig, out_dir=out)
        finally:
            finished.set()
            if launcher is not None:
                launcher.stop()
        typer.echo(json.dumps(summary, indent=2, default=str))
        if summary["status"] != "done":
            raise typer.Exit(1)

    def operator_command(node: str, verb: str, reason: str, config: Path | None, timeout_s: float) -> None:
        from spinemotion.bus import Bus
        from spinemotion.control.operator_console import send_command
        from spinemotion.core_cli import config_or_default

        with Bus.from_config(config_or_default(config), "operator") as bus:
            answer = send_command(bus, node, verb, reason, timeout_s)
        typer.echo(f"{verb}: {answer}")
        if answer != "accepted":
            raise typer.Exit(1)

    @groups.root.command("scan-cmd")
    def scan_cmd(
        verb: str = typer.Argument(..., help="confirm, pause, resume or abort."),
        reason: str = typer.Option("", "--reason", help="Said in the protocol's log (abort: its message)."),
        config: Path = typer.Option(None, "--config", "-c", help="Rig config YAML (default: the mock rig)."),
    ) -> None:
        """Sends one operator command to a running scan (from a second terminal or an operator station)."""
        operator_command("scan", verb, reason, config, 5.0)

    @groups.root.command("robot-cmd")
    def robot_cmd(
        verb: str = typer.Argument(..., help="hold, retract, stop or reset (re-arm after a trip)."),
        reason: str = typer.Option("operator", "--reason", help="Logged by the robot node."),
        config: Path = typer.Option(None, "--config", "-c", help="Rig config YAML (default: the mock rig)."),
    ) -> None:
        """Sends one operator command to the robot node: hold still, retract, stop commanding, or reset."""
        operator_command("robot", verb, reason, config, 20.0)

    @groups.bench.command("sweep")
    def bench_sweep(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        anatomy: str = typer.Option("procedural", "--anatomy", help="Phantom: procedural or a folder."),
        seed: int = typer.Option(0, "--seed"),
        speed_mm_s: float = typer.Option(10.0, "--speed-mm-s", min=1.0, max=50.0, help="Sweep speed."),
        force_n: float = typer.Option(5.0, "--force", min=0.5, max=9.0, help="Target contact force, N."),
        stiffness: float = typer.Option(2000.0, "--stiffness", min=100.0, help="Gelatin stiffness, N/m."),
        friction: float = typer.Option(0.2, "--friction", min=0.0, max=1.0,
                                       help="Probe-gelatin friction (tangential N per normal N)."),
        period_ms: int = typer.Option(2, "--period-ms", min=1, max=10,
                                      help="FRI send period (the rig runs 1 ms; see docs/control)."),
        tilt_deg: float = typer.Option(0.0, "--tilt-deg", min=0.0, max=15.0,
                                       help="Plan the line descending into the gelatin by this angle."),
        plot: Path | None = typer.Option(None, "--plot", help="Write the force/deviation PNG here."),
        attempts: int = typer.Option(3, "--attempts", min=1, max=10,
                                     help="Fresh tries when the FRI overlay is lost (each one reported)."),
    ) -> None:
        """One force-controlled sweep L1 -> L5 over the phantom on the KUKA emulator, scored, as JSON."""
        from spinemotion.benchio import emit
        from spinemotion.control.bench import sweep_bench_attempts

        emit(sweep_bench_attempts(attempts, anatomy=anatomy, seed=seed, speed_m_s=speed_mm_s * 1e-3,
                                  force_n=force_n, stiffness=stiffness, plot=plot, friction=friction,
                                  period_s=period_ms * 1e-3, tilt_deg=tilt_deg), json_out)

    @groups.bench.command("faults")
    def bench_faults(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        long: bool = typer.Option(True, "--long/--short", help="Long faults and more cycles (default), "
                                                               "or the short versions tests/faults runs."),
        case: list[str] = typer.Option([], "--case", help="Only these cases or rigs (robot, robot_ft, "
                                                          "tracker, tracker_tcp, us, ft, launcher, link)."),
        repeats: int = typer.Option(3, "--repeats", min=1, max=20, help="Runs of each case (all must pass)."),
    ) -> None:
        """The fault matrix (docs/faults.md): every injected fault, its expected and observed outcome."""
        from spinemotion.benchio import emit
        from spinemotion.control.faults import bench_faults as run

        def progress(result: dict) -> None:
            mark = "pass" if result["pass"] else "FAIL " + "; ".join(result["failures"])
            typer.echo(f"{result['case']}: {result['expected']}: {mark} ({result['seconds']} s)", err=True)

        try:
            result = run(long=long, only=case or None, repeats=repeats, on_result=progress)
        except ValueError as err:
            raise typer.BadParameter(str(err)) from err
        emit(result, json_out)
        if result["failed"]:
            raise typer.Exit(1)
