"""`spinemotion sim preview|cbct` and `bench sim` run end to end (small settings, so quickly)."""

from __future__ import annotations

import json

import nibabel as nib
from typer.testing import CliRunner

from spinemotion.cli import build_app


def test_sim_cbct_and_preview_commands(tmp_path):
    runner = CliRunner()
    app = build_app()
    out = tmp_path / "cbct"
    result = runner.invoke(
        app,
        [
            "sim",
            "cbct",
            "--out",
            str(out),
            "--anatomy",
            "procedural:L3-L5",
            "--direction",
            "left_lateral",
            "--fraction",
            "0.5",
            "--spacing-mm",
            "1.5",
        ],
    )
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "cbct.json").read_text())
    assert meta["levels"] == ["L3", "L4", "L5"] and meta["state"]["direction"] == "left_lateral"
    assert nib.load(out / "cbct.nii.gz").header.get_zooms() == (1.5, 1.5, 1.5)
    assert (out / "meshes" / "L3.ply").is_file()

    previews = tmp_path / "preview"
    result = runner.invoke(
        app,
        [
            "sim",
            "preview",
            "--out",
            str(previews),
            "--anatomy",
            "procedural:L3-L5",
            "--cbct-spacing-mm",
            "2",
            "--frames",
            "2",
        ],
    )
    assert result.exit_code == 0, result.output
    for name in ("phantom_views.png", "cbct_slices.png", "bmode_sweep.png", "bmode_sweep_left_lateral.png"):
        assert (previews / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    result = runner.invoke(
        app, ["sim", "cbct", "--out", str(tmp_path / "bad"), "--anatomy", str(tmp_path / "nope")]
    )
    assert result.exit_code != 0


def test_bench_sim_prints_its_figures(tmp_path):
    runner = CliRunner()
    target = tmp_path / "bench.json"
    result = runner.invoke(
        build_app(),
        [
            "bench",
            "sim",
            "--json",
            str(target),
            "--anatomy",
            "procedural:L3-L5",
            "--frames",
            "12",
            "--cbct-spacing-mm",
            "2",
        ],
    )
    assert result.exit_code == 0, result.output
    figures = json.loads(target.read_text())
    assert figures["bmode_fps_256"] > 0 and figures["bmode_fps_512"] > 0 and figures["cbct_seconds"] > 0
    assert figures["cbct_spacing_mm"] == 2.0 and "machine" in figures
