"""LPIPS-VGG (Zhang et al. 2018, v0.1) without torchvision and without downloads.

Two user-supplied files are needed:
* the torchvision VGG16 ImageNet weights `vgg16-397923af.pth` (keys `features.<i>.weight/bias`);
* the LPIPS v0.1 linear heads `vgg.pth` (keys `lin<l>.model.1.weight`, or the renamed `<l>.1.weight`
  of other ports), five (1, C, 1, 1) tensors for C = 64, 128, 256, 512, 512.

They are looked up, in order, at: the explicit `weights` argument (a folder holding both files, or
"BACKBONE.pth,HEADS.pth"), the environment variable EDGS_LPIPS_VGG (same syntax), and the torch hub
cache ($TORCH_HOME/hub/checkpoints or ~/.cache/torch/hub/checkpoints). The check happens before any
network is built; when a file is missing `find_lpips_weights` says why and no number is produced.

Network: input x in [0,1] (3DGS protocol, `input_range="zero_one"`) or mapped to [-1,1] first
(`"minus_one_one"`, the lpips package with normalize=True); scaling layer (x - shift) / scale;
VGG16 features up to relu5_3, taps after relu1_2, relu2_2, relu3_3, relu4_3, relu5_3; each tap
unit-normalised over channels (eps 1e-10); squared difference; 1x1 linear head; spatial mean; sum.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

BACKBONE_FILE = "vgg16-397923af.pth"
HEADS_FILE = "vgg.pth"
ENV_VAR = "EDGS_LPIPS_VGG"

# VGG16 "D" configuration; 'M' = 2x2 max-pool. Layer indices follow torchvision's `features`.
_VGG16_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
_TAPS = (3, 8, 15, 22, 29)  # indices of relu1_2, relu2_2, relu3_3, relu4_3, relu5_3
TAP_CHANNELS = (64, 128, 256, 512, 512)
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


@dataclass
class LpipsWeights:
    backbone: Path | None
    heads: Path | None
    reason: str = ""

    @property
    def available(self) -> bool:
        return self.backbone is not None and self.heads is not None


def _hub_dir() -> Path:
    torch_home = os.environ.get("TORCH_HOME") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "torch")
    return Path(torch_home) / "hub" / "checkpoints"


def _resolve(spec: str, where: str) -> LpipsWeights:
    if "," in spec:
        backbone, heads = (Path(p.strip()).expanduser() for p in spec.split(",", 1))
    else:
        folder = Path(spec).expanduser()
        if not folder.is_dir():
            return LpipsWeights(None, None, f"{where}: {folder} is not a folder (expected a folder with "
                                f"{BACKBONE_FILE} and {HEADS_FILE}, or 'BACKBONE.pth,HEADS.pth')")
        backbone, heads = folder / BACKBONE_FILE, folder / HEADS_FILE
    missing = [str(p) for p in (backbone, heads) if not p.is_file()]
    if missing:
        return LpipsWeights(None, None, f"{where}: missing {', '.join(missing)}")
    return LpipsWeights(backbone, heads)


def find_lpips_weights(weights: str | Path | None = None) -> LpipsWeights:
    """Locate the two weight files (never downloads). `.available` False -> `.reason` says why."""
    if weights:
        return _resolve(str(weights), "--lpips-weights")
    if os.environ.get(ENV_VAR):
        return _resolve(os.environ[ENV_VAR], ENV_VAR)
    hub = _hub_dir()
    found = _resolve(str(hub), "torch hub cache")
    if found.available:
        return found
    return LpipsWeights(None, None, f"LPIPS-VGG weights not supplied: pass --lpips-weights DIR (with {BACKBONE_FILE} "
                        f"and the lpips v0.1 {HEADS_FILE}), set {ENV_VAR}, or place them in {hub}")


def _vgg16_features() -> nn.Sequential:
    layers: list[nn.Module] = []
    channels = 3
    for item in _VGG16_CFG:
        if item == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(channels, item, kernel_size=3, padding=1), nn.ReLU(inplace=False)]
            channels = item
    return nn.Sequential(*layers)


class LpipsVGG(nn.Module):
    """LPIPS with a VGG16 backbone; forward(x, y) on (B,3,H,W) images -> (B,) distances."""

    def __init__(self, input_range: str = "zero_one"):
        super().__init__()
        if input_range not in ("zero_one", "minus_one_one"):
            raise ValueError(f"input_range must be zero_one or minus_one_one, not {input_range}")
        self.input_range = input_range
        self.features = _vgg16_features()
        self.heads = nn.ModuleList(nn.Conv2d(c, 1, kernel_size=1, bias=False) for c in TAP_CHANNELS)
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1))

    def load_weight_files(self, backbone: Path, heads: Path) -> "LpipsVGG":
        vgg = torch.load(backbone, map_location="cpu", weights_only=True)
        feats = {k[len("features."):]: v for k, v in vgg.items() if k.startswith("features.")}
        self.features.load_state_dict(feats, strict=True)
        lin = torch.load(heads, map_location="cpu", weights_only=True)
        head_state = {}
        for key, value in lin.items():
            match = re.match(r"^(?:lin)?(\d+)\.(?:model\.)?\d+\.weight$", key)
            if match:
                head_state[f"{match.group(1)}.weight"] = value
        self.heads.load_state_dict(head_state, strict=True)
        return self

    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _TAPS:
                out.append(x)
                if i == _TAPS[-1]:
                    break
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        if self.input_range == "minus_one_one":
            x, y = 2 * x - 1, 2 * y - 1
        x = (x - self.shift) / self.scale
        y = (y - self.shift) / self.scale
        total = 0.0
        for head, fx, fy in zip(self.heads, self._taps(x), self._taps(y)):
            nx = fx / (torch.sqrt((fx * fx).sum(dim=1, keepdim=True)) + 1e-10)
            ny = fy / (torch.sqrt((fy * fy).sum(dim=1, keepdim=True)) + 1e-10)
            total = total + head((nx - ny) ** 2).mean(dim=(2, 3))
        return total.reshape(-1)


class LpipsMetric:
    """Callable LPIPS on (H, W, 3) images in [0, 1] (numpy uint8/float or torch), float result."""

    def __init__(self, weights: LpipsWeights, input_range: str = "zero_one", device="cpu"):
        if not weights.available:
            raise FileNotFoundError(weights.reason)
        self.device = torch.device(device)
        self.net = LpipsVGG(input_range).load_weight_files(weights.backbone, weights.heads).to(self.device).eval()

    @torch.no_grad()
    def __call__(self, image, reference) -> float:
        from edgs.eval.metrics import to_float64

        x = to_float64(image).float().permute(2, 0, 1)[None].to(self.device)
        y = to_float64(reference).float().permute(2, 0, 1)[None].to(self.device)
        return float(self.net(x, y)[0])


def build_lpips(weights: str | Path | None = None, input_range: str = "zero_one", device="cpu"):
    """(LpipsMetric or None, reason). Looks the files up first; builds the network only if both exist."""
    found = find_lpips_weights(weights)
    if not found.available:
        return None, found.reason
    try:
        return LpipsMetric(found, input_range, device), ""
    except Exception as exc:  # wrong/corrupt files: report, never crash the evaluation
        return None, f"LPIPS weights unusable ({found.backbone}, {found.heads}): {exc}"
