"""The two networks, in torch, for training and ONNX export.

`UNet`: a four-level U-Net (Ronneberger et al. 2015) with `base` channels at full resolution, one
bone-surface logit per pixel. `RAFTSmall`: RAFT (Teed & Deng, ECCV 2020) in its small variant,
slimmed for a CPU budget: feature and context encoders at 1/8 resolution, an all-pairs correlation
pyramid looked up in a radius around the current flow, a convolutional GRU that iterates flow
updates, and bilinear 8x upsampling of the flow (RAFT-small does the same). Channel widths are
smaller than the paper's (see the model card) so that segmentation plus flow fit 33 ms per frame.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (the PyTorch convention)
from torch import nn


def conv_bn(i: int, o: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(i, o, k, stride, k // 2, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True)
    )


class UNet(nn.Module):
    """Stride-2 stem, `levels` U-Net levels from `base` channels at 1/2 resolution, and a
    sub-pixel (PixelShuffle) head back to full resolution: a full-resolution first level costs most
    of a small U-Net's time on a CPU and adds little for a 3-pixel-thick bone line."""

    def __init__(self, base: int = 16, levels: int = 3) -> None:
        super().__init__()
        widths = [base * 2**i for i in range(levels)]
        self.stem = conv_bn(1, base, stride=2)
        self.down = nn.ModuleList()
        prev = base
        for w in widths:
            self.down.append(nn.Sequential(conv_bn(prev, w), conv_bn(w, w)))
            prev = w
        self.bottom = nn.Sequential(conv_bn(prev, prev), conv_bn(prev, prev))
        self.up = nn.ModuleList()
        for w in reversed(widths):
            self.up.append(nn.Sequential(conv_bn(prev + w, w), conv_bn(w, w)))
            prev = w
        self.head = nn.Sequential(nn.Conv2d(prev + 1 * 4, 4, 3, padding=1), nn.PixelShuffle(2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        image = x
        x = self.stem(x)
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
            x = F.max_pool2d(x, 2)
        x = self.bottom(x)
        for block, skip in zip(self.up, reversed(skips), strict=True):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        # the full-resolution pixels, folded into 4 channels, let the head place the line exactly
        return self.head(torch.cat([x, F.pixel_unshuffle(image, 2)], dim=1))


# --- RAFT-small ------------------------------------------------------------------------------------


class ResBlock(nn.Module):
    def __init__(self, i: int, o: int, stride: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(i, o, 3, stride, 1)
        self.c2 = nn.Conv2d(o, o, 3, 1, 1)
        self.n1, self.n2 = nn.InstanceNorm2d(o), nn.InstanceNorm2d(o)
        self.skip = nn.Conv2d(i, o, 1, stride) if stride != 1 or i != o else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.n1(self.c1(x)))
        y = F.relu(self.n2(self.c2(y)))
        return F.relu(self.skip(x) + y)


class Encoder(nn.Module):
    """Image → features at 1/8 resolution (RAFT's SmallEncoder, narrower)."""

    def __init__(self, out: int, widths: tuple[int, int, int] = (16, 24, 32)) -> None:
        super().__init__()
        a, b, c = widths
        self.stem = nn.Sequential(nn.Conv2d(1, a, 5, 2, 2), nn.InstanceNorm2d(a), nn.ReLU(inplace=True))
        self.l1, self.l2, self.l3 = ResBlock(a, a, 2), ResBlock(a, b, 2), ResBlock(b, c, 1)
        self.out = nn.Conv2d(c, out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.l3(self.l2(self.l1(self.stem(x)))))


def coords_grid(b: int, h: int, w: int, device: torch.device) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=0).float()[None].expand(b, -1, -1, -1)


def tent(positions: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear weights (..., K, size) of sampling a length-`size` axis at `positions` (..., K);
    zero outside, pixel centres at integers (grid_sample's align_corners=True, zero padding)."""
    grid = torch.arange(size, dtype=positions.dtype, device=positions.device)
    return torch.relu(1.0 - torch.abs(positions[..., None] - grid))


class CorrPyramid:
    """RAFT's all-pairs correlation volume, pooled into `levels`, sampled in a (2r+1)^2 window
    around the current flow. The bilinear lookup is written as two small matrix products with
    "tent" weights, Wy @ C @ Wx^T, instead of grid_sample: ONNX Runtime's GridSample over H*W tiny
    correlation images costs several milliseconds per iteration, batched MatMul a fraction of it."""

    def __init__(self, f1: torch.Tensor, f2: torch.Tensor, levels: int, radius: int) -> None:
        b, d, h, w = f1.shape
        corr = torch.matmul(f1.reshape(b, d, h * w).transpose(1, 2), f2.reshape(b, d, h * w)) / d**0.5
        corr = corr.reshape(b * h * w, 1, h, w)
        self.pyramid = [corr[:, 0]]
        for _ in range(levels - 1):
            corr = F.avg_pool2d(corr, 2, stride=2)
            self.pyramid.append(corr[:, 0])
        self.shape = (b, h, w)
        self.delta = torch.linspace(-radius, radius, 2 * radius + 1, device=f1.device)

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        b, h, w = self.shape
        centre = coords.permute(0, 2, 3, 1).reshape(b * h * w, 2)
        out = []
        for i, corr in enumerate(self.pyramid):
            ch, cw = corr.shape[-2:]
            wx = tent(centre[:, 0:1] / 2**i + self.delta, cw)  # (M, K, w_i)
            wy = tent(centre[:, 1:2] / 2**i + self.delta, ch)  # (M, K, h_i)
            window = torch.matmul(torch.matmul(wy, corr), wx.transpose(1, 2))  # (M, K_y, K_x)
            out.append(window.reshape(b, h, w, -1))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


class UpdateBlock(nn.Module):
    """Motion encoder (correlation + current flow) and a ConvGRU step with a flow head. The GRU's
    update and reset gates share one convolution (one kernel launch instead of two)."""

    def __init__(self, corr_ch: int, hidden: int, context: int, motion: int = 24) -> None:
        super().__init__()
        self.hidden = hidden
        self.convc = nn.Conv2d(corr_ch, 32, 1)
        self.convf1 = nn.Conv2d(2, 16, 7, padding=3)
        self.convf2 = nn.Conv2d(16, 16, 3, padding=1)
        self.conv = nn.Conv2d(32 + 16, motion - 2, 3, padding=1)
        gru_in = motion + context
        self.convzr = nn.Conv2d(hidden + gru_in, 2 * hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + gru_in, hidden, 3, padding=1)
        self.head = nn.Sequential(
            nn.Conv2d(hidden, 32, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(32, 2, 3, padding=1)
        )

    def forward(self, h: torch.Tensor, ctx: torch.Tensor, corr: torch.Tensor, flow: torch.Tensor):
        c = F.relu(self.convc(corr))
        f = F.relu(self.convf2(F.relu(self.convf1(flow))))
        motion = torch.cat([F.relu(self.conv(torch.cat([c, f], 1))), flow], 1)
        x = torch.cat([ctx, motion], 1)
        zr = torch.sigmoid(self.convzr(torch.cat([h, x], 1)))
        z, r = zr[:, : self.hidden], zr[:, self.hidden :]
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)))
        h = (1 - z) * h + z * q
        return h, self.head(h)


class RAFTSmall(nn.Module):
    """Inputs two grey images (N, 1, H, W) in [0, 255], H a multiple of 8 and W of 8 * `pool_x`;
    returns the list of flow estimates (N, 2, H, W) in pixels, one per iteration (the last is the
    answer).

    `pool_x` averages that many columns before the encoders. B-mode pixels are anisotropic (about
    0.15 mm per column, 0.27 mm per row, and the lateral point-spread is 4+ columns wide), so
    pooling 2 columns gives near-square pixels, as RAFT's natural-image design assumes, loses little
    lateral detail and halves the cost; the flow is scaled back to full-resolution pixels.

    `blur_y` (pixels, Gaussian sigma) smooths each column before the encoders. Why: simulated and
    real B-mode speckle is about one row tall (row autocorrelation 0.25 at a 1-row lag, ~0 at 2,
    against 0.44 at 3 columns), far finer than the 8-row feature cells, so an axial shift of a few
    rows decorrelates the texture at every cell offset and the correlation cannot place it between
    cells; the models trained without it learned lateral motion and never axial."""

    def __init__(
        self,
        feat: int = 48,
        hidden: int = 32,
        context: int = 16,
        levels: int = 2,
        radius: int = 3,
        iters: int = 5,
        pool_x: int = 1,
        blur_y: float = 0.0,
    ) -> None:
        super().__init__()
        self.hidden, self.context, self.levels, self.radius, self.iters = (
            hidden,
            context,
            levels,
            radius,
            iters,
        )
        self.pool_x = int(pool_x)
        self.blur_y = float(blur_y)
        if self.blur_y > 0:
            half = max(1, round(3 * self.blur_y))
            taps = torch.exp(-0.5 * (torch.arange(-half, half + 1.0) / self.blur_y) ** 2)
            self.register_buffer("column_kernel", (taps / taps.sum()).view(1, 1, -1, 1), persistent=False)
        self.fnet = Encoder(feat)
        self.cnet = Encoder(hidden + context)
        self.update = UpdateBlock(levels * (2 * radius + 1) ** 2, hidden, context)

    def prepare(self, image: torch.Tensor) -> torch.Tensor:
        """[0, 255] grey → the encoders' input: scaled to [-1, 1], columns pooled, rows smoothed."""
        x = 2 * (image / 255.0) - 1
        if self.pool_x > 1:
            x = F.avg_pool2d(x, (1, self.pool_x))
        if self.blur_y > 0:
            half = self.column_kernel.shape[2] // 2
            x = F.conv2d(F.pad(x, (0, 0, half, half), mode="replicate"), self.column_kernel)
        return x

    def forward(
        self, image1: torch.Tensor, image2: torch.Tensor, iters: int | None = None, last_only: bool = False
    ) -> list[torch.Tensor]:
        x1, x2 = self.prepare(image1), self.prepare(image2)
        b = x1.shape[0]
        fmaps = self.fnet(torch.cat([x1, x2], 0))
        corr = CorrPyramid(fmaps[:b], fmaps[b:], self.levels, self.radius)
        c = self.cnet(x1)
        h, ctx = torch.tanh(c[:, : self.hidden]), F.relu(c[:, self.hidden :])
        _, _, hh, ww = fmaps.shape
        coords0 = coords_grid(b, hh, ww, x1.device)
        coords1 = coords0.clone()
        out = []
        n = iters or self.iters
        up = (8, 8 * self.pool_x)  # feature cells → full-resolution pixels (rows, columns)
        scale = torch.tensor([float(up[1]), float(up[0])], device=x1.device).view(1, 2, 1, 1)
        for i in range(n):
            coords1 = coords1.detach()
            h, delta = self.update(h, ctx, corr(coords1), coords1 - coords0)
            coords1 = coords1 + delta
            if not last_only or i == n - 1:
                flow = F.interpolate(coords1 - coords0, scale_factor=up, mode="bilinear", align_corners=True)
                out.append(flow * scale)
        return out


class RAFTExport(nn.Module):
    """The ONNX face of RAFTSmall: `image1`, `image2` → `flow` (the last iteration only)."""

    def __init__(self, net: RAFTSmall, iters: int | None = None) -> None:
        super().__init__()
        self.net = net
        self.iters = iters

    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> torch.Tensor:
        return self.net(image1, image2, iters=self.iters, last_only=True)[-1]
