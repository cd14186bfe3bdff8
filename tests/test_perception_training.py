"""The training networks export to the ONNX contracts the runtime expects (needs the [train] extra)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")  # importing torch alone takes many seconds on a busy machine

pytestmark = pytest.mark.slow


def test_exported_raft_and_unet_follow_the_runtime_contract(tmp_path):
    from spinemotion.perception.flow.raft import RaftFlow
    from spinemotion.perception.segmentation.unet import UNetSegmenter
    from spinemotion.perception.training.common import export_onnx, load_init
    from spinemotion.perception.training.nets import RAFTExport, RAFTSmall, UNet

    torch.manual_seed(0)
    raft = RAFTSmall(iters=2).eval()
    zeros = torch.zeros(1, 1, 64, 64)
    path = export_onnx(RAFTExport(raft), (zeros, zeros), tmp_path / "raft.onnx", ["image1", "image2"], "flow")
    rng = np.random.default_rng(0)
    a, b = (rng.integers(0, 255, (60, 90), dtype=np.uint8) for _ in range(2))  # padded to 64 x 96
    flow = RaftFlow(path).flow(a, b)
    with torch.no_grad():
        ref = raft(
            torch.from_numpy(np.pad(a, ((2, 2), (3, 3)), mode="edge")[None, None].astype(np.float32)),
            torch.from_numpy(np.pad(b, ((2, 2), (3, 3)), mode="edge")[None, None].astype(np.float32)),
        )[-1]
    assert flow.shape == (60, 90, 2)
    assert np.allclose(flow, ref[0].numpy().transpose(1, 2, 0)[2:-2, 3:-3], atol=1e-3)
    assert load_init(RAFTSmall(iters=2), path, prefix="net.") == len(raft.state_dict())

    unet = UNet(base=4, levels=2).eval()
    upath = export_onnx(unet, (torch.zeros(1, 1, 32, 32),), tmp_path / "unet.onnx", ["image"], "logits")
    seg = UNetSegmenter(upath).segment(a, (1e-4, 1e-4))
    assert seg.mask.shape == a.shape


def test_correlation_lookup_finds_a_rolled_feature_map_on_both_axes():
    """The tent-weight lookup (two matrix products) reads y as rows and x as columns, per level."""
    from spinemotion.perception.training.nets import CorrPyramid, coords_grid

    torch.manual_seed(1)
    f1 = torch.randn(1, 16, 16, 16)
    for dx, dy in ((2, 0), (0, 2), (-1, 3)):
        f2 = torch.roll(f1, (dy, dx), dims=(2, 3))
        window = CorrPyramid(f1, f2, levels=2, radius=3)(coords_grid(1, 16, 16, f1.device))
        level0 = window[0, :49].reshape(7, 7, 16, 16)[:, :, 6:10, 6:10].mean(dim=(2, 3))
        ky, kx = np.unravel_index(int(level0.argmax()), (7, 7))
        assert (kx - 3, ky - 3) == (dx, dy)
        # level 1 is pooled 2x2: the peak sits at half the offset, on the same axes
        level1 = window[0, 49:].reshape(7, 7, 16, 16)[:, :, 6:10, 6:10].mean(dim=(2, 3))
        ky1, kx1 = np.unravel_index(int(level1.argmax()), (7, 7))
        assert abs((kx1 - 3) - dx / 2) <= 0.5 and abs((ky1 - 3) - dy / 2) <= 0.5


def test_raft_treats_x_and_y_alike():
    """With weights made symmetric under transposition (vector channels swapped), transposing the
    input transposes the flow and swaps dx/dy: no axis is looked up, scaled or upsampled differently."""
    from spinemotion.perception.training.nets import RAFTSmall

    torch.manual_seed(0)
    net = RAFTSmall(iters=3).eval()
    k = 2 * net.radius + 1
    corr_t = torch.arange(net.levels * k * k).reshape(net.levels, k, k).transpose(1, 2).reshape(-1)
    with torch.no_grad():
        for name, m in net.named_modules():
            if not isinstance(m, torch.nn.Conv2d):
                continue
            w = m.weight
            if name == "update.convc":  # correlation channels (level, ky, kx)
                w.copy_((w + w[:, corr_t].transpose(-1, -2)) / 2)
            elif name in ("update.convf1", "update.convzr", "update.convq"):  # their last 2 inputs: dx, dy
                swap = list(range(w.shape[1]))
                swap[-2:] = swap[-1], swap[-2]
                w.copy_((w + w[:, swap].transpose(-1, -2)) / 2)
            elif name == "update.head.2":  # outputs dx, dy
                w.copy_((w + w[[1, 0]].transpose(-1, -2)) / 2)
                m.bias.copy_(m.bias.mean().expand(2))
            else:
                w.copy_((w + w.transpose(-1, -2)) / 2)
        a = torch.rand(1, 1, 64, 64) * 255
        b = torch.roll(a, (2, 1), dims=(2, 3))
        flow = net(a, b, last_only=True)[-1]
        flow_t = net(a.transpose(2, 3), b.transpose(2, 3), last_only=True)[-1]
    assert flow.abs().max() > 0.1
    assert torch.allclose(flow_t, flow.transpose(2, 3)[:, [1, 0]], atol=1e-4)


def test_mirror_and_shift_augmentation_keep_the_flow_true():
    """A texture shifted by a known (dx, dy): after augmentation the flow label still maps frame 1
    onto frame 2 (mirror negates dx only; the extra shift adds to both)."""
    import cv2

    from spinemotion.perception.training.train_raft import augment

    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.standard_normal((120, 120)).astype(np.float32), (0, 0), 2.0)
    tex = 128 + 40 * tex / tex.std()
    shift = np.float32([[1, 0, 2.0], [0, 1, -3.0]])
    a = tex[None]
    b = cv2.warpAffine(tex, shift, (120, 120), borderMode=cv2.BORDER_REFLECT)[None]
    flow = np.broadcast_to(np.float32([2.0, -3.0]), (1, 120, 120, 2)).copy()
    gx, gy = np.meshgrid(np.arange(120, dtype=np.float32), np.arange(120, dtype=np.float32))
    inner = (slice(20, -20), slice(20, -20))

    def fit(frame2: np.ndarray, frame1: np.ndarray, f: np.ndarray) -> float:
        """Correlation of frame 1 with frame 2 pulled back along f (robust to the gain and noise)."""
        back = cv2.remap(frame2, gx + f[..., 0], gy + f[..., 1], cv2.INTER_LINEAR)
        return float(np.corrcoef(back[inner].ravel(), frame1[inner].ravel())[0, 1])

    for seed in range(6):  # covers mirrored and unmirrored, shifted and unshifted draws
        a2, b2, f2 = augment(a, b, flow, np.random.default_rng(seed))
        assert fit(b2[0], a2[0], f2[0]) > 0.95, seed
        for off in ([2.0, 0.0], [0.0, 2.0]):  # 2 px off on either axis fits clearly worse
            assert fit(b2[0], a2[0], f2[0] + np.float32(off)) < 0.85, (seed, off)


def test_small_motion_pairs_are_frame_1_moved_under_2_px():
    """With `small_motion=1` every pair is frame 1 and a copy moved by its (sub-1.5 px) label."""
    import cv2

    from spinemotion.perception.training.train_raft import augment

    rng = np.random.default_rng(7)
    tex = cv2.GaussianBlur(rng.standard_normal((96, 96)).astype(np.float32), (0, 0), 1.5)
    tex = 128 + 40 * tex / tex.std()
    other = np.full((1, 96, 96), 50.0, np.float32)  # frame 2 as recorded: replaced
    flow = np.full((1, 96, 96, 2), 6.0, np.float32)
    gx, gy = np.meshgrid(np.arange(96, dtype=np.float32), np.arange(96, dtype=np.float32))
    inner = (slice(12, -12), slice(12, -12))
    for seed in range(4):
        a2, b2, f2 = augment(tex[None], other, flow, np.random.default_rng(seed), small_motion=1.0)
        f = f2[0]
        assert np.allclose(f, f[0, 0]) and np.abs(f[0, 0]).max() <= 1.5, seed
        back = cv2.remap(b2[0], gx + f[..., 0], gy + f[..., 1], cv2.INTER_LINEAR)
        assert np.corrcoef(back[inner].ravel(), a2[0][inner].ravel())[0, 1] > 0.95, seed


def test_transposed_crops_keep_the_flow_true():
    """Transposed pairs (rows and columns swapped) with dx and dy swapped still map frame 1 onto
    frame 2, the loss weight follows the image, and a 2 px error on either axis fits clearly worse."""
    import cv2

    from spinemotion.perception.training.train_raft import transpose_some

    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.standard_normal((96, 96)).astype(np.float32), (0, 0), sigmaX=2.0, sigmaY=1.2)
    tex = 128 + 40 * tex / tex.std()
    b = cv2.warpAffine(tex, np.float32([[1, 0, 2.5], [0, 1, -1.0]]), (96, 96), borderMode=cv2.BORDER_REFLECT)
    flow = np.broadcast_to(np.float32([2.5, -1.0]), (1, 96, 96, 2)).copy()
    weight = np.ones((1, 96, 96), np.float32)
    weight[0, :10] = 5  # the top rows
    a2, b2, f2, w2 = transpose_some(tex[None], b[None], flow, weight, rng, p=1.0)
    assert np.allclose(f2[0], [-1.0, 2.5]) and np.all(w2[0][:, :10] == 5) and np.all(w2[0][:, 10:] == 1)
    gx, gy = np.meshgrid(np.arange(96, dtype=np.float32), np.arange(96, dtype=np.float32))
    inner = (slice(16, -16), slice(16, -16))

    def fit(f: np.ndarray) -> float:
        back = cv2.remap(b2[0], gx + f[..., 0], gy + f[..., 1], cv2.INTER_LINEAR)
        return float(np.corrcoef(back[inner].ravel(), a2[0][inner].ravel())[0, 1])

    assert fit(f2[0]) > 0.97
    for off in ([2.0, 0.0], [0.0, 2.0]):
        assert fit(f2[0] + np.float32(off)) < 0.85, off
    same = transpose_some(tex[None], b[None], flow, weight, rng, p=0.0)
    assert np.array_equal(same[2], flow)


def test_row_smoothing_of_raft_input_keeps_columns_apart():
    """`blur_y` smooths along depth only: a single bright pixel spreads over rows, not columns, and
    a flat image stays flat at the borders (edge padding, no dark rim)."""
    from spinemotion.perception.training.nets import RAFTSmall

    net = RAFTSmall(blur_y=1.5)
    dot = torch.zeros(1, 1, 32, 32)
    dot[0, 0, 16, 16] = 255.0
    x = net.prepare(dot) + 1  # [-1, 1] back to 0 away from the dot
    assert torch.all(x[0, 0, :, 15] == 0) and torch.all(x[0, 0, :, 17] == 0)
    column = x[0, 0, :, 16]
    assert column[16] < 2.0 * 0.5 and column[14] > 0.05 and torch.isclose(column.sum(), torch.tensor(2.0))
    flat = net.prepare(torch.full((1, 1, 32, 32), 100.0))
    assert torch.allclose(flat, torch.full_like(flat, 2 * 100 / 255 - 1), atol=1e-6)
    assert "column_kernel" not in net.state_dict()  # old checkpoints still load


def test_pooled_raft_exports_its_padding_multiple(tmp_path):
    """pool_x = 2 needs widths that are multiples of 16: the ONNX says so and the runner pads to it."""
    from spinemotion.perception.flow.raft import RaftFlow
    from spinemotion.perception.training.common import export_onnx
    from spinemotion.perception.training.nets import RAFTExport, RAFTSmall

    torch.manual_seed(0)
    raft = RAFTSmall(iters=2, pool_x=2).eval()
    zeros = torch.zeros(1, 1, 64, 64)
    path = export_onnx(
        RAFTExport(raft),
        (zeros, zeros),
        tmp_path / "raft.onnx",
        ["image1", "image2"],
        "flow",
        metadata={"pad_multiple": "16"},
    )
    runner = RaftFlow(path)
    rng = np.random.default_rng(0)
    a, b = (rng.integers(0, 255, (60, 90), dtype=np.uint8) for _ in range(2))  # padded to 64 x 96
    flow = runner.flow(a, b)
    with torch.no_grad():
        ref = raft(
            torch.from_numpy(np.pad(a, ((2, 2), (3, 3)), mode="edge")[None, None].astype(np.float32)),
            torch.from_numpy(np.pad(b, ((2, 2), (3, 3)), mode="edge")[None, None].astype(np.float32)),
        )[-1]
    assert runner.multiple == 16 and flow.shape == (60, 90, 2)
    assert np.allclose(flow, ref[0].numpy().transpose(1, 2, 0)[2:-2, 3:-3], atol=1e-3)


def test_shifted_validation_copy_keeps_the_flow_true():
    """The axial check of validation: frame 2 translated, the label shifted by the same (dx, dy),
    and a dy off by 1.5 px fits clearly worse (the copy really moves axially)."""
    import cv2

    from spinemotion.perception.training.train_raft import shifted_copy

    rng = np.random.default_rng(4)
    tex = cv2.GaussianBlur(rng.standard_normal((96, 96)).astype(np.float32), (0, 0), 1.5)
    tex = np.clip(128 + 40 * tex / tex.std(), 0, 255).astype(np.uint8)
    data = {
        "image0": tex[None].repeat(3, 0),
        "image1": tex[None].repeat(3, 0),
        "flow": np.zeros((3, 96, 96, 2), np.float16),
        "labels0": np.zeros((3, 96, 96), np.uint8),
    }
    out = shifted_copy(data, seed=2, max_px=3.0)
    gx, gy = np.meshgrid(np.arange(96, dtype=np.float32), np.arange(96, dtype=np.float32))
    inner = (slice(12, -12), slice(12, -12))
    assert np.abs(out["flow"][..., 1]).max() > 0.5  # some axial motion was drawn
    for i in range(3):
        f = out["flow"][i]
        assert np.allclose(f, f[0, 0])  # one translation per pair

        def fit(dy: float, i: int = i, f: np.ndarray = f) -> float:
            back = cv2.remap(
                out["image1"][i].astype(np.float32), gx + f[..., 0], gy + f[..., 1] + dy, cv2.INTER_LINEAR
            )
            return float(np.corrcoef(back[inner].ravel(), tex[inner].astype(np.float32).ravel())[0, 1])

        assert fit(0.0) > 0.97 and fit(1.5) < 0.8, i
    assert np.array_equal(out["image0"], data["image0"]) and not np.any(data["flow"])  # input untouched


def test_region_bias_loss_is_the_mean_flow_error_near_bone():
    from spinemotion.perception.training.train_raft import region_bias_loss

    flow = torch.randn(2, 2, 16, 16)
    near = torch.zeros(2, 16, 16)
    near[0, 4:8, 2:12] = 1.0  # the second crop has no bone: it adds nothing
    pred = flow.clone()
    pred[0, 0] += 0.3  # a lateral bias...
    pred[0, 1, 4:8, 2:7] += 1.0  # ...and an axial error on half of the region only
    pred[0, 1, 12:, :] += 5.0  # off the region: not the tracker's business
    pred.requires_grad_(True)
    loss = region_bias_loss(pred, flow, near)
    assert float(loss) == pytest.approx(0.5 * np.hypot(0.3, 0.5), rel=1e-5)
    loss.backward()
    assert pred.grad[0, :, 12:].abs().max() == 0 and pred.grad[0, :, 4:8, 2:12].abs().min() > 0
