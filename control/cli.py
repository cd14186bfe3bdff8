"""Control commands of the CLI: `spinemotion scan` (the scan protocol) and `spinemotion bench sweep`.

Heavy imports stay inside the commands so that `spinemotion --help` stays fast.
"""

from __future__ import annotations

from pathlib import Path

import typer


def register(groups) -> None:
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
        period_ms: int = typer.Option(1, "--period-ms", min=1, max=10, help="FRI send period."),
        plot: Path | None = typer.Option(None, "--plot", help="Write the force/deviation PNG here."),
    ) -> None:
        """One force-controlled sweep L1 -> L5 over the phantom on the KUKA emulator, scored, as JSON."""
        from spinemotion.benchio import emit
        from spinemotion.control.bench import sweep_bench

        emit(sweep_bench(anatomy, seed, speed_mm_s * 1e-3, force_n, stiffness, plot, friction,
                         period_ms * 1e-3), json_out)
