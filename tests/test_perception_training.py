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
