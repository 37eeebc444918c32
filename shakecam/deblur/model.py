"""Ghost-DeblurGAN-style generator, double-scale patch discriminator and the losses (issue 3).

Generator (:class:`GhostDeblurGenerator`), after Ghost-DeblurGAN (Liu et al. 2022) =
DeblurGAN-v2's FPN generator with a GhostNet backbone, reduced for grayscale tag
crops and one CPU core:

- **Input**: space-to-depth (``pixel_unshuffle``, 2x2 pixels -> 4 channels at 1/2,
  lossless); no convolution runs at full resolution (ghost-v2).
- **Backbone**: a 3x3 stem conv + half-instance norm at 1/2, then GhostNet bottlenecks
  (:class:`GhostBottleneck`: a Ghost module = primary 1x1 conv + cheap 3x3 depthwise
  conv on its output, concatenated; a 3x3 depthwise stride-2 conv between the two
  Ghost modules when downsampling; a residual shortcut) down to 1/8.
- **Half-instance normalisation** (HINet): instance norm on half of the channels
  inside every bottleneck, the other half untouched.
- **Feature pyramid**: 1x1 laterals, top-down nearest upsampling + add, all levels
  upsampled (nearest) to 1/2 and concatenated, a Ghost module, a 3x3 conv to 4
  channels and depth-to-space (``pixel_shuffle``) to the full-resolution residual.
  No transposed convolutions. :meth:`GhostDeblurGenerator.fuse` folds this linear part
  into one 1x1 conv per level for inference.
- **Output**: ``clamp(tanh(f) + x, -1, 1)`` on ``x`` scaled to [-1, 1]; the last conv
  is zero-initialised so the untrained network is the identity.

:class:`GhostDeblurGeneratorV1` (models/deblur/ghost-v1.pt, loadable): full-resolution
stem and final convs, 1/16, per-level Ghost heads.

Input sizes must be multiples of the generator's ``stride`` (ghost-v2: 8, ghost-v1: 16);
:func:`shakecam.deblur.train.load_deblur_fn` pads.

Discriminator (:class:`DoubleScaleDiscriminator`): two PatchGAN discriminators, on
the image and on its 2x average-pooled version. Adversarial loss: RaGAN-LS
(:func:`ragan_ls_d_loss`, :func:`ragan_ls_g_loss`). Content loss
(:class:`ContentLoss`): L1 + FFT L1 + Sobel-edge L1 + (1 - SSIM), no pretrained
weights (no perceptual VGG loss).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["GeneratorConfig", "GeneratorConfigV1", "GhostModule", "GhostBottleneck", "HalfInstanceNorm",
           "GhostDeblurGenerator", "GhostDeblurGeneratorV1", "ARCHS", "build_generator",
           "PatchDiscriminator", "DoubleScaleDiscriminator", "ContentLoss", "ragan_ls_d_loss",
           "ragan_ls_g_loss", "ssim", "count_params"]


@dataclass
class GeneratorConfigV1:
    """Widths of the ghost-v1 generator (:class:`GhostDeblurGeneratorV1`; stored with the weights)."""

    stem: int = 8
    widths: tuple = (16, 32, 48, 64)       # backbone channels at 1/2, 1/4, 1/8, 1/16
    expand: float = 2.0                     # bottleneck hidden = expand * in channels
    depth: tuple = (1, 1, 1, 2)             # blocks per stage (the first one strides)
    fpn: int = 24                           # pyramid channels
    head: int = 12                          # per-level head channels
    smooth: int = 24
    final: int = 8                          # channels of the full-resolution conv

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "GeneratorConfigV1":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k != "arch"})


class HalfInstanceNorm(nn.Module):
    """Instance norm (affine) on the first half of the channels; the rest passes."""

    def __init__(self, c: int):
        super().__init__()
        self.h = c // 2
        self.norm = nn.InstanceNorm2d(self.h, affine=True)

    def forward(self, x):
        # group_norm with one group per channel = instance norm (biased variance, same eps), but one
        # kernel instead of instance_norm's reshape + batch_norm + copies (3-10x faster on one core)
        a = F.group_norm(x[:, : self.h], self.h, self.norm.weight, self.norm.bias, self.norm.eps)
        return torch.cat([a, x[:, self.h:]], dim=1)


class GhostModule(nn.Module):
    """GhostNet module: primary conv to ceil(cout / 2) maps + cheap depthwise conv of them, concatenated."""

    def __init__(self, cin: int, cout: int, k: int = 1, dw: int = 3, relu: bool = True):
        super().__init__()
        self.cout = cout
        init = math.ceil(cout / 2)
        act = nn.ReLU(inplace=True) if relu else nn.Identity()
        self.primary = nn.Sequential(nn.Conv2d(cin, init, k, 1, k // 2, bias=True), act)
        act2 = nn.ReLU(inplace=True) if relu else nn.Identity()
        self.cheap = nn.Sequential(nn.Conv2d(init, init, dw, 1, dw // 2, groups=init, bias=True), act2)

    def forward(self, x):
        y = self.primary(x)
        out = torch.cat([y, self.cheap(y)], dim=1)
        return out if out.shape[1] == self.cout else out[:, : self.cout]


class GhostBottleneck(nn.Module):
    """GhostNet bottleneck with half-instance norm: ghost(expand) [-> dw stride 2] -> HIN -> ghost(project) + shortcut."""

    def __init__(self, cin: int, mid: int, cout: int, stride: int = 1):
        super().__init__()
        self.g1 = GhostModule(cin, mid, relu=True)
        self.dw = (nn.Conv2d(mid, mid, 3, 2, 1, groups=mid, bias=True) if stride == 2 else nn.Identity())
        self.norm = HalfInstanceNorm(mid)
        self.g2 = GhostModule(mid, cout, relu=False)
        if stride == 1 and cin == cout:
            self.short = nn.Identity()
        else:
            self.short = nn.Sequential(
                nn.Conv2d(cin, cin, 3, stride, 1, groups=cin, bias=True),
                nn.Conv2d(cin, cout, 1, bias=True))

    def forward(self, x):
        return self.g2(self.norm(self.dw(self.g1(x)))) + self.short(x)


class GhostDeblurGeneratorV1(nn.Module):
    """ghost-v1 (kept to load models/deblur/ghost-v1.pt): full-resolution stem and final convs, 8-16 ms/crop.

    Grayscale (N, 1, H, W) in [-1, 1] -> same shape in [-1, 1]; H, W multiples of 16.
    """

    stride = 16
    arch = "ghost-v1"

    def __init__(self, config: GeneratorConfigV1 | None = None):
        super().__init__()
        c = config or GeneratorConfigV1()
        self.config = c
        self.stem = nn.Sequential(nn.Conv2d(1, c.stem, 3, 1, 1), nn.ReLU(inplace=True))
        stages = []
        cin = c.stem
        for i, (w, d) in enumerate(zip(c.widths, c.depth)):
            if i == 0:  # full -> 1/2: a plain strided conv (depthwise convs at full resolution are slow on CPU)
                blocks = [nn.Conv2d(cin, w, 3, 2, 1), HalfInstanceNorm(w), nn.ReLU(inplace=True)]
            else:
                blocks = [GhostBottleneck(cin, int(cin * c.expand), w, stride=2)]
            for _ in range(d - 1):
                blocks.append(GhostBottleneck(w, int(w * c.expand), w, stride=1))
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList([nn.Conv2d(w, c.fpn, 1) for w in c.widths])
        self.heads = nn.ModuleList([GhostModule(c.fpn, c.head, k=1, dw=3) for _ in c.widths])
        self.smooth = nn.Sequential(
            GhostModule(len(c.widths) * c.head, c.smooth, k=1, dw=3),
            GhostModule(c.smooth, c.smooth, k=1, dw=3),
            nn.Conv2d(c.smooth, c.stem, 1))
        self.final = nn.Sequential(
            nn.Conv2d(c.stem, c.final, 3, 1, 1), nn.ReLU(inplace=True),
            nn.Conv2d(c.final, 1, 3, 1, 1))
        nn.init.zeros_(self.final[-1].weight)
        nn.init.zeros_(self.final[-1].bias)

    def forward(self, x):
        f0 = self.stem(x)
        feats = []
        h = f0
        for s in self.stages:
            h = s(h)
            feats.append(h)
        # top-down pyramid
        p = self.lateral[-1](feats[-1])
        pyr = [p]
        for i in range(len(feats) - 2, -1, -1):
            p = self.lateral[i](feats[i]) + F.interpolate(p, size=feats[i].shape[-2:], mode="nearest")
            pyr.insert(0, p)
        size = feats[0].shape[-2:]
        maps = [self.heads[0](pyr[0])]
        for i in range(1, len(pyr)):
            maps.append(F.interpolate(self.heads[i](pyr[i]), size=size, mode="nearest"))
        y = self.smooth(torch.cat(maps, dim=1))
        y = F.interpolate(y, size=x.shape[-2:], mode="nearest")
        f = self.final(y + f0)
        return torch.clamp(torch.tanh(f) + x, -1.0, 1.0)


@dataclass
class GeneratorConfig:
    """Widths of the ghost-v2 generator (:class:`GhostDeblurGenerator`; stored with the weights)."""

    arch: str = "ghost-v2"
    widths: tuple = (16, 32, 64)           # channels at 1/2 (stem), 1/4, 1/8
    expand: float = 2.0                     # bottleneck hidden = expand * in channels
    depth: tuple = (1, 1, 2)                # blocks per stage (stage 0: the stem conv; the first block strides)
    fpn: int = 24                           # pyramid channels
    head: int = 0                           # per-level Ghost head channels (0: no heads, the pyramid maps as they are)
    smooth: int = 24
    n_smooth: int = 1                       # Ghost modules after the concatenation

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "GeneratorConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


class GhostDeblurGenerator(nn.Module):
    """ghost-v2: grayscale (N, 1, H, W) in [-1, 1] -> same shape in [-1, 1]; H, W multiples of ``stride`` (8).

    No convolution at full resolution: the input is space-to-depth'ed (``pixel_unshuffle``,
    lossless: 2x2 pixels -> 4 channels at 1/2) into a 3x3 stem conv + half-instance norm,
    GhostNet bottlenecks (with half-instance norm) down to 1/8, the FPN (1x1 laterals,
    nearest upsampling + add, optional Ghost heads per level, nearest upsampling to 1/2,
    concatenation, a Ghost module),
    a zero-initialised 3x3 conv to 4 channels at 1/2 and depth-to-space
    (``pixel_shuffle``) back to one full-resolution channel ``f``; output
    ``clamp(tanh(f) + x, -1, 1)``. 24 convolutions and 11 concatenations per call after :meth:`fuse` (v1: 46 and 30); 24 k parameters.
    """

    arch = "ghost-v2"

    def __init__(self, config: GeneratorConfig | None = None):
        super().__init__()
        c = config or GeneratorConfig()
        self.config = c
        self.stride = 2 ** len(c.widths)   # 1/2 (space-to-depth) then one stride-2 stage per further width
        w0 = c.widths[0]
        stem = [nn.Conv2d(4, w0, 3, 1, 1), HalfInstanceNorm(w0), nn.ReLU(inplace=True)]
        stem += [GhostBottleneck(w0, int(w0 * c.expand), w0, stride=1) for _ in range(c.depth[0] - 1)]
        self.stem = nn.Sequential(*stem)
        stages = []
        cin = w0
        for w, d in zip(c.widths[1:], c.depth[1:]):
            blocks = [GhostBottleneck(cin, int(cin * c.expand), w, stride=2)]
            blocks += [GhostBottleneck(w, int(w * c.expand), w, stride=1) for _ in range(d - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stages = nn.ModuleList(stages)
        self.lateral = nn.ModuleList([nn.Conv2d(w, c.fpn, 1) for w in c.widths])
        if c.head:
            self.heads = nn.ModuleList([GhostModule(c.fpn, c.head, k=1, dw=3) for _ in c.widths])
        else:
            self.heads = nn.ModuleList([nn.Identity() for _ in c.widths])
        cat = len(c.widths) * (c.head or c.fpn)
        self.smooth = nn.Sequential(*[GhostModule(cat if i == 0 else c.smooth, c.smooth, k=1, dw=3)
                                      for i in range(c.n_smooth)])
        self.out = nn.Conv2d(c.smooth if c.n_smooth else cat, 4, 3, 1, 1)   # 4 = 2x2 sub-pixels of the full-resolution output
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def train(self, mode: bool = True):
        if mode:
            self._fused = None  # the weights may change: drop the folded inference weights
        return super().train(mode)

    @torch.no_grad()
    def fuse(self) -> "GhostDeblurGenerator":
        """Fold the linear FPN into the first smoothing module's 1x1 conv (inference only; eval mode).

        Without heads the pyramid is linear up to that conv: ``W [p1, up(p2), up(p3)] + b``
        with ``p_k = L_k f_k + b_k + up(p_(k+1))`` equals ``z1 + c`` where
        ``z_k = (sum_(j<=k) W_j) L_k f_k + up(z_(k+1))`` (nearest upsampling commutes with
        1x1 convs and repeats constants). Three 1x1 convs to 12 channels replace three
        laterals, the 24-channel upsamplings, the 72-channel concatenation and the 72->12
        conv (same output up to float rounding). No-op with heads or without smoothing.
        """
        c = self.config
        self._fused = None
        if c.head or not c.n_smooth:
            return self
        conv = self.smooth[0].primary[0]
        w = conv.weight[:, :, 0, 0]                       # (o, n_levels * fpn)
        ws = w.split(c.fpn, dim=1)
        acc = torch.zeros_like(ws[0])
        fused = []
        bias = conv.bias.clone()
        for k, lat in enumerate(self.lateral):
            acc = acc + ws[k]
            a = acc @ lat.weight[:, :, 0, 0]              # (o, w_k)
            bias = bias + acc @ lat.bias
            fused.append(a[:, :, None, None].contiguous(memory_format=torch.channels_last))
        self._fused = (fused, bias)
        self.stem[0].to(memory_format=torch.contiguous_format)
        return self

    def forward(self, x):
        fast = getattr(self, "_fused", None) is not None and not self.training
        h = self.stem(F.pixel_unshuffle(x, 2))
        if fast:  # plain-layout stem conv (4 input channels: 2.5x faster than channels-last), then channels-last
            h = h.contiguous(memory_format=torch.channels_last)
        feats = [h]
        for s in self.stages:
            h = s(h)
            feats.append(h)
        if fast:
            fused, bias = self._fused
            z = F.conv2d(feats[-1], fused[-1])
            for k in range(len(feats) - 2, -1, -1):
                z = F.conv2d(feats[k], fused[k], bias if k == 0 else None) + F.interpolate(
                    z, size=feats[k].shape[-2:], mode="nearest")
            g0 = self.smooth[0]
            y = g0.primary[1](z)                          # the module's activation
            y = torch.cat([y, g0.cheap(y)], dim=1)[:, : g0.cout]
            y = self.smooth[1:](y)
            f = F.pixel_shuffle(self.out(y).contiguous(), 2)
            return f.tanh_().add_(x).clamp_(-1.0, 1.0)
        p = self.lateral[-1](feats[-1])
        pyr = [p]
        for i in range(len(feats) - 2, -1, -1):
            p = self.lateral[i](feats[i]) + F.interpolate(p, size=feats[i].shape[-2:], mode="nearest")
            pyr.append(p)
        pyr.reverse()
        size = feats[0].shape[-2:]
        maps = [self.heads[0](pyr[0])]
        for i in range(1, len(pyr)):
            maps.append(F.interpolate(self.heads[i](pyr[i]), size=size, mode="nearest"))
        # contiguous: pixel_shuffle of a channels-last map is 4x slower than of a plain one
        f = F.pixel_shuffle(self.out(self.smooth(torch.cat(maps, dim=1))).contiguous(), 2)
        return torch.clamp(torch.tanh(f) + x, -1.0, 1.0)


#: generator classes by ``config["arch"]`` of a checkpoint (no "arch": ghost-v1)
ARCHS = {"ghost-v1": (GhostDeblurGeneratorV1, GeneratorConfigV1), "ghost-v2": (GhostDeblurGenerator, GeneratorConfig)}


def build_generator(config: dict | None = None) -> nn.Module:
    """The generator of a stored config dict (``arch`` "ghost-v2"; a dict without ``arch`` is ghost-v1)."""
    if config is None:
        return GhostDeblurGenerator()
    cls, cfg = ARCHS[config.get("arch", "ghost-v1")]
    return cls(cfg.from_dict(config))


def count_params(m: nn.Module) -> int:
    return int(sum(p.numel() for p in m.parameters()))


# --------------------------------------------------------------------------- discriminator


class PatchDiscriminator(nn.Module):
    """PatchGAN: 4x4 convs (stride 2, 2, 1, 1), instance norm, LeakyReLU; one score per patch."""

    def __init__(self, cin: int = 1, width: int = 32):
        super().__init__()
        w = width
        self.net = nn.Sequential(
            nn.Conv2d(cin, w, 4, 2, 1), nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(w, 2 * w, 4, 2, 1), nn.InstanceNorm2d(2 * w, affine=True), nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(2 * w, 4 * w, 4, 1, 1), nn.InstanceNorm2d(4 * w, affine=True), nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(4 * w, 1, 4, 1, 1))

    def forward(self, x):
        return self.net(x)


class DoubleScaleDiscriminator(nn.Module):
    """Patch discriminators at full and half resolution: returns a list of score maps."""

    def __init__(self, width: int = 16):
        super().__init__()
        self.full = PatchDiscriminator(1, width)
        self.halfres = PatchDiscriminator(1, width)

    def forward(self, x):
        return [self.full(x), self.halfres(F.avg_pool2d(x, 2))]


def ragan_ls_d_loss(real: list, fake: list) -> torch.Tensor:
    """Relativistic average least-squares loss of the discriminator (per scale, summed)."""
    loss = 0.0
    for r, f in zip(real, fake):
        loss = loss + 0.5 * (torch.mean((r - f.mean() - 1) ** 2) + torch.mean((f - r.mean() + 1) ** 2))
    return loss


def ragan_ls_g_loss(real: list, fake: list) -> torch.Tensor:
    """Relativistic average least-squares loss of the generator (per scale, summed)."""
    loss = 0.0
    for r, f in zip(real, fake):
        loss = loss + 0.5 * (torch.mean((r - f.mean() + 1) ** 2) + torch.mean((f - r.mean() - 1) ** 2))
    return loss


# --------------------------------------------------------------------------- content loss


def _gauss_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    g = torch.exp(-((torch.arange(size) - size // 2) ** 2) / (2 * sigma ** 2)).float()
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]


def ssim(a: torch.Tensor, b: torch.Tensor, window: torch.Tensor | None = None) -> torch.Tensor:
    """Mean SSIM of (N, 1, H, W) images in [0, 1] (Gaussian window 11, sigma 1.5, valid region)."""
    w = _gauss_window().to(a) if window is None else window
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mu_a, mu_b = F.conv2d(a, w), F.conv2d(b, w)
    saa = F.conv2d(a * a, w) - mu_a ** 2
    sbb = F.conv2d(b * b, w) - mu_b ** 2
    sab = F.conv2d(a * b, w) - mu_a * mu_b
    m = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2))
    return m.mean()


class ContentLoss(nn.Module):
    """``w_l1 * L1 + w_fft * L1(rfft2) + w_edge * L1(Sobel) + w_ssim * (1 - SSIM)`` on [-1, 1] images.

    ``forward`` returns (total, dict of the terms as floats).
    """

    def __init__(self, w_l1: float = 1.0, w_fft: float = 0.05, w_edge: float = 0.5, w_ssim: float = 0.5):
        super().__init__()
        self.w = dict(l1=w_l1, fft=w_fft, edge=w_edge, ssim=w_ssim)
        sx = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 4.0
        self.register_buffer("sobel", torch.stack([sx, sx.t()])[:, None])
        self.register_buffer("window", _gauss_window())

    def forward(self, out: torch.Tensor, target: torch.Tensor):
        l1 = F.l1_loss(out, target)
        fo, ft = torch.fft.rfft2(out, norm="ortho"), torch.fft.rfft2(target, norm="ortho")
        fft = F.l1_loss(torch.view_as_real(fo), torch.view_as_real(ft))
        edge = F.l1_loss(F.conv2d(out, self.sobel), F.conv2d(target, self.sobel))
        s = ssim((out + 1) / 2, (target + 1) / 2, self.window)
        total = self.w["l1"] * l1 + self.w["fft"] * fft + self.w["edge"] * edge + self.w["ssim"] * (1 - s)
        return total, {"l1": l1.item(), "fft": fft.item(), "edge": edge.item(), "ssim": s.item()}
