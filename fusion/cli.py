"""Fusion's commands: `cbct-model`, `register`, `eval registration|motion`, `bench registration`."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from spinemotion.errors import ConfigError


def parse_seeds(text: str) -> list[int]:
    """`0,1,5` or `0-19` (inclusive) or a mix: `0-4,10`."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                seeds.extend(range(lo, hi + 1))
            elif part:
                seeds.append(int(part))
    except ValueError as err:
        raise ConfigError(f"--seeds {text!r}: expected numbers like 0,1,2 or a range 0-19") from err
    if not seeds:
        raise ConfigError("--seeds: no seed given")
    return seeds


def parse_list(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def load_params(path: Path | None):
    """Registration parameters: defaults in code, a YAML/JSON file overrides."""
    from spinemotion.fusion.registration import RegistrationParams

    if path is None:
        return RegistrationParams()
    import yaml
    from pydantic import ValidationError

    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
        return RegistrationParams.model_validate(data)
    except (OSError, yaml.YAMLError, ValidationError) as err:
        raise ConfigError(f"{path}: invalid registration parameters: {err}") from err


def _settings(
    anatomy: str,
    seeds: str,
    max_bend_deg: float | None,
    directions: str,
    noise: str,
    path: str,
    model_source: str = "mesh",
    **extra,
):
    from spinemotion.fusion.evaluation import EvalSettings

    return EvalSettings(
        anatomy=anatomy,
        seeds=parse_seeds(seeds),
        max_bend_deg=max_bend_deg,
        directions=parse_list(directions),
        model_source=model_source,
        noise=noise,
        path=path,
        **extra,
    )


def _configured_flow() -> str:
    from spinemotion.config import PerceptionConfig

    return PerceptionConfig().flow


ANATOMY = typer.Option(
    "procedural", "--anatomy", help="procedural (default) or a folder of L*.ply meshes (mm)"
)
SEEDS = typer.Option("0-4", "--seeds", help="seeds, e.g. 0,1,2 or 0-19")
MAX_BEND = typer.Option(
    None, "--max-bend-deg", help="maximal bend for every direction (default 20 lateral, 15 flexion)"
)
DIRECTIONS = typer.Option("left_lateral,right_lateral,flexion", "--directions")
NOISE = typer.Option("realistic", "--noise", help="none, realistic or harsh (DESIGN.md's table)")
PATH = typer.Option(
    "direct", "--path", help="direct (sampled surface) or e2e (B-mode, segmentation, compounding)"
)
SEGMENTER = typer.Option(
    "unet", "--segmenter", help="e2e path: unet (falls back to classical without a model)"
)
FLOW = typer.Option(
    None, "--flow", help="e2e motion: raft or dis (default: the perception config's, dis)"
)
MODEL_SOURCE = typer.Option(
    "mesh", "--model-source", help="mesh (the phantom's meshes) or cbct (simulated CBCT, extracted)"
)
JSON_OUT = typer.Option(None, "--json", help="also write the JSON result here")
SWEEP_FRAME_MM = typer.Option(
    1.0, "--sweep-frame-mm", help="e2e path: mm between the sweep's B-mode frames (frame count)"
)


def register(groups) -> None:
    @groups.root.command("cbct-model")
    def cbct_model_cmd(
        volume: Path = typer.Argument(..., help="CBCT volume: .nii/.nii.gz, .nrrd/.nhdr, or a DICOM folder"),
        out: Path = typer.Option(..., "--out", help="model folder to write (meshes in mm, frames.json)"),
        labels: Path | None = typer.Option(None, "--labels", help="label map (1 = top vertebra, ...) to use"),
        levels: str = typer.Option("", "--levels", help="names top to bottom, e.g. L1,L2,L3,L4,L5"),
        threshold_hu: float | None = typer.Option(None, "--threshold", help="bone threshold (default: Otsu)"),
    ) -> None:
        """Threshold bone, separate the vertebrae, extract each surface and its local frame."""
        from spinemotion.fusion.cbct_model import CbctModelParams, extract_model
        from spinemotion.fusion.spine_model import save_model

        params = CbctModelParams(threshold_hu=threshold_hu, level_names=parse_list(levels) or None)
        model, report = extract_model(volume, labels_path=labels, params=params)
        save_model(model, out, extra={"extraction": report})
        typer.echo(json.dumps({"out": str(out), "levels": list(model.levels), **report}, indent=2))

    @groups.root.command("register")
    def register_cmd(
        model_dir: Path = typer.Option(..., "--model", help="spine model folder (from cbct-model)"),
        us_cloud: Path = typer.Option(
            ..., "--us-cloud", help="labelled bone cloud in C (.ply in mm or .npz)"
        ),
        direction: str = typer.Option(..., "--direction", help="left_lateral, right_lateral or flexion"),
        out: Path = typer.Option(..., "--out", help="results JSON: poses, parameters, metrics"),
        params_file: Path | None = typer.Option(None, "--params", help="registration parameters (YAML)"),
    ) -> None:
        """Registers the neutral model to a sweep at maximal bending and fits the kinematic model."""
        from spinemotion.config import dump_config  # noqa: F401  (keeps the core config importable here)
        from spinemotion.fusion.cloud import load_cloud
        from spinemotion.fusion.instability import instability_report
        from spinemotion.fusion.registration import register as run_register
        from spinemotion.fusion.spine_model import load_model

        params = load_params(params_file)
        model = load_model(model_dir)
        result = run_register(model, load_cloud(us_cloud), direction, params)
        doc = {
            **result.as_dict(),
            "model": str(model_dir),
            "cloud": str(us_cloud),
            "instability": instability_report(model.T_C_L0, {direction: result.poses}),
            "params": params.model_dump(),
        }
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2) + "\n")
        typer.echo(
            json.dumps({"out": str(out), "timings_s": result.timings_s, "quality": doc["quality"]}, indent=2)
        )

    @groups.eval.command("registration")
    def eval_registration(
        anatomy: str = ANATOMY,
        seeds: str = SEEDS,
        max_bend_deg: float | None = MAX_BEND,
        directions: str = DIRECTIONS,
        noise: str = NOISE,
        path: str = PATH,
        model_source: str = MODEL_SOURCE,
        segmenter: str = SEGMENTER,
        sweep_frame_mm: float = SWEEP_FRAME_MM,
        figures: Path | None = typer.Option(None, "--figures", help="write a PNG per direction"),
        params_file: Path | None = typer.Option(None, "--params"),
        json_out: Path | None = JSON_OUT,
    ) -> None:
        """The paper's registration experiment: neutral model -> sweep at maximal bending."""
        from spinemotion.benchio import emit
        from spinemotion.fusion.evaluation import paper_table, run_registration

        settings = _settings(
            anatomy, seeds, max_bend_deg, directions, noise, path, model_source, segmenter=segmenter,
            sweep_frame_spacing_m=sweep_frame_mm * 1e-3,
        )
        result = run_registration(settings, load_params(params_file))
        if figures is not None:
            from spinemotion.fusion.figures import registration_figures

            result["figures"] = [
                str(p) for p in registration_figures(settings, figures, load_params(params_file))
            ]
        sys.stderr.write(paper_table(result) + "\n")
        emit(result, json_out)

    @groups.eval.command("motion")
    def eval_motion(
        anatomy: str = ANATOMY,
        seeds: str = SEEDS,
        max_bend_deg: float | None = MAX_BEND,
        directions: str = DIRECTIONS,
        noise: str = NOISE,
        path: str = PATH,
        model_source: str = MODEL_SOURCE,
        segmenter: str = SEGMENTER,
        flow: str | None = FLOW,
        sweep_frame_mm: float = SWEEP_FRAME_MM,
        fractions: str = typer.Option("0.3,0.6,0.85", "--fractions", help="intermediate bends"),
        frame_rate_hz: float = typer.Option(30.0, "--frame-rate", help="live frames per second"),
        bend_duration_s: float = typer.Option(
            2.0, "--bend-duration", help="s from neutral to the bend (frames = 1.5 x rate x duration)"
        ),
        params_file: Path | None = typer.Option(None, "--params"),
        json_out: Path | None = JSON_OUT,
    ) -> None:
        """The paper's motion experiment: register, then track L1 to intermediate bends."""
        from spinemotion.benchio import emit
        from spinemotion.fusion.evaluation import paper_table, run_motion

        settings = _settings(
            anatomy,
            seeds,
            max_bend_deg,
            directions,
            noise,
            path,
            model_source,
            segmenter=segmenter,
            flow=flow or _configured_flow(),
            fractions=[float(f) for f in parse_list(fractions)],
            frame_rate_hz=frame_rate_hz,
            sweep_frame_spacing_m=sweep_frame_mm * 1e-3,
            bend_duration_s=bend_duration_s,
        )
        result = run_motion(settings, load_params(params_file))
        sys.stderr.write(paper_table(result) + "\n")
        emit(result, json_out)

    @groups.bench.command("registration")
    def bench_registration(
        anatomy: str = ANATOMY,
        seed: int = typer.Option(0, "--seed"),
        direction: str = typer.Option("left_lateral", "--direction"),
        noise: str = NOISE,
        repeats: int = typer.Option(3, "--repeats", min=1, max=20),
        json_out: Path | None = JSON_OUT,
    ) -> None:
        """Registration time and accuracy, and Open3D's plain point-to-point ICP from the same start."""
        from spinemotion.benchio import emit
        from spinemotion.fusion.bench import bench_registration as run_bench

        emit(
            run_bench(anatomy=anatomy, seed=seed, direction=direction, noise=noise, repeats=repeats), json_out
        )
