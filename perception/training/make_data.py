"""Generates the seeded training and validation sets from the simulator (a script, not a library).

    .venv/bin/python -m spinemotion.perception.training.make_data seg --split train --out runs/perception-data
    .venv/bin/python -m spinemotion.perception.training.make_data flow --split val --out runs/perception-data

Each set is one .npz (uint8 images and labels; float16 flow), named by task and split; the same
arguments give the same bytes. Train: procedural anatomies with seeds 100-111; val: the real
L1-L5 meshes (when ../shared/anatomy is there) and procedural seeds 901-902, never seen in training.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from spinemotion.perception import simdata


def make_seg(anatomies: list[tuple[str, int]], per_anatomy: int, data_seed: int) -> dict[str, np.ndarray]:
    images, labels, groups = [], [], []
    for g, (anatomy, seed) in enumerate(anatomies):
        for image, label, spacing in simdata.segmentation_frames(anatomy, seed, per_anatomy, data_seed):
            spacing_m = spacing
            images.append(image)
            labels.append(label)
            groups.append(g)
    return {
        "images": np.array(images),
        "labels": np.array(labels),
        "groups": np.array(groups),
        "spacing_m": np.array(spacing_m),
    }


def make_flow(anatomies: list[tuple[str, int]], per_anatomy: int, data_seed: int) -> dict[str, np.ndarray]:
    first, second, flows, labels = [], [], [], []
    for anatomy, seed in anatomies:
        for img0, img1, flow, lab0 in simdata.flow_pairs(anatomy, seed, per_anatomy, data_seed):
            first.append(img0)
            second.append(img1)
            flows.append(flow.astype(np.float16))
            labels.append(lab0)
    return {
        "image0": np.array(first),
        "image1": np.array(second),
        "flow": np.array(flows),
        "labels0": np.array(labels),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("task", choices=["seg", "flow"])
    parser.add_argument("--split", choices=["train", "val"], default="train")
    parser.add_argument("--per-anatomy", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0, help="data seed (poses, probe settings, speckle)")
    parser.add_argument("--out", type=Path, default=Path("runs/perception-data"))
    args = parser.parse_args()
    anatomies = simdata.training_anatomies() if args.split == "train" else simdata.held_out_anatomies()
    default = {("seg", "train"): 80, ("seg", "val"): 40, ("flow", "train"): 50, ("flow", "val"): 20}
    per = args.per_anatomy or default[(args.task, args.split)]
    seed = args.seed if args.split == "train" else args.seed + 1000
    start = time.monotonic()
    data = (make_seg if args.task == "seg" else make_flow)(anatomies, per, seed)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.task}-{args.split}.npz"
    np.savez(path, **data)
    meta = {
        "task": args.task,
        "split": args.split,
        "anatomies": anatomies,
        "per_anatomy": per,
        "data_seed": seed,
        "samples": len(next(iter(data.values()))),
        "wall_s": round(time.monotonic() - start, 1),
    }
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
