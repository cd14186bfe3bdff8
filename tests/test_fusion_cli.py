"""The fusion commands end to end: eval registration (JSON layout) and register (files in, results out)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from spinemotion.cli import build_app
from spinemotion.fusion.cloud import save_cloud
from spinemotion.fusion.evaluation import EvalSettings, registration_trial
from spinemotion.fusion.spine_model import save_model


def test_eval_registration_writes_the_issue_layout(tmp_path) -> None:
    out = tmp_path / "eval.json"
    result = CliRunner().invoke(
        build_app(),
        [
            "-q",
            "eval",
            "registration",
            "--anatomy",
            "procedural:L3-L5",
            "--seeds",
            "1",
            "--directions",
            "right_lateral",
            "--json",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert {"experiment", "anatomy", "per_vertebra", "overall", "trials", "runtime_s"} <= set(doc)
    assert set(doc["per_vertebra"]) == {"L3", "L4"}  # the fixed bottom level is not scored
    assert {"mean_mm", "median_mm", "mean_sd_mm", "median_sd_mm"} <= set(doc["overall"])
    assert doc["trials"][0]["seed"] == 1 and doc["trials"][0]["direction"] == "right_lateral"
    assert doc["overall"]["median_mm"] < 1.0
    assert "Median" in result.output  # the paper's table layout


def test_register_command_round_trip(tmp_path) -> None:
    settings = EvalSettings(anatomy="procedural:L3-L5", seeds=[0], directions=["left_lateral"])
    _, result, world = registration_trial(settings, 0, "left_lateral")
    model_dir = save_model(world["model"], tmp_path / "model")
    cloud = save_cloud(result.cloud, tmp_path / "cloud.ply")
    out = tmp_path / "reg.json"
    run = CliRunner().invoke(
        build_app(),
        [
            "-q",
            "register",
            "--model",
            str(model_dir),
            "--us-cloud",
            str(cloud),
            "--direction",
            "left_lateral",
            "--out",
            str(out),
        ],
    )
    assert run.exit_code == 0, run.output
    doc = json.loads(out.read_text())
    assert set(doc["poses_T_C_L"]) == {"L3", "L4", "L5"}
    assert doc["kinematic_model"]["direction"] == "left_lateral"
    assert set(doc["instability"]["directions"]["left_lateral"]) == {"L3-L4", "L4-L5"}
    bad = CliRunner().invoke(
        build_app(),
        [
            "-q",
            "register",
            "--model",
            str(tmp_path / "nope"),
            "--us-cloud",
            str(cloud),
            "--direction",
            "left_lateral",
            "--out",
            str(out),
        ],
    )
    assert bad.exit_code != 0 and "does not exist" in str(bad.exception or bad.output)
