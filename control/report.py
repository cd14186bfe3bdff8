"""The demo's report: one self-contained HTML file (PNGs embedded as data URIs), opens from disk.

Sections: the accuracy tables next to the paper's (registration per vertebra, live tracking per
vertebra), the registration pictures per direction (compounded cloud over the registered mesh, from
fusion.figures), s(t) estimated vs true, |force| over each sweep, the tracking latency histogram, and
the parameters used. Everything comes from DIR/results.json's figures and the run's files.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

PAPER_NOTE = "paper: Table 1 (registration) and Table 2 (motion), mm"


def _png(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", bbox_inches="tight", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def _img(uri: str, alt: str) -> str:
    return f'<img src="{uri}" alt="{html.escape(alt)}" style="max-width:100%">'


def _file_png(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode()


def error_table(result: dict) -> str:
    """Per-vertebra mean/median (± SD over trials) beside the paper's figure."""
    from spinemotion.fusion.evaluation import PAPER

    if not result.get("per_vertebra") or not result.get("overall"):
        return f"<p>not available: {html.escape(str(result.get('error', 'no data')))}</p>"
    paper = PAPER[result["experiment"]]
    levels = list(result["per_vertebra"])
    rows = ["<tr><th></th>" + "".join(f"<th>{lv}</th>" for lv in levels) + "<th>overall</th></tr>"]
    for key in ("mean", "median"):
        cells = []
        for i, lv in enumerate(levels):
            ours = result["per_vertebra"][lv]
            ref = f"{paper[key][i]:.2f}" if i < len(paper[key]) else "–"
            cells.append(f"<td>{ours[key + '_mm']:.2f} ± {ours[key + '_sd_mm']:.2f} "
                         f"<small>({ref})</small></td>")
        o = result["overall"]
        cells.append(f"<td><b>{o[key + '_mm']:.2f}</b> ± {o[key + '_sd_mm']:.2f} "
                     f"<small>({paper['overall'][key + '_mm']:.2f})</small></td>")
        rows.append(f"<tr><th>{key}</th>{''.join(cells)}</tr>")
    trials = "".join(
        f"<tr><td>{html.escape(str(t.get('direction')))}</td><td>{t.get('fraction', 1.0):.2f}</td>"
        f"<td>{t['overall']['mean_mm']:.2f}</td><td>{t['overall']['median_mm']:.2f}</td></tr>"
        for t in result.get("trials", []))
    return (f"<table>{''.join(rows)}</table><p><small>ours ± SD over trials (paper's figure); error: "
            f"distance from every true bent-surface vertex to the estimated mesh; the bottom level is "
            f"fixed and not scored</small></p><details><summary>trials</summary><table><tr><th>direction</th>"
            f"<th>fraction</th><th>mean mm</th><th>median mm</th></tr>{trials}</table></details>")


def registration_pictures(run, results: dict) -> list[str]:
    from spinemotion.fusion.cloud import load_cloud
    from spinemotion.fusion.figures import draw_registration
    from spinemotion.fusion.spine_model import load_model

    model = load_model(run.config.scan.model)
    out = []
    for trial in results.get("registration", {}).get("trials", []):
        direction = trial["direction"]
        doc = json.loads((run.out / "scan" / f"registration_{direction}.json").read_text())
        poses = {lv: np.asarray(T) for lv, T in doc["poses_T_C_L"].items()}
        cloud = load_cloud(doc["cloud"])
        path = draw_registration(model, poses, cloud.points, f"{direction}: compounded cloud over the "
                                 f"registered model (median {trial['overall']['median_mm']:.2f} mm)",
                                 run.out / "figures" / f"registration_{direction}.png")
        out.append(f"<h3>{html.escape(direction)}</h3>" + _img(_file_png(path), direction))
    return out


def plots(results: dict) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: dict[str, str] = {}
    tracking = results.get("tracking", {})
    if tracking.get("s_series"):
        series = np.array(tracking["s_series"])
        fig, ax = plt.subplots(figsize=(8, 3.2))
        ax.plot(series[:, 0], series[:, 2], label="true (fraction of the maximal bend)", color="k")
        ax.plot(series[:, 0], series[:, 1], label="estimated s / S_max", color="tab:orange")
        ax.set_xlabel("time in live tracking (s)")
        ax.set_ylabel("bend")
        ax.legend()
        ax.grid(alpha=0.3)
        figures["s"] = _png(fig)
    if tracking.get("latency_ms"):
        fig, ax = plt.subplots(figsize=(8, 3.2))
        ax.hist(tracking["latency_ms"], bins=40, color="tab:blue")
        for key, style in (("frame_to_pose_latency_p50_ms", "--"), ("frame_to_pose_latency_p95_ms", ":")):
            label = f"{key.split('_')[-2]} {tracking[key]:.1f} ms"
            ax.axvline(tracking[key], color="k", linestyle=style, label=label)
        ax.set_xlabel("frame stamped by the grabber -> vertebra poses published (ms)")
        ax.set_ylabel("messages")
        ax.legend()
        figures["latency"] = _png(fig)
    forces = results.get("forces", {})
    if forces:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for step, data in forces.items():
            ax.plot(data["t_s"], data["force_N"], label=step)
        target = results.get("parameters", {}).get("scan", {}).get("contact_force")
        if target:
            ax.axhline(target, color="k", linestyle="--", label=f"target {target:g} N")
        ax.set_xlabel("time in the sweep step (s)")
        ax.set_ylabel("|probe force| (N)")
        ax.legend()
        ax.grid(alpha=0.3)
        figures["force"] = _png(fig)
    return figures


def write_report(run, collector=None) -> Path:
    """DIR/report.html from run.results (and the run's registration and cloud files)."""
    results = run.results
    try:
        pictures = registration_pictures(run, results)
    except Exception as err:  # a missing or broken file must not lose the rest of the report
        pictures = [f"<p>registration pictures not available: {html.escape(repr(err))}</p>"]
    figures = plots(results)
    tracking = results.get("tracking", {})
    rate = "".join(f"<tr><th>{k}</th><td>{tracking[k]:.2f}</td></tr>" if isinstance(tracking.get(k), float)
                   else f"<tr><th>{k}</th><td>{tracking.get(k)}</td></tr>"
                   for k in ("tracking_hz", "frame_to_pose_latency_p50_ms", "frame_to_pose_latency_p95_ms",
                             "frame_to_pose_latency_max_ms", "dropped_frames", "poses_messages")
                   if k in tracking)
    scan = results.get("scan", {})
    force_rows = "".join(f"<tr><td>{s}</td><td>{d['contact_mean_N']:.2f} ± {d['contact_sd_N']:.2f}</td>"
                         f"<td>{d['max_N']:.2f}</td></tr>" for s, d in results.get("forces", {}).items())
    params = html.escape(json.dumps({k: results.get(k) for k in ("parameters", "calibration", "timings_s",
                                                                 "exit_codes")}, indent=2, default=str))
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>spinemotion demo report</title><style>"
        "body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}pre{background:#f4f4f4;padding:1em;"
        "overflow:auto;font-size:12px}</style></head><body>",
        "<h1>spinemotion demo: the scan protocol on the mock rig</h1>",
        f"<p>anatomy <b>{html.escape(str(results.get('anatomy')))}</b>, seed {results.get('seed')}, "
        f"directions {', '.join(results.get('directions', []))}; "
        f"scan <b>{html.escape(str(scan.get('status')))}</b> "
        f"({html.escape(str(scan.get('message')))}) in {results.get('timings_s', {}).get('total_s')} s.</p>",
    ]
    if scan.get("warnings"):
        parts.append("<p>warnings: " + "; ".join(html.escape(w) for w in scan["warnings"]) + "</p>")
    parts += [f"<h2>Registration error per vertebra ({PAPER_NOTE})</h2>",
              error_table(results.get("registration", {})),
              "<h2>Registration pictures</h2>", *pictures,
              "<h2>Live tracking: error per vertebra</h2>", error_table(tracking),
              "<h2>Live tracking: rate and latency</h2>", f"<table>{rate}</table>",
              figures.get("latency", "") and _img(figures["latency"], "latency histogram"),
              "<h2>s(t): estimated vs true</h2>", figures.get("s", "") and _img(figures["s"], "s(t)"),
              "<h2>Force over each sweep</h2>",
              "<table><tr><th>sweep</th><th>in contact, mean ± SD (N)</th><th>max (N)</th></tr>"
              f"{force_rows}</table>",
              figures.get("force", "") and _img(figures["force"], "force"),
              "<h2>Parameters</h2>", f"<pre>{params}</pre>", "</body></html>"]
    path = run.out / "report.html"
    path.write_text("\n".join(parts))
    return path
