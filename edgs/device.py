"""Which torch device a command runs on."""
from __future__ import annotations

import torch

from edgs.errors import EdgsError


def pick_device(device: str = "auto") -> torch.device:
    """The torch device named by `device`: "auto" (or "") is CUDA when present, else the CPU;
    "cpu", "cuda" and "cuda:i" are taken as given (EdgsError when CUDA is asked for but absent)."""
    if device in ("", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise EdgsError(f"device '{device}' requested but CUDA is not available")
    return torch.device(device)
