"""Trains the bone U-Net on simulated frames and exports it to ONNX (a script).

    .venv/bin/python -m spinemotion.perception.training.train_unet --minutes 15

Data: runs/perception-data/seg-{train,val}.npz from make_data. Target: the simulator's bone-surface
label (any level). Loss: BCE (positive weight 5) + soft Dice. Augmentation: lateral mirror, gain and
contrast changes, extra speckle-like noise. The checkpoint with the best validation Dice is exported.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)

from spinemotion.perception.training.common import Budget, export_onnx, load_init, setup, write_json
from spinemotion.perception.training.nets import UNet

MODEL_DIR = Path(__file__).resolve().parents[1] / "models" / "unet"


def augment(
    images: np.ndarray, labels: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    x, labels = images.astype(np.float32), labels.copy()
    flip = rng.random(len(x)) < 0.5  # mirror left-right: the anatomy is near symmetric
    x[flip] = x[flip][..., ::-1]
    labels[flip] = labels[flip][..., ::-1]
    gain = rng.uniform(-25, 25, (len(x), 1, 1))  # log-domain gain: an offset in grey levels
    contrast = rng.uniform(0.75, 1.25, (len(x), 1, 1))
    x = (x - 128) * contrast + 128 + gain
    if x.shape[-1] > 128:  # a random 128-column strip at full depth: half the cost, all of the shadow
        c0 = int(rng.integers(0, x.shape[-1] - 128 + 1))
        x, labels = x[..., c0 : c0 + 128], labels[..., c0 : c0 + 128]
    x += rng.normal(0, 1, x.shape) * rng.uniform(0, 12, (len(x), 1, 1))
    return np.clip(x, 0, 255), labels


def dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(1, 2, 3))
    return (1 - (2 * inter + 1) / (p.sum(dim=(1, 2, 3)) + target.sum(dim=(1, 2, 3)) + 1)).mean()


@torch.no_grad()
def validate(model: UNet, images: np.ndarray, labels: np.ndarray, batch: int = 16) -> float:
    model.eval()
    inter = total = 0.0
    for i in range(0, len(images), batch):
        x = torch.from_numpy(images[i : i + batch].astype(np.float32)[:, None] / 255.0)
        pred = (model(x)[:, 0] > 0).numpy()
        truth = labels[i : i + batch] > 0
        inter += float((pred & truth).sum())
        total += float(pred.sum() + truth.sum())
    model.train()
    return 2 * inter / max(total, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=Path("runs/perception-data"))
    parser.add_argument("--out", type=Path, default=MODEL_DIR)
    parser.add_argument("--minutes", type=float, default=15.0)
    parser.add_argument("--max-steps", type=int, default=20000)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--base", type=int, default=8)
    parser.add_argument("--levels", type=int, default=4)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--init", type=Path, default=None, help="start from these weights (.pt or .onnx)")
    args = parser.parse_args()
    setup(args.seed, args.threads)
    train, val = np.load(args.data / "seg-train.npz"), np.load(args.data / "seg-val.npz")
    tr_x, tr_y, va_x, va_y = train["images"], train["labels"], val["images"], val["labels"]
    model = UNet(args.base, args.levels)
    if args.init is not None:
        print({"init": str(args.init), "tensors": load_init(model, args.init, prefix="")}, flush=True)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    budget = Budget(args.minutes, args.max_steps)
    rng = np.random.default_rng(args.seed)
    pos_weight = torch.tensor(5.0)
    best, best_state, step, history = -1.0, None, 0, []
    while not budget.done(step):
        idx = rng.integers(len(tr_x), size=args.batch)
        x, y = augment(tr_x[idx], tr_y[idx], rng)
        x = torch.from_numpy(np.ascontiguousarray(x[:, None]) / 255.0).float()
        y = torch.from_numpy(np.ascontiguousarray((y > 0)[:, None]).astype(np.float32))
        # cosine decay over the time budget (the step count is not known in advance)
        frac = min(budget.elapsed_s / (60.0 * args.minutes), 1.0)
        for group in opt.param_groups:
            group["lr"] = args.lr * 0.5 * (1 + np.cos(np.pi * frac))
        logits = model(x)
        loss = F.binary_cross_entropy_with_logits(logits, y, pos_weight=pos_weight) + dice_loss(logits, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 100 == 0 or budget.done(step):
            dice = validate(model, va_x, va_y)
            history.append(
                {
                    "step": step,
                    "loss": round(float(loss.detach()), 4),
                    "val_dice": round(dice, 4),
                    "elapsed_s": round(budget.elapsed_s, 1),
                }
            )
            print(history[-1], flush=True)
            if dice > best:
                best, best_state = dice, {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(best_state)
    checkpoint = args.data / f"{args.out.name}-best.pt"  # beside the data, not committed
    torch.save(best_state, checkpoint)
    path = export_onnx(
        model, (torch.zeros(1, 1, 256, 256),), args.out / "unet_bone.onnx", ["image"], "logits"
    )
    write_json(
        args.out / "training.json",
        {
            "recipe": vars(args) | {"data": str(args.data), "out": str(args.out)},
            "parameters": sum(p.numel() for p in model.parameters()),
            "steps": step,
            "wall_s": round(budget.elapsed_s, 1),
            "best_val_dice": round(best, 4),
            "history": history,
            "torch": torch.__version__,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "onnx": path.name,
        },
    )


if __name__ == "__main__":
    main()
