"""Robot commands of the CLI: `spinemotion bench fri` (heavy imports stay inside the command)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(groups) -> None:
    @groups.bench.command("fri")
    def bench_fri(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        duration_s: float = typer.Option(60.0, "--duration", min=1.0, help="Measured seconds per period."),
        periods: str = typer.Option("1,2,5", "--periods", help="Send periods in ms, comma-separated."),
        priority: int = typer.Option(80, "--rt-priority", min=0, max=99,
                                     help="SCHED_FIFO priority of both loops when permitted; 0: none."),
        pin: bool = typer.Option(False, "--pin", help="Pin the emulator to CPU 0 and the client to CPU 1."),
    ) -> None:
        """FRI client and robot emulator in separate processes: reply latency and late cycles as JSON."""
        from spinemotion.benchio import emit
        from spinemotion.drivers.kuka.bench import run_bench

        try:
            periods_ms = tuple(int(p) for p in periods.split(","))
        except ValueError:
            raise typer.BadParameter(f"expected integers like 1,2,5, got {periods!r}") from None
        emit(run_bench(duration_s, periods_ms, priority, pin), json_out)

    @groups.eval.command("robot-force")
    def eval_robot_force(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        force_n: float = typer.Option(10.0, "--force", help="Known force on the probe, N."),
        priority: int = typer.Option(80, "--rt-priority", min=0, max=99,
                                     help="SCHED_FIFO priority of both loops when permitted; 0: none."),
    ) -> None:
        """Probe force estimated from external joint torques vs. a known force in the emulator (JSON)."""
        from spinemotion.benchio import emit
        from spinemotion.drivers.kuka.bench import run_force_eval

        emit(run_force_eval(force_n, priority=priority), json_out)
