"""CLI of the device drivers: `spinemotion bench devices`."""

from __future__ import annotations

from pathlib import Path

import typer


def register(groups) -> None:
    @groups.bench.command("devices")
    def bench_devices(
        json_out: Path = typer.Option(None, "--json", help="Also write the result here."),
        duration: float = typer.Option(10.0, "--duration", help="Seconds measured once every stream is up."),
        source: str = typer.Option("plane", "--source",
                                   help="Image source of the emulated US machine: plane (cheap) or bmode."),
    ) -> None:
        """Grabber fps and latency (MJPEG and OpenIGTLink), tracker and F/T rates, end to end."""
        from spinemotion.benchio import emit
        from spinemotion.drivers import devices_bench

        emit({"bench": "devices", **devices_bench.run(duration_s=duration, source=source)}, json_out)
