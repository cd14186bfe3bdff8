"""`spinemotion sim preview|cbct` and `spinemotion bench sim`: the physics simulators from the shell."""

from __future__ import annotations

import json
from pathlib import Path

import typer

AnatomyOption = typer.Option(
    "procedural",
    "--anatomy",
    "-a",
    help="`procedural`, `procedural:L2-L5`, or a folder of L*.ply/stl/obj meshes (mm).",
)
SeedOption = typer.Option(0, "--seed", help="Anatomy variation (procedural) and per-trial bending draw.")
ConfigOption = typer.Option(
    None, "--config", "-c", help="Rig config; its `phantom` section overrides --anatomy/--seed."
)


def _phantom(anatomy: str, seed: int, config: Path | None):
    from spinemotion.mock_hw.phantom import Phantom, make_anatomy, phantom_from_config

    if config is not None:
        from spinemotion.config import load_config

        return phantom_from_config(load_config(config).phantom)
    return Phantom(make_anatomy(anatomy, seed=seed), seed=seed)


def register(groups) -> None:
    @groups.sim.command("preview")
    def sim_preview(
        out: Path = typer.Option(..., "--out", "-o", help="Folder for the PNGs."),
        anatomy: str = AnatomyOption,
        seed: int = SeedOption,
        config: Path | None = ConfigOption,
        cbct_spacing_mm: float = typer.Option(
            0.5, "--cbct-spacing-mm", help="CBCT voxel size for the slices."
        ),
        frames: int = typer.Option(6, "--frames", help="Transverse frames in the B-mode strip."),
    ) -> None:
        """Phantom renders (neutral + extremes), CBCT mid-slices and a B-mode sweep with labels."""
        from spinemotion.mock_hw import cbct
        from spinemotion.mock_hw.bmode import BModeSimulator
        from spinemotion.mock_hw.phantom import preview

        phantom = _phantom(anatomy, seed, config)
        out.mkdir(parents=True, exist_ok=True)
        written = [preview.phantom_views(phantom, out / "phantom_views.png")]
        volume = cbct.simulate(
            phantom, phantom.neutral(), spacing_m=cbct_spacing_mm * 1e-3, with_meshes=False
        )
        written.append(preview.cbct_slices(volume, out / "cbct_slices.png"))
        simulator = BModeSimulator(phantom, seed=seed)
        written.append(
            preview.bmode_sweep(simulator, phantom.neutral(), out / "bmode_sweep.png", frames=frames)
        )
        written.append(
            preview.bmode_sweep(
                simulator,
                phantom.pose_at("left_lateral", 1.0),
                out / "bmode_sweep_left_lateral.png",
                frames=frames,
            )
        )
        (out / "phantom.json").write_text(json.dumps(phantom.describe(), indent=2) + "\n")
        for path in written:
            typer.echo(str(path))

    @groups.sim.command("cbct")
    def sim_cbct(
        out: Path = typer.Option(..., "--out", "-o", help="Folder for the volume, labels, meshes and JSON."),
        anatomy: str = AnatomyOption,
        seed: int = SeedOption,
        config: Path | None = ConfigOption,
        direction: str = typer.Option(
            "neutral", "--direction", help="neutral, left_lateral, right_lateral, flexion"
        ),
        fraction: float = typer.Option(1.0, "--fraction", help="Of the maximal bend, -1..1."),
        spacing_mm: float = typer.Option(0.5, "--spacing-mm"),
    ) -> None:
        """Writes a simulated CBCT of one phantom state (NIfTI + NRRD, labels, GT meshes in mm, T_C_O)."""
        from spinemotion.mock_hw import cbct

        phantom = _phantom(anatomy, seed, config)
        fraction = 0.0 if direction == "neutral" else fraction
        volume = cbct.simulate(
            phantom,
            phantom.pose_at(direction, fraction),
            spacing_m=spacing_mm * 1e-3,
            state={"direction": direction, "fraction": fraction},
        )
        paths = volume.write(out)
        typer.echo(json.dumps({k: str(v) for k, v in paths.items()}, indent=2))

    @groups.bench.command("sim")
    def bench_sim(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        anatomy: str = AnatomyOption,
        seed: int = SeedOption,
        frames: int = typer.Option(200, "--frames", help="B-mode frames timed per size."),
        cbct_spacing_mm: float = typer.Option(0.5, "--cbct-spacing-mm"),
    ) -> None:
        """B-mode frames/s (256x256, 512x512) on one core and CBCT simulation seconds, as JSON."""
        from spinemotion.benchio import emit

        emit(run_bench(anatomy, seed, frames, cbct_spacing_mm * 1e-3), json_out)


    @groups.bench.command("emulators")
    def bench_emulators(
        json_out: Path | None = typer.Option(None, "--json", help="Also write the result here."),
        cycles: int = typer.Option(5000, "--cycles", help="KUKA cycles and F/T samples timed."),
        frames: int = typer.Option(60, "--frames", help="B-mode frames timed."),
        config: Path = typer.Option(Path("configs/mock.yaml"), "--config", help="The mock rig (US ROI)."),
    ) -> None:
        """CPU per cycle of the KUKA, F/T and US emulators, and their share of a core at the rig's rates."""
        from spinemotion.benchio import emit
        from spinemotion.mock_hw.emulator_bench import run_bench as run_emulator_bench

        emit(run_emulator_bench(cycles, frames, str(config)), json_out)


def run_bench(anatomy: str, seed: int, frames: int, cbct_spacing_m: float) -> dict:
    """Times the simulators on one CPU core (affinity pinned, OpenCV single-threaded)."""
    import os
    import time

    import cv2
    import numpy as np

    from spinemotion.mock_hw import cbct
    from spinemotion.mock_hw.bmode import BModeSimulator, ProbeParams, probe_pose
    from spinemotion.mock_hw.phantom import Phantom, make_anatomy

    pinned = hasattr(os, "sched_setaffinity")
    previous_affinity = os.sched_getaffinity(0) if pinned else None
    threads = cv2.getNumThreads()
    if pinned:
        os.sched_setaffinity(0, {min(previous_affinity)})
    cv2.setNumThreads(1)
    try:
        t0 = time.perf_counter()
        anatomy_obj = make_anatomy(anatomy, seed=seed)
        t_anatomy = time.perf_counter() - t0
        phantom = Phantom(anatomy_obj, seed=seed)
        t0 = time.perf_counter()
        phantom.fields()
        t_fields = time.perf_counter() - t0
        result: dict = {
            "anatomy": anatomy_obj.source,
            "levels": list(phantom.levels),
            "frames": frames,
            "one_core": pinned,
            "anatomy_seconds": round(t_anatomy, 3),
            "distance_fields_seconds": round(t_fields, 3),
        }
        # a sweep over the middle vertebrae while the spine bends, so every frame differs
        z = np.linspace(
            phantom.body_centres_P[phantom.levels[1]][2],
            phantom.body_centres_P[phantom.levels[-2]][2],
            frames,
        )
        for size in (256, 512):
            sim = BModeSimulator(phantom, ProbeParams(columns=size, rows=size), seed=seed)
            states = [phantom.pose_at("left_lateral", f) for f in np.linspace(0, 1, 8)]
            sim.render(probe_pose(phantom, float(z[0])), states[0])  # warm-up
            n = frames if size == 256 else max(frames // 4, 10)
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(n):
                sim.render(probe_pose(phantom, float(z[i * frames // n])), states[i % len(states)])
            elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
            result[f"bmode_fps_{size}"] = round(n / elapsed, 1)
            result[f"bmode_ms_per_frame_{size}"] = round(1e3 * elapsed / n, 2)
            # CPU time of this process on its one core: the rate when the core is not shared
            result[f"bmode_fps_{size}_cpu_time"] = round(n / max(cpu, 1e-9), 1)
        t0, c0 = time.perf_counter(), time.process_time()
        volume = cbct.simulate(
            phantom, phantom.pose_at("flexion", 1.0), spacing_m=cbct_spacing_m, with_meshes=False
        )
        result["cbct_seconds"] = round(time.perf_counter() - t0, 2)
        result["cbct_cpu_seconds"] = round(time.process_time() - c0, 2)
        result["cbct_shape"] = list(volume.hu.shape)
        result["cbct_spacing_mm"] = cbct_spacing_m * 1e3
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            volume.write(tmp)
            result["cbct_write_seconds"] = round(time.perf_counter() - t0, 2)
        result["load_average"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
        result["goals"] = {
            "bmode_fps_256_min": 60.0,
            "bmode_fps_256_met": result["bmode_fps_256"] >= 60.0,
            "bmode_fps_256_cpu_time_met": result["bmode_fps_256_cpu_time"] >= 60.0,
        }
        return result
    finally:
        cv2.setNumThreads(threads)
        if pinned:
            os.sched_setaffinity(0, previous_affinity)
