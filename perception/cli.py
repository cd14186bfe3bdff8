"""Perception's commands: `bench perception`, `eval segmentation|compounding|flow`, `compound`."""

from __future__ import annotations

from pathlib import Path

import typer


def register(groups) -> None:
    @groups.bench.command("perception")
    def bench_perception(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        repeats: int = typer.Option(30, help="Timed runs per figure (median reported)."),
        threads: int = typer.Option(1, help="ONNX Runtime intra-op threads."),
    ) -> None:
        """Per-frame segmentation and flow times (256x256), compounding rate."""
        from spinemotion.benchio import emit
        from spinemotion.perception.bench import bench_perception as run

        emit(run(repeats=repeats, threads=threads), json_out)

    @groups.eval.command("segmentation")
    def eval_segmentation(
        json_out: Path | None = typer.Option(None, "--json"),
        frames: int = typer.Option(30, help="Frames per held-out anatomy."),
        figure: Path | None = typer.Option(None, help="Write an example PNG here."),
    ) -> None:
        """Dice and bone-surface distance of the U-Net and the classical fallback on held-out anatomy."""
        from spinemotion.benchio import emit
        from spinemotion.perception.evaluation import eval_segmentation as run

        emit(run(frames_per_anatomy=frames), json_out)
        if figure is not None:
            from spinemotion.perception.figures import segmentation_figure

            segmentation_figure(figure)

    @groups.eval.command("compounding")
    def eval_compounding(
        json_out: Path | None = typer.Option(None, "--json"),
        frames: int = typer.Option(120, help="Frames of the simulated sweep."),
        figure: Path | None = typer.Option(None, help="Write a PNG of the compounded cloud here."),
    ) -> None:
        """Distance of compounded points to the true bone surface, without and with realistic errors."""
        from spinemotion.benchio import emit
        from spinemotion.perception.evaluation import eval_compounding as run

        emit(run(frames=frames), json_out)
        if figure is not None:
            from spinemotion.perception.figures import compounding_figure

            compounding_figure(figure, frames=frames)

    @groups.eval.command("flow")
    def eval_flow(
        json_out: Path | None = typer.Option(None, "--json"),
        pairs: int = typer.Option(15, help="Frame pairs per held-out anatomy for the end-point error."),
        figure: Path | None = typer.Option(None, help="Write a PNG of one tracked bend here."),
        raft_model: Path | None = typer.Option(
            None, help="Score this RAFT ONNX instead of the committed one (same inputs and outputs)."
        ),
    ) -> None:
        """End-point error and integrated L1 displacement error over 2 s bends, RAFT-ONNX vs DIS."""
        from spinemotion.benchio import emit
        from spinemotion.config import PerceptionConfig
        from spinemotion.perception.evaluation import eval_flow as run

        emit(run(pairs_per_anatomy=pairs, config=PerceptionConfig(raft_model=raft_model)), json_out)
        if figure is not None:
            from spinemotion.perception.figures import tracking_figure

            tracking_figure(figure)

    @groups.eval.command("hold")
    def eval_hold(
        json_out: Path | None = typer.Option(None, "--json"),
        swings: int = typer.Option(6, help="Swings from neutral to the bend and back."),
        swing_s: float = typer.Option(6.0, help="Seconds per swing (the mock rig's hold: 6)."),
        fraction: float = typer.Option(0.6, help="How far each swing bends, of the maximal bend."),
        methods: str = typer.Option("dis", help="Flow methods, comma-separated: dis, raft."),
    ) -> None:
        """A long hold's drift: L1 tracked through repeated swings, with and without the tracker's anchor."""
        from spinemotion.benchio import emit
        from spinemotion.perception.evaluation import eval_hold as run

        chosen = tuple(m.strip() for m in methods.split(",") if m.strip())
        emit(run(swings=swings, swing_s=swing_s, max_fraction=fraction, methods=chosen), json_out)
