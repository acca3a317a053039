"""Learned parts of patchflow: feature pyramid, coplanarity, view-selection and photometric scorers.

Owns the `nn.Module`s and the shipped-weights loader. It must not open any file other than the
weights next to it (`pipeline/weights/`), never downloads anything, and never runs PatchMatch
itself: the engine (`pipeline/patchmatch.py`, `pipeline/scoring.py`) calls
`PatchflowModel.extract / photometric_score / view_logits`.

Network scales are fixed to 1/8, 1/4, 1/2 of the input image (paper Sec. 3.1, s = 3, 2, 1);
each output is resized to exactly `scaled_size(H, W, scale)` so it matches the stage maps.

Switchable parts (paper ablation):
- backbone "unet" (2D U-Net, 64/32/16 channels, the paper) or "vgg" (shallow VGG + FPN lateral
  convolutions, PatchMatch-RL style, same output channels);
- support "coplanarity" (CSPN-style affinity CNN whose last layer is a 3x3 convolution with
  dilation 3, the paper) or "attention" (PatchMatch-RL's scaled dot-product attention between
  the centre feature and the 3x3 dilated supporting features).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from patchflow.pipeline.camera import NETWORK_SCALES, scaled_size  # noqa: F401 - NETWORK_SCALES re-exported

FEATURE_CHANNELS: tuple[int, ...] = (64, 32, 16)
"""Feature channels at 1/8, 1/4, 1/2 (PatchMatch-RL's pyramid)."""

NUM_SUPPORT = 9
"""Supporting pixels of the 3x3 pattern (row-major, centre at index 4)."""

NUM_PRIORS = 3
"""Geometric priors per pixel and source view fed to the view scorer: triangulation angle,
incidence angle, log depth ratio (see `pipeline/scoring.py`)."""

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = "patchflow_real.pt"


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """3x3 conv + LeakyReLU, no normalisation layer (batch statistics would make one view's
    features depend on the other images in the batch)."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=True),
        nn.LeakyReLU(0.1, inplace=True),
    )


def resize_to(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of (B, C, h, w) to `hw` unless it already has that size."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False)


def _upsample_cat(x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
    return torch.cat([resize_to(x, tuple(skip.shape[-2:])), skip], dim=1)


def input_planes(images: torch.Tensor) -> torch.Tensor:
    """Network input (B, 6, H, W) of images (B, 3, H, W) in [0, 1]: the image mapped to [-1, 1]
    and its local contrast (image minus its 5x5 box mean, x4). The contrast planes carry no
    brightness offset, so even an untrained network gives features whose correlation reacts to
    texture rather than to mean intensity (as NCC removes the mean)."""
    local = F.avg_pool2d(F.pad(images, (2, 2, 2, 2), mode="replicate"), 5, stride=1)
    return torch.cat([images * 2.0 - 1.0, (images - local) * 4.0], dim=1)


def centre_features(feat: torch.Tensor) -> torch.Tensor:
    """Subtract each image's per-channel spatial mean: (B, C, h, w) -> same. Removes the
    feature direction shared by all pixels (biases, global colour), which would otherwise make
    every pair of pixels correlate (the feature analogue of NCC's mean removal)."""
    return feat - feat.mean(dim=(-2, -1), keepdim=True)


def normalize_groups(feat: torch.Tensor, num_groups: int, eps: float = 1e-6) -> torch.Tensor:
    """Scale each of `num_groups` channel groups of features to L2 norm sqrt(C / G).

    feat: (B, C, h, w) float, C divisible by num_groups. Returns the same shape. The group-wise
    correlation of two such features (mean over a group's channels of the product, as
    `pipeline.scoring.support_correlation` computes it) is then their cosine in [-1, 1] at every
    scale, so one scorer MLP serves all scales.
    """
    b, c, h, w = feat.shape
    cg = c // num_groups
    g = feat.view(b, num_groups, cg, h, w)
    g = g * (math.sqrt(cg) / (g.norm(dim=2, keepdim=True) + eps))
    return g.view(b, c, h, w)


class UNetFeatures(nn.Module):
    """2D U-Net feature pyramid: encoder 8/16/32/64 channels down to 1/8, decoder with skips.

    forward(images (B, 3, H, W) in [0, 1]) -> [(B, 64, H/8, W/8), (B, 32, H/4, W/4), (B, 16, H/2, W/2)]
    (sizes before the exact resize done by `PatchflowModel.extract`).
    """

    def __init__(self, width: int = 8):
        super().__init__()
        w = width
        self.enc0 = nn.Sequential(_conv(6, w), _conv(w, w))  # 1
        self.enc1 = nn.Sequential(_conv(w, 2 * w, 2), _conv(2 * w, 2 * w))  # 1/2
        self.enc2 = nn.Sequential(_conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w))  # 1/4
        self.enc3 = nn.Sequential(_conv(4 * w, 8 * w, 2), _conv(8 * w, 8 * w))  # 1/8
        self.out3 = nn.Conv2d(8 * w, FEATURE_CHANNELS[0], 1)
        self.dec2 = _conv(8 * w + 4 * w, 4 * w)
        self.out2 = nn.Conv2d(4 * w, FEATURE_CHANNELS[1], 1)
        self.dec1 = _conv(4 * w + 2 * w, 2 * w)
        self.out1 = nn.Conv2d(2 * w, FEATURE_CHANNELS[2], 1)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = input_planes(images)
        e0 = self.enc0(x)
        e1 = self.enc1(e0)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(_upsample_cat(e3, e2))
        d1 = self.dec1(_upsample_cat(d2, e1))
        return [self.out3(e3), self.out2(d2), self.out1(d1)]


class VGGFPNFeatures(nn.Module):
    """Shallow VGG-style backbone with FPN lateral connections (PatchMatch-RL-like ablation).

    Same interface and output channels as `UNetFeatures`; no full-resolution encoder level and
    no concatenated skips (top-down addition instead).
    """

    def __init__(self, width: int = 8):
        super().__init__()
        w = width
        self.c1 = nn.Sequential(_conv(6, 2 * w, 2), _conv(2 * w, 2 * w))  # 1/2
        self.c2 = nn.Sequential(_conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w))  # 1/4
        self.c3 = nn.Sequential(_conv(4 * w, 8 * w, 2), _conv(8 * w, 8 * w))  # 1/8
        self.lat3 = nn.Conv2d(8 * w, 8 * w, 1)
        self.lat2 = nn.Conv2d(4 * w, 8 * w, 1)
        self.lat1 = nn.Conv2d(2 * w, 8 * w, 1)
        self.out3 = nn.Conv2d(8 * w, FEATURE_CHANNELS[0], 3, padding=1)
        self.out2 = nn.Conv2d(8 * w, FEATURE_CHANNELS[1], 3, padding=1)
        self.out1 = nn.Conv2d(8 * w, FEATURE_CHANNELS[2], 3, padding=1)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = input_planes(images)
        c1 = self.c1(x)
        c2 = self.c2(c1)
        c3 = self.c3(c2)
        p3 = self.lat3(c3)
        p2 = self.lat2(c2) + resize_to(p3, tuple(c2.shape[-2:]))
        p1 = self.lat1(c1) + resize_to(p2, tuple(c1.shape[-2:]))
        return [self.out3(p3), self.out2(p2), self.out1(p1)]


class CoplanarityNet(nn.Module):
    """CSPN-style affinity CNN: per scale, 9 coplanarity weights of the 3x3 dilation-3 supports.

    A small encoder-decoder on the image; the last layer of each scale's head is a 3x3
    convolution with dilation 3 (its receptive field matches the supporting-pixel locations),
    followed by a sigmoid. The centre weight (index 4) is fixed to 1 (a pixel is coplanar with
    itself).

    forward(images (B, 3, H, W) in [0, 1]) -> [(B, 9, ~H/8, ~W/8), (B, 9, ~H/4, ~W/4), (B, 9, ~H/2, ~W/2)]
    """

    def __init__(self, width: int = 8, dilation: int = 3):
        super().__init__()
        w = width
        self.e1 = nn.Sequential(_conv(6, 2 * w, 2), _conv(2 * w, 2 * w))  # 1/2
        self.e2 = nn.Sequential(_conv(2 * w, 3 * w, 2), _conv(3 * w, 3 * w))  # 1/4
        self.e3 = nn.Sequential(_conv(3 * w, 4 * w, 2), _conv(4 * w, 4 * w))  # 1/8
        self.d2 = _conv(4 * w + 3 * w, 3 * w)
        self.d1 = _conv(3 * w + 2 * w, 2 * w)
        self.head3 = nn.Conv2d(4 * w, NUM_SUPPORT, 3, padding=dilation, dilation=dilation)
        self.head2 = nn.Conv2d(3 * w, NUM_SUPPORT, 3, padding=dilation, dilation=dilation)
        self.head1 = nn.Conv2d(2 * w, NUM_SUPPORT, 3, padding=dilation, dilation=dilation)
        for head in (self.head3, self.head2, self.head1):
            nn.init.zeros_(head.weight)
            nn.init.constant_(head.bias, 1.0)  # start mostly "coplanar", like uniform support
        centre = torch.zeros(NUM_SUPPORT)
        centre[NUM_SUPPORT // 2] = 1.0
        self.register_buffer("_centre", centre.view(1, NUM_SUPPORT, 1, 1), persistent=False)

    def _out(self, logits: torch.Tensor) -> torch.Tensor:
        w = torch.sigmoid(logits)
        return w * (1 - self._centre) + self._centre

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = input_planes(images)
        e1 = self.e1(x)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        d2 = self.d2(_upsample_cat(e3, e2))
        d1 = self.d1(_upsample_cat(d2, e1))
        return [self._out(self.head3(e3)), self._out(self.head2(d2)), self._out(self.head1(d1))]


def attention_support_weights(feat: torch.Tensor, dilation: int = 3) -> torch.Tensor:
    """PatchMatch-RL support weights: scaled dot-product attention, centre vs 3x3 dilated supports.

    feat: (B, C, h, w) float features. Returns (B, 9, h, w) in [0, 1]: softmax over the 9
    supports of <f(p), f(q)> / sqrt(C), rescaled by its maximum so the best support gets 1
    (comparable range to coplanarity weights). Supports outside the image use zero features.
    """
    b, c, h, w = feat.shape
    patches = F.unfold(feat, 3, dilation=dilation, padding=dilation)  # B x (C*9) x (h*w)
    patches = patches.view(b, c, NUM_SUPPORT, h, w)
    logits = (patches * feat.unsqueeze(2)).sum(1) / math.sqrt(c)  # B x 9 x h x w
    att = torch.softmax(logits, dim=1)
    return att / att.amax(dim=1, keepdim=True).clamp_min(1e-12)


class MLP(nn.Module):
    """Pointwise MLP with a linear skip over the last dimension: (..., cin) -> (..., cout).

    out = mlp(x) + skip(x). The MLP's last layer starts at zero, so an untrained head is the
    linear skip initialised to `skip_init` on the first `skip_dims` inputs (the correlation
    groups): a usable "more correlation = better" scorer from the first training step, which
    gives the policy-gradient training a signal to start from.
    """

    def __init__(self, cin: int, hidden: int, cout: int, layers: int = 2, skip_init: float = 0.0,
                 skip_dims: int | None = None):
        super().__init__()
        mods: list[nn.Module] = []
        c = cin
        for _ in range(layers):
            mods += [nn.Linear(c, hidden), nn.LeakyReLU(0.1, inplace=True)]
            c = hidden
        mods.append(nn.Linear(c, cout))
        self.net = nn.Sequential(*mods)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.skip = nn.Linear(cin, cout)
        nn.init.zeros_(self.skip.weight)
        nn.init.zeros_(self.skip.bias)
        k = cin if skip_dims is None else skip_dims
        with torch.no_grad():
            self.skip.weight[:, :k] = skip_init / k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x) + self.skip(x)


class PatchflowModel(nn.Module):
    """All learned parts of patchflow behind the interface the engine calls.

    Args:
        backbone: "unet" (paper) or "vgg" (shallow VGG/FPN ablation).
        support: "coplanarity" (learned CSPN-style weights, paper) or "attention"
            (PatchMatch-RL dot-product attention over the features).
        num_groups: G, correlation groups (4).
        score_max: S_max, upper end of the photometric log-disbelief (PatchMatchOptions.score_max).
        num_priors: P, geometric priors per pixel and view for the view scorer.
        width: base channel width of the CNNs (8 gives the 8/16/32/64 encoder).
        hidden: hidden width of the two MLPs.
        support_dilation_px: dilation of the supporting pattern (3).
    """

    def __init__(
        self,
        backbone: Literal["unet", "vgg"] = "unet",
        support: Literal["coplanarity", "attention"] = "coplanarity",
        num_groups: int = 4,
        score_max: float = 4.0,
        num_priors: int = NUM_PRIORS,
        width: int = 8,
        hidden: int = 16,
        support_dilation_px: int = 3,
    ):
        super().__init__()
        if backbone not in ("unet", "vgg"):
            raise ValueError(f"backbone must be 'unet' or 'vgg', got {backbone!r}")
        if support not in ("coplanarity", "attention"):
            raise ValueError(f"support must be 'coplanarity' or 'attention', got {support!r}")
        for c in FEATURE_CHANNELS:
            if c % num_groups:
                raise ValueError(f"num_groups={num_groups} must divide every feature width {FEATURE_CHANNELS}")
        self.config = dict(
            backbone=backbone,
            support=support,
            num_groups=int(num_groups),
            score_max=float(score_max),
            num_priors=int(num_priors),
            width=int(width),
            hidden=int(hidden),
            support_dilation_px=int(support_dilation_px),
        )
        self.num_groups = int(num_groups)
        self.score_max = float(score_max)
        self.num_priors = int(num_priors)
        self.support_dilation_px = int(support_dilation_px)
        self.features = UNetFeatures(width) if backbone == "unet" else VGGFPNFeatures(width)
        self.coplanarity = CoplanarityNet(width, support_dilation_px) if support == "coplanarity" else None
        # Untrained: score = S_max * sigmoid(2 (4 - mean_g corr)) (corr sums over up to 9 supports,
        # ~4-7 for good matches), logits = 0.5 * mean_g corr.
        self.photometric = MLP(num_groups, hidden, 1, skip_init=-2.0)
        nn.init.constant_(self.photometric.skip.bias, 8.0)
        self.view_scorer = MLP(num_groups + num_priors, hidden, 1, skip_init=0.5, skip_dims=num_groups)

    # -- feature and coplanarity extraction -------------------------------------------------
    def extract(self, images: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Features and coplanarity of a batch of images at the 3 network scales.

        images: (B, 3, H, W) float RGB in [0, 1].
        Returns (features, coplanarity), lists over scales (1/8, 1/4, 1/2):
        features[s] (B, C_s, h_s, w_s) float32 with C = (64, 32, 16), each channel group
        scaled to norm sqrt(C_s / G) (group-wise correlation = cosine); coplanarity[s] (B, 9, h_s, w_s) in [0, 1] (row-major 3x3 supports,
        centre at 4); (h_s, w_s) = scaled_size(H, W, NETWORK_SCALES[s]).
        """
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
        H, W = int(images.shape[-2]), int(images.shape[-1])
        sizes = [scaled_size(H, W, s) for s in NETWORK_SCALES]
        feats = [
            normalize_groups(centre_features(resize_to(f, hw)), self.num_groups)
            for f, hw in zip(self.features(images), sizes)
        ]
        if self.coplanarity is not None:
            cops = [resize_to(c, hw).clamp(0.0, 1.0) for c, hw in zip(self.coplanarity(images), sizes)]
        else:
            cops = [attention_support_weights(f, self.support_dilation_px) for f in feats]
        return feats, cops

    # -- scorers ----------------------------------------------------------------------------
    def photometric_score(self, corr: torch.Tensor) -> torch.Tensor:
        """Photometric log-disbelief of a candidate from its aggregated group-wise correlation.

        corr: (..., G) float, coplanarity- and view-weighted group-wise correlation (paper Eq. 2).
        Returns (...) float in [0, score_max]: 0 = perfect match, score_max = no agreement.
        """
        if corr.shape[-1] != self.num_groups:
            raise ValueError(f"corr last dim must be G={self.num_groups}, got {tuple(corr.shape)}")
        return self.score_max * torch.sigmoid(self.photometric(corr).squeeze(-1))

    def view_logits(self, corr: torch.Tensor, priors: torch.Tensor) -> torch.Tensor:
        """Unnormalised log-probability that a source view sees a pixel (view-selection policy).

        corr: (..., G) float, support-aggregated group-wise correlation with that source view at
        the current plane; priors: (..., P) float geometric priors (same leading shape).
        Returns (...) float logits; the engine takes softmax / top-k over the view dimension.
        """
        if corr.shape[-1] != self.num_groups:
            raise ValueError(f"corr last dim must be G={self.num_groups}, got {tuple(corr.shape)}")
        if priors.shape[-1] != self.num_priors:
            raise ValueError(f"priors last dim must be P={self.num_priors}, got {tuple(priors.shape)}")
        if priors.shape[:-1] != corr.shape[:-1]:
            priors = priors.expand(*corr.shape[:-1], self.num_priors)
        return self.view_scorer(torch.cat([corr, priors.to(corr.dtype)], dim=-1)).squeeze(-1)


def save_weights(model: PatchflowModel, path: str | Path, meta: dict | None = None) -> None:
    """Write `model`'s config and state dict (CPU tensors) to `path` (loadable with weights_only)."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save({"config": dict(model.config), "state_dict": state, "meta": dict(meta or {})}, str(path))


def model_from_file(path: str | Path, device: str | torch.device = "cpu") -> PatchflowModel:
    """Build a `PatchflowModel` from a file written by `save_weights` (weights_only=True)."""
    blob = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or "state_dict" not in blob or "config" not in blob:
        raise ValueError(f"{path}: not a patchflow weights file (needs 'config' and 'state_dict')")
    model = PatchflowModel(**blob["config"])
    model.load_state_dict(blob["state_dict"])
    return model.to(device).eval()


def load_pretrained(device: str | torch.device = "cpu", name: str = DEFAULT_WEIGHTS) -> PatchflowModel:
    """The shipped model (trained on patchflow's synthetic scenes), in eval mode on `device`.

    Loads `pipeline/weights/<name>`; no network access. Raises FileNotFoundError naming the
    expected path when the weights are missing (e.g. a source checkout without the weights).
    """
    path = WEIGHTS_DIR / name
    if not path.is_file():
        found = sorted(p.name for p in WEIGHTS_DIR.glob("*.pt")) if WEIGHTS_DIR.is_dir() else []
        raise FileNotFoundError(
            f"patchflow weights not found at {path} (found: {found or 'none'}); reinstall patchflow "
            "with its package data, or train them with `patchflow train` and copy the result there, "
            "or use scorer 'ncc', which needs no weights"
        )
    return model_from_file(path, device)
