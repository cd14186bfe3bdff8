"""Trains RAFT-small on simulated frame pairs with their true motion and exports it (a script).

    .venv/bin/python -m spinemotion.perception.training.train_raft --minutes 20

Data: runs/perception-data/flow-{train,val}.npz (bend steps and probe slides, the true flow from
the phantom's tissue model). Augmentation on top: lateral mirror, a random extra translation of the
second frame (added to the flow exactly), gain changes between the frames, extra decorrelating
noise and, with `--transpose`, rows and columns swapped in a share of the crops (no model trained
without it ever learned axial motion; see `transpose_some`). Loss: RAFT's sequence loss (gamma 0.8)
on the end-point error, weighted 5x near bone, where the tracker reads the flow. Validation also
runs on a translated copy of the val pairs (axial motion), and the checkpoint with the best
median-flow error near bone over both is exported; every validated checkpoint is kept beside the
data. `--init W --max-steps 0` only exports W (e.g. `--export-iters 3`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)

from spinemotion.perception.training.common import Budget, export_onnx, load_init, setup, write_json
from spinemotion.perception.training.nets import CorrPyramid, RAFTExport, RAFTSmall, coords_grid

MODEL_DIR = Path(__file__).resolve().parents[1] / "models" / "raft"


def bone_weight(labels: np.ndarray) -> np.ndarray:
    """1 everywhere, 5 within ~2 mm of the bone surface label."""
    near = np.array([cv2.dilate((lab > 0).astype(np.uint8), np.ones((9, 15), np.uint8)) for lab in labels])
    return 1.0 + 4.0 * near.astype(np.float32)


CROP = 160  # training crops (RAFT trains on crops too); a multiple of 16


def crop_near_bone(a, b, flow, weight, rng: np.random.Generator, size: int = CROP):
    """A size x size window per sample, centred near the bone most of the time."""
    out = [[], [], [], []]
    h, w = a.shape[1:]
    for i in range(len(a)):
        rows, cols = np.nonzero(weight[i] > 1)
        if len(rows) and rng.random() < 0.8:
            j = int(rng.integers(len(rows)))
            r0, c0 = (
                rows[j] - size // 2 + int(rng.integers(-40, 41)),
                cols[j] - size // 2 + int(rng.integers(-40, 41)),
            )
        else:
            r0, c0 = int(rng.integers(0, h - size + 1)), int(rng.integers(0, w - size + 1))
        r0, c0 = int(np.clip(r0, 0, h - size)), int(np.clip(c0, 0, w - size))
        for k, arr in enumerate((a, b, flow, weight)):
            out[k].append(arr[i, r0 : r0 + size, c0 : c0 + size])
    return [np.array(o) for o in out]


def move_bone_region(b: np.ndarray, flow: np.ndarray, near: np.ndarray, rng: np.random.Generator):
    """Moves the bone (its echo, the shadow below and the tissue just above) of the second frame by a
    random rigid shift blended smoothly into the still surroundings, plus a small smooth non-rigid
    field, and adds that motion to the flow: the bone moves against the speckle, as in a bend."""
    h, w = b.shape
    region = np.maximum.accumulate(near.astype(np.float32), axis=0)  # the echo and its shadow below
    region = cv2.GaussianBlur(region, (0, 0), 4.0)
    shift = rng.uniform(-4, 4, 2).astype(np.float32)
    smooth = cv2.resize(
        rng.normal(0, 0.5, (2, 4, 4)).astype(np.float32).transpose(1, 2, 0),
        (w, h),
        interpolation=cv2.INTER_CUBIC,
    )
    motion = region[..., None] * shift + smooth  # D(y), pixels
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    moved = cv2.remap(
        b, gx - motion[..., 0], gy - motion[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    at = cv2.remap(
        motion, gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return moved, flow + at


def translated(image: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`image` moved by t = (dx, dy) pixels (bilinear, reflected border)."""
    m = np.float32([[1, 0, t[0]], [0, 1, t[1]]])
    return cv2.warpAffine(image, m, image.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def augment(
    a: np.ndarray,
    b: np.ndarray,
    flow: np.ndarray,
    rng: np.random.Generator,
    near: np.ndarray | None = None,
    small_motion: float = 0.0,
):
    """`small_motion`: the share of pairs replaced by frame 1 and a copy moved by at most 1.5 px.
    Why: the tracker adds up 30 Hz steps, many of them under a pixel, so a small bias there adds up
    over a bend; the recorded pairs and the other augmentations mostly move a few pixels."""
    a, b, flow = a.astype(np.float32), b.astype(np.float32), flow.astype(np.float32).copy()
    for i in range(len(a)):
        small = small_motion > 0 and rng.random() < small_motion  # no draw at 0: old recipes replay
        if small:
            t = rng.uniform(-1.5, 1.5, 2)
            b[i], flow[i] = translated(a[i], t), t.astype(np.float32)
        elif near is not None and near[i].any() and rng.random() < 0.7:
            b[i], flow[i] = move_bone_region(b[i], flow[i], near[i], rng)
        if rng.random() < 0.5:
            a[i], b[i] = a[i][:, ::-1], b[i][:, ::-1]
            flow[i] = flow[i][:, ::-1]
            flow[i, ..., 0] *= -1
        if not small and rng.random() < 0.6:  # the probe slides a little more: frame 2 and the flow follow
            t = rng.uniform(-4, 4, 2)  # lateral slide and axial press, both up to 4 px
            b[i] = translated(b[i], t)
            flow[i] += t.astype(np.float32)
        b[i] = b[i] + rng.uniform(-12, 12)  # gain change
        b[i] += rng.normal(0, 1, b[i].shape).astype(np.float32) * rng.uniform(0, 10)  # decorrelation
    return np.clip(a, 0, 255), np.clip(b, 0, 255), flow


def transpose_some(a, b, flow, weight, rng: np.random.Generator, p: float):
    """Swaps rows and columns of a fraction `p` of the (square) crops, flow components swapped to
    match. Why: B-mode texture is anisotropic (speckle about 4 columns wide and 1 row tall), and
    every model trained without this learned lateral motion and never axial; transposed pairs make
    each flow axis meet both textures."""
    if p <= 0:
        return a, b, flow, weight
    a, b, flow, weight = a.copy(), b.copy(), flow.copy(), weight.copy()
    for i in np.flatnonzero(rng.random(len(a)) < p):
        a[i], b[i], weight[i] = a[i].T, b[i].T, weight[i].T
        flow[i] = flow[i].transpose(1, 0, 2)[..., ::-1]
    return a, b, flow, weight


def sequence_loss(preds: list[torch.Tensor], flow: torch.Tensor, weight: torch.Tensor, gamma: float = 0.8):
    n = len(preds)
    loss = 0.0
    for i, pred in enumerate(preds):
        epe = torch.linalg.vector_norm(pred - flow, dim=1)
        loss = loss + gamma ** (n - i - 1) * (weight * epe).mean()
    return loss


def region_bias_loss(pred: torch.Tensor, flow: torch.Tensor, near: torch.Tensor) -> torch.Tensor:
    """|mean error| of the flow over each crop's near-bone pixels, in px (crops without bone add 0).

    Why: the L1 tracker integrates the region's median flow over ~60 pairs, so a 0.1 px bias that
    the per-pixel EPE hardly sees adds up to millimetres. The mean stands in for the median here
    (differentiable, and equal to it for the bias the tracker accumulates)."""
    count = near.sum(dim=(1, 2))
    err = ((pred - flow) * near[:, None]).sum(dim=(2, 3)) / count.clamp(min=1)[:, None]
    return (torch.linalg.vector_norm(err, dim=1) * (count > 0)).mean()


def feature_match_loss(model: RAFTSmall, a: torch.Tensor, b: torch.Tensor, flow: torch.Tensor):
    """Supervises the feature encoder directly: the soft-argmax of each cell's level-0 correlation
    window should be the true motion in cells. Why: from scratch the update block's random response
    to the correlation passes the encoder almost no gradient, and runs without this sat at the
    zero-flow loss for 600+ steps (a known RAFT plateau; an auxiliary cost-volume loss breaks it)."""
    x1, x2 = model.prepare(a), model.prepare(b)
    n = a.shape[0]
    f = model.fnet(torch.cat([x1, x2], 0))
    _, _, h, w = f.shape
    window = CorrPyramid(f[:n], f[n:], 1, model.radius)(coords_grid(n, h, w, a.device))
    k = 2 * model.radius + 1
    prob = torch.softmax(window, dim=1).view(n, k, k, h, w)  # (ky, kx)
    delta = torch.linspace(-model.radius, model.radius, k, device=a.device).view(1, k, 1, 1)
    ex, ey = (prob.sum(1) * delta).sum(1), (prob.sum(2) * delta).sum(1)
    cell = (8 * model.pool_x, 8)
    target = F.avg_pool2d(flow, (cell[1], cell[0]))
    return ((ex - target[:, 0] / cell[0]).abs() + (ey - target[:, 1] / cell[1]).abs()).mean()


def shifted_copy(data: dict[str, np.ndarray], seed: int = 1, max_px: float = 3.0) -> dict[str, np.ndarray]:
    """The validation pairs with frame 2 translated by a seeded random (dx, dy) up to `max_px` each,
    the flow shifted by the same amount (exact for a translation). Why: the validation pairs move
    mostly laterally (mean |dy| 0.4 px), so on their own they cannot show whether a model follows
    axial motion, the failure of the first committed model."""
    rng = np.random.default_rng(seed)
    out = {k: v.copy() for k, v in data.items()}
    out["flow"] = data["flow"].astype(np.float32)
    for i in range(len(out["image1"])):
        t = rng.uniform(-max_px, max_px, 2)
        moved = translated(data["image1"][i].astype(np.float32), t)
        out["image1"][i] = np.clip(moved, 0, 255).astype(np.uint8)
        out["flow"][i] += t.astype(np.float32)
    return out


@torch.no_grad()
def validate(model: RAFTSmall, data, batch: int = 8) -> dict[str, float]:
    """EPE over all pixels and near bone, the axial error, and `region_px`: the error of the median
    flow near bone against the true median, per pair, which is what the L1 tracker integrates."""
    model.eval()
    all_epe, bone_epe, axial, region = [], [], [], []
    for i in range(0, len(data["image0"]), batch):
        a = torch.from_numpy(data["image0"][i : i + batch].astype(np.float32)[:, None])
        b = torch.from_numpy(data["image1"][i : i + batch].astype(np.float32)[:, None])
        pred = model(a, b, last_only=True)[-1].numpy().transpose(0, 2, 3, 1)
        true = data["flow"][i : i + batch].astype(np.float32)
        diff = pred - true
        epe = np.linalg.norm(diff, axis=-1)
        near = bone_weight(data["labels0"][i : i + batch]) > 1
        all_epe.append(epe.mean(axis=(1, 2)))
        bone_epe.append(
            np.array([e[m].mean() if m.any() else np.nan for e, m in zip(epe, near, strict=True)])
        )
        axial.append(np.abs(diff[..., 1]).mean(axis=(1, 2)))
        region.append(
            np.array(
                [
                    np.linalg.norm(np.median(p[m], axis=0) - np.median(t[m], axis=0)) if m.any() else np.nan
                    for p, t, m in zip(pred, true, near, strict=True)
                ]
            )
        )
    model.train()
    return {
        "epe": float(np.mean(np.concatenate(all_epe))),
        "epe_bone": float(np.nanmean(np.concatenate(bone_epe))),
        "axial_error": float(np.mean(np.concatenate(axial))),  # watched: the first models had none
        "region_px": float(np.nanmean(np.concatenate(region))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=Path("runs/perception-data"))
    parser.add_argument("--out", type=Path, default=MODEL_DIR)
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--max-steps", type=int, default=50000)
    parser.add_argument("--batch", type=int, default=6)
    parser.add_argument("--iters", type=int, default=4)
    parser.add_argument("--export-iters", type=int, default=None, help="ONNX iterations (default --iters)")
    parser.add_argument("--pool-x", type=int, default=2, help="columns averaged before the encoders")
    parser.add_argument("--blur-y", type=float, default=0.0, help="row smoothing sigma, px (see RAFTSmall)")
    parser.add_argument("--small-motion", type=float, default=0.0, help="share of sub-1.5 px pairs")
    parser.add_argument("--transpose", type=float, default=0.0, help="fraction of crops transposed")
    parser.add_argument("--crop", type=int, default=CROP, help="training crop size (a multiple of 16)")
    parser.add_argument("--feature-loss", type=float, default=1.0, help="weight of feature_match_loss")
    parser.add_argument("--region-loss", type=float, default=0.0, help="weight of region_bias_loss")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--val-every", type=int, default=200, help="steps between validations")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", type=Path, default=None, help="start from these weights (.pt or .onnx)")
    args = parser.parse_args()
    setup(args.seed, args.threads)
    train = dict(np.load(args.data / "flow-train.npz"))
    val = dict(np.load(args.data / "flow-val.npz"))
    val_shifted = shifted_copy(val)
    weights = bone_weight(train["labels0"])
    model = RAFTSmall(iters=args.iters, pool_x=args.pool_x, blur_y=args.blur_y)
    if args.init is not None:
        print({"init": str(args.init), "tensors": load_init(model, args.init, prefix="net.")}, flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-5)
    budget = Budget(args.minutes, args.max_steps)
    rng = np.random.default_rng(args.seed)
    checkpoint = args.data / f"{args.out.name}-best.pt"  # beside the data, not committed
    checkpoints = args.data / f"{args.out.name}-checkpoints"
    checkpoints.mkdir(parents=True, exist_ok=True)
    best, best_state, step, history = np.inf, None, 0, []
    while not budget.done(step):
        idx = rng.integers(len(train["image0"]), size=args.batch)
        a, b, flow, w = crop_near_bone(
            train["image0"][idx], train["image1"][idx], train["flow"][idx], weights[idx], rng, args.crop
        )
        a, b, flow = augment(a, b, flow, rng, near=w > 1, small_motion=args.small_motion)
        a, b, flow, w = transpose_some(a, b, flow, w, rng, args.transpose)
        frac = min(budget.elapsed_s / (60.0 * args.minutes), 1.0)
        for group in opt.param_groups:  # short warm-up, then cosine decay over the time budget
            group["lr"] = args.lr * min(1.0, (step + 1) / 200) * 0.5 * (1 + np.cos(np.pi * frac))
        ta = torch.from_numpy(np.ascontiguousarray(a[:, None]))
        tb = torch.from_numpy(np.ascontiguousarray(b[:, None]))
        tflow = torch.from_numpy(flow.transpose(0, 3, 1, 2).copy())
        preds = model(ta, tb, iters=args.iters)
        tw = torch.from_numpy(w)
        loss = sequence_loss(preds, tflow, tw)
        if args.region_loss > 0:
            loss = loss + args.region_loss * region_bias_loss(preds[-1], tflow, (tw > 1).float())
        if args.feature_loss > 0:
            loss = loss + args.feature_loss * feature_match_loss(model, ta, tb, tflow)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        if step % 50 == 0:  # progress between validations: a starved machine may take minutes per 50
            print(
                {"step": step, "loss": round(float(loss.detach()), 4), "elapsed_s": round(budget.elapsed_s)},
                flush=True,
            )
        if step % args.val_every == 0 or budget.done(step):
            metrics = validate(model, val)
            shifted = validate(model, val_shifted)
            history.append(
                {
                    "step": step,
                    "loss": round(float(loss.detach()), 4),
                    **{k: round(v, 4) for k, v in metrics.items()},
                    **{f"shifted_{k}": round(v, 4) for k, v in shifted.items()},
                    "elapsed_s": round(budget.elapsed_s, 1),
                }
            )
            print(history[-1], flush=True)
            # chosen by the tracker's view (median near bone), on both sets: the plain pairs alone
            # would favour a model that ignores axial motion
            score = 0.5 * (metrics["region_px"] + shifted["region_px"])
            state = {k: v.clone() for k, v in model.state_dict().items()}
            torch.save(state, checkpoints / f"step{step:06d}.pt")  # every one: eval may choose another
            if score < best:
                best, best_state = score, state
                torch.save(best_state, checkpoint)  # kept as it improves: a stopped run loses nothing
    if best_state is not None:  # None: --max-steps 0, export the --init weights as they are
        model.load_state_dict(best_state)
    zeros = torch.zeros(1, 1, 256, 256)
    path = export_onnx(
        RAFTExport(model, args.export_iters),
        (zeros, zeros),
        args.out / "raft_small_us.onnx",
        ["image1", "image2"],
        "flow",
        metadata={"pad_multiple": str(8 * args.pool_x)},
    )
    write_json(
        args.out / "training.json",
        {
            "recipe": vars(args) | {"data": str(args.data), "out": str(args.out)},
            "parameters": sum(p.numel() for p in model.parameters()),
            "steps": step,
            "wall_s": round(budget.elapsed_s, 1),
            "best_val_region_px": round(float(best), 4),  # mean of plain and shifted val
            "history": history,
            "torch": torch.__version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "onnx": path.name,
        },
    )


if __name__ == "__main__":
    main()
