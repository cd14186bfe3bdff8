"""`spinemotion demo`: what `make demo` runs (control.demo), with a rich progress display and tables."""

from __future__ import annotations

from pathlib import Path

import typer


def register(groups) -> None:
    @groups.root.command("demo")
    def demo(
        out: Path = typer.Option(Path("runs/demo"), "--out", help="Output folder (report, results, MCAP)."),
        anatomy: str = typer.Option("procedural", "--anatomy",
                                    help="Folder of L*.ply/stl meshes (mm), or procedural."),
        seed: int = typer.Option(0, "--seed", help="Phantom seed."),
        directions: str = typer.Option("", "--directions", help="Comma list (default: the config's)."),
        tracking_s: float = typer.Option(20.0, "--tracking-s", help="Live-tracking duration, s."),
        config: Path = typer.Option(None, "--config", help="Base rig config (default: configs/mock.yaml)."),
        free_ports: bool = typer.Option(True, "--free-ports/--config-ports",
                                        help="Own free loopback ports (hub, devices), or the config's."),
    ) -> None:
        """Runs the whole protocol on the mock rig through the node graph; writes report.html."""
        import logging
        import signal
        import threading
        import time

        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from spinemotion.control.demo import DemoOptions, run_demo

        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
        console = Console()
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        opts = DemoOptions(out=out, anatomy=anatomy, seed=seed, tracking_duration_s=tracking_s,
                           base_config=config, free_ports=free_ports,
                           directions=[d.strip() for d in directions.split(",") if d.strip()] or None)
        console.print(f"[bold]spinemotion demo[/] -> {out}; watch it live from another terminal with "
                      f"[cyan]spinemotion monitor --config {out / 'rig.yaml'}[/]")
        started = time.monotonic()
        columns = (TextColumn("[bold]{task.fields[stage]:>9}"), BarColumn(),
                   TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
                   TextColumn("{task.description}"))
        with Progress(*columns, console=console) as bar:
            task = bar.add_task("", total=1.0, stage="start")

            def progress(stage: str, fraction: float, message: str) -> None:
                bar.update(task, completed=fraction, stage=stage, description=message[:80])

            run = run_demo(opts, progress, stop)
        print_summary(console, run.results, run.files, time.monotonic() - started)
        if run.results.get("scan", {}).get("status") != "done":
            raise typer.Exit(1)


    @groups.bench.command("pipeline")
    def bench_pipeline(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        config: Path | None = typer.Option(None, "--config",
                                           help="A running demo's rig.yaml: measure its live tracking. "
                                                "Without it: run a one-direction demo and measure it."),
        duration_s: float = typer.Option(20.0, "--duration", help="Seconds of live tracking measured."),
        out: Path = typer.Option(Path("runs/bench-pipeline"), "--out", help="Folder of the demo run."),
    ) -> None:
        """Frame (grabber stamp) -> vertebra poses published: latency p50/p95, tracking rate, drops."""
        from spinemotion.benchio import emit
        from spinemotion.config import load_config
        from spinemotion.control.demo import DemoOptions, measure_pipeline, run_demo

        if config is not None:
            figures = measure_pipeline(load_config(config), duration_s)
            result = {"source": f"running graph ({config})", **figures}
        else:
            run = run_demo(DemoOptions(out=out, directions=["left_lateral"], tracking_duration_s=duration_s,
                                       free_ports=True, rig="benchpipeline"))
            tracking = run.results.get("tracking", {})
            keys = ("frame_to_pose_latency_p50_ms", "frame_to_pose_latency_p95_ms",
                    "frame_to_pose_latency_max_ms", "tracking_hz", "dropped_frames", "poses_messages")
            result = {"source": f"demo run in {out} (live tracking, {duration_s:g} s)",
                      **{k: tracking.get(k) for k in keys}, "scan": run.results.get("scan", {}).get("status")}
        result["goal"] = "p95 <= 50 ms, tracking at the 30 Hz frame rate without drops"
        emit(result, json_out)


def print_summary(console, results: dict, files: dict, wall_s: float) -> None:
    from rich.table import Table

    from spinemotion.fusion.evaluation import PAPER

    for key, title in (("registration", "Registration error (mm): ours (paper, Table 1)"),
                       ("tracking", "Live-tracking error (mm): ours (paper, Table 2)")):
        result = results.get(key, {})
        if not result.get("per_vertebra") or not result.get("overall"):
            console.print(f"[red]{title}: not available ({result.get('error', 'no data')})")
            continue
        paper = PAPER[result["experiment"]]
        levels = list(result["per_vertebra"])
        table = Table(title=title)
        table.add_column("")
        for level in [*levels, "overall"]:
            table.add_column(level, justify="right")
        for stat in ("mean", "median"):
            cells = [f"{result['per_vertebra'][lv][stat + '_mm']:.2f} ({paper[stat][i]:.2f})"
                     if i < len(paper[stat]) else f"{result['per_vertebra'][lv][stat + '_mm']:.2f}"
                     for i, lv in enumerate(levels)]
            cells.append(f"{result['overall'][stat + '_mm']:.2f} ({paper['overall'][stat + '_mm']:.2f})")
            table.add_row(stat, *cells)
        console.print(table)
    tracking = results.get("tracking", {})
    if "tracking_hz" in tracking:
        console.print(f"live tracking: {tracking['tracking_hz']:.1f} Hz, frame->poses latency p50 "
                      f"{tracking['frame_to_pose_latency_p50_ms']:.1f} ms, p95 "
                      f"{tracking['frame_to_pose_latency_p95_ms']:.1f} ms, "
                      f"{tracking['dropped_frames']} frames dropped")
    scan = results.get("scan", {})
    console.print(f"scan: {scan.get('status')} ({scan.get('message')}); wall time {wall_s:.0f} s")
    for warning in scan.get("warnings") or []:
        console.print(f"[yellow]warning: {warning}")
    for name, path in files.items():
        console.print(f"{name}: {path}")
