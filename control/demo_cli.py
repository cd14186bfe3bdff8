"""`spinemotion demo`: what `make demo` runs (control.demo), with a rich progress display and tables."""

from __future__ import annotations

from pathlib import Path

import typer

BASE_CONFIG_HELP = ("Rig config the fresh graph runs with, as demo --config (default: configs/mock.yaml); "
                    "the source's own rig.yaml settings are not used.")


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
        import time

        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        from spinemotion.control.demo import DemoOptions, run_demo
        from spinemotion.node import stop_on_signals

        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
        console = Console()
        stop = stop_on_signals()  # Ctrl-C: set off the signal handler (spinemotion.node)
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
                                           help="A running demo's rig.yaml: measure its live tracking."),
        source: Path = typer.Option(Path("runs/demo"), "--source",
                                    help="A finished demo run (calibration, model, registration): live "
                                         "tracking through a fresh graph with them. Missing: a "
                                         "one-direction demo runs first."),
        duration_s: float = typer.Option(20.0, "--duration", help="Seconds of live tracking measured."),
        out: Path = typer.Option(Path("runs/bench-pipeline"), "--out", help="Folder of the run."),
        base_config: Path | None = typer.Option(None, "--base-config", help=BASE_CONFIG_HELP),
    ) -> None:
        """Frame (grabber stamp) -> vertebra poses published: latency p50/p95 per stage, rate, drops."""
        import os

        from spinemotion.benchio import emit
        from spinemotion.config import load_config
        from spinemotion.control.demo import DemoOptions, measure_pipeline, run_demo
        from spinemotion.control.live import LiveOptions, run_live
        from spinemotion.node import stop_on_signals

        load_before = os.getloadavg()
        stop = stop_on_signals()  # SIGINT/SIGTERM end the run and stop its graph; figures so far are kept
        if config is not None:
            figures = measure_pipeline(load_config(config), duration_s)
            result = {"source": f"running graph ({config})", **figures}
        elif (source / "rig.yaml").exists():
            opts = LiveOptions(source=source, base_config=base_config, out=out, duration_s=duration_s,
                               rig="benchpipeline", rss_period_s=2.0)
            live = run_live(opts, lambda msg: typer.echo(msg, err=True), stop)
            keep = ("frame_to_pose_latency_p50_ms", "frame_to_pose_latency_p95_ms",
                    "frame_to_pose_latency_p99_ms", "frame_to_pose_latency_max_ms", "tracking_hz",
                    "us_frame_hz", "frames", "poses",
                    "frames_not_tracked", "frames_not_tracked_fraction", "stages_ms", "stages_by_node_ms",
                    "counters", "accuracy",
                    "scan", "graph_stop_s", "exit_codes", "rss", "base_config", "speed_probe")
            result = {"source": f"live tracking through the node graph with {source}'s calibration, model "
                                f"and registration ({duration_s:g} s)", **{k: live.get(k) for k in keep}}
        else:
            run = run_demo(DemoOptions(out=out, base_config=base_config, directions=["left_lateral"],
                                       tracking_duration_s=duration_s, free_ports=True, rig="benchpipeline"),
                           stop=stop)
            tracking = run.results.get("tracking", {})
            keys = ("frame_to_pose_latency_p50_ms", "frame_to_pose_latency_p95_ms",
                    "frame_to_pose_latency_max_ms", "tracking_hz", "dropped_frames", "poses_messages")
            result = {"source": f"demo run in {out} (live tracking, {duration_s:g} s)",
                      **{k: tracking.get(k) for k in keys}, "scan": run.results.get("scan", {}).get("status")}
        result["goal"] = "p95 <= 50 ms, tracking at the 30 Hz frame rate without drops"
        hz = result.get("tracking_hz") or 0.0
        p95 = result.get("frame_to_pose_latency_p95_ms")
        result["goal_met"] = bool(p95 is not None and p95 <= 50.0 and hz >= 29.0
                                  and not result.get("frames_not_tracked"))
        result["load_average"] = {"before": [round(x, 2) for x in load_before],
                                  "after": [round(x, 2) for x in os.getloadavg()]}
        emit(result, json_out)
        scan = result.get("scan")
        if (scan.get("status") if isinstance(scan, dict) else scan) not in (None, "done"):
            raise typer.Exit(1)

    @groups.bench.command("soak")
    def bench_soak(
        minutes: float = typer.Option(30.0, "--minutes", help="Minutes of live tracking."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        source: Path = typer.Option(Path("runs/demo"), "--source",
                                    help="A finished demo run: its calibration, model and registration."),
        out: Path = typer.Option(Path("runs/soak"), "--out", help="Folder of the run (logs, MCAP)."),
        record: bool = typer.Option(True, "--record/--no-record", help="Run the recorder node, as the demo."),
        base_config: Path | None = typer.Option(None, "--base-config", help=BASE_CONFIG_HELP),
    ) -> None:
        """The demo's live tracking for N minutes: per-node memory growth, FRI late fraction, frame drops,
        latency p99 per minute. Goals: growth <= 20 MB per node, late fraction <= 0.001, no drops."""
        import os

        from spinemotion.benchio import emit
        from spinemotion.control.live import LiveOptions, run_live
        from spinemotion.node import stop_on_signals

        load_before = os.getloadavg()
        stop = stop_on_signals()  # SIGINT/SIGTERM end the soak and stop its graph; figures so far are kept
        period = min(10.0, max(1.0, minutes * 60.0 / 20.0))
        opts = LiveOptions(source=source, base_config=base_config, out=out, duration_s=minutes * 60.0,
                           rig="soak", record=record, rss_period_s=period)
        live = run_live(opts, lambda msg: typer.echo(msg, err=True), stop)
        growth = {n: r["growth_mb"] for n, r in live["rss"].items()}
        drops = {"grabber_lost": live["counters"]["us"]["us_dropped"],
                 "perception_skipped": live["counters"]["perception"]["skipped_frames"],
                 "fusion_skipped_motions": live["counters"]["fusion"]["skipped_motions"],
                 "frames_not_tracked": live["frames_not_tracked"]}
        # where frames go: rendered by the emulated US machine, sent on its stream, delivered by the grabber
        frames = {"source_rendered": live["counters"]["mock_us"]["rendered"],
                  "source_sent": live["counters"]["mock_us"]["sent"],
                  "grabber_delivered": live["counters"]["us"]["us_frames"],
                  # frame periods the emulated machine skipped, too far behind its clock to render them
                  "source_clock_skipped": live["counters"]["mock_us"]["clock_skipped"],
                  # frames it rendered that its video output skipped (its output thread held up too long)
                  "source_output_skipped": live["counters"]["mock_us"]["client_skipped"],
                  "window_s": live["window_s"]}
        result = {
            "minutes": minutes, "source": str(source), "base_config": live["base_config"],
            "memory": live["rss"], "memory_warmup_s": live["rss_warmup_s"],
            "speed_probe": live["speed_probe"],  # the machine's speed: runs compare at a similar figure
            "max_growth_mb": max(growth.values()) if growth else None,
            "max_anon_growth_mb": max((r["anon_growth_mb"] for r in live["rss"].values()), default=None),
            "fri_late_fraction": live["fri_late_fraction"], "fri_lost_fraction": live["fri_lost_fraction"],
            "fri": live["counters"]["robot"], "ft": live["counters"]["ft"], "drops": drops, "frames": frames,
            "recorder": {**live["counters"]["recorder"], "max_queued_kb": live["recorder_max_queued_kb"],
                         "heap_trims": live["recorder_heap_trims"]},
            "tracking_hz": live["tracking_hz"], "us_frame_hz": live["us_frame_hz"],
            "track_reanchors": live["counters"]["perception"]["track_reanchors"],  # the tracker's anchor
            "frame_to_pose_latency_p50_ms": live["frame_to_pose_latency_p50_ms"],
            "frame_to_pose_latency_p95_ms": live["frame_to_pose_latency_p95_ms"],
            "frame_to_pose_latency_p99_ms": live["frame_to_pose_latency_p99_ms"],
            "stages_by_node_ms": live["stages_by_node_ms"],
            "per_minute": live["per_minute"], "accuracy": live.get("accuracy"), "scan": live["scan"],
            "graph_stop_s": live["graph_stop_s"], "exit_codes": live["exit_codes"],
            "fri_rearms": sum("re-armed" in w for w in (live["scan"].get("warnings") or [])),
        }
        late = result["fri_late_fraction"]
        result["goals"] = {"memory_growth_mb_max": 20.0, "fri_late_fraction_max": 0.001, "frame_drops": 0}
        result["goals_met"] = {
            "memory": bool(growth) and max(growth.values()) <= 20.0,
            "fri_late": late is not None and late <= 0.001,
            "no_frame_drops": all(v == 0 for v in drops.values()),
            # the same without the grabber's judgement (MJPEG has no counter: it judges from arrival
            # times and cannot tell a frame lost on the way from one a starved emulator never made)
            "every_delivered_frame_tracked": all(drops[k] == 0 for k in (
                "perception_skipped", "fusion_skipped_motions", "frames_not_tracked")),
        }
        result["load_average"] = {"before": [round(x, 2) for x in load_before],
                                  "after": [round(x, 2) for x in os.getloadavg()]}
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
