"""LPIPS-VGG wiring with random weights in temporary files, and the missing-weights path."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from edgs.eval import lpips as lp


def _write_random_weights(folder, heads_style="lpips", seed=0):
    """A torchvision-layout VGG16 state dict (incl. classifier keys to ignore) and lpips heads."""
    g = torch.Generator().manual_seed(seed)
    feats = lp._vgg16_features()
    state = {}
    for name, tensor in feats.state_dict().items():
        fan_in = tensor[0].numel() if tensor.dim() > 1 else 1
        state[f"features.{name}"] = torch.randn(tensor.shape, generator=g) * (2.0 / fan_in) ** 0.5
    state["classifier.0.weight"] = torch.zeros(4, 4)
    torch.save(state, folder / lp.BACKBONE_FILE)
    heads = {}
    for i, c in enumerate(lp.TAP_CHANNELS):
        key = f"lin{i}.model.1.weight" if heads_style == "lpips" else f"{i}.1.weight"
        heads[key] = torch.rand(1, c, 1, 1, generator=g)  # LPIPS heads are non-negative
    torch.save(heads, folder / lp.HEADS_FILE)
    return folder


@pytest.fixture()
def random_lpips(tmp_path):
    _write_random_weights(tmp_path)
    metric, reason = lp.build_lpips(str(tmp_path))
    assert metric is not None, reason
    return metric


def _images(seed=0, h=32, w=32):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    b = np.clip(a + 0.2 * rng.standard_normal((h, w, 3)), 0, 1).astype(np.float32)
    return a, b


def test_identical_images_give_zero(random_lpips):
    a, _ = _images()
    assert abs(random_lpips(a, a)) < 1e-7


def test_symmetric_and_positive(random_lpips):
    a, b = _images(1)
    d_ab, d_ba = random_lpips(a, b), random_lpips(b, a)
    assert d_ab > 1e-4
    assert abs(d_ab - d_ba) < 1e-6 * max(1.0, d_ab)


def test_more_noise_is_farther(random_lpips):
    a, b = _images(2)
    c = np.clip(a + 3 * (b - a), 0, 1)
    assert random_lpips(a, c) > random_lpips(a, b)


def test_weights_are_really_used(tmp_path):
    """Layer taps and heads load from the files: a hand computation of the first tap alone."""
    _write_random_weights(tmp_path)
    heads = torch.load(tmp_path / lp.HEADS_FILE)
    for i in range(1, 5):  # keep only the relu1_2 head
        heads[f"lin{i}.model.1.weight"].zero_()
    torch.save(heads, tmp_path / lp.HEADS_FILE)
    metric, _ = lp.build_lpips(str(tmp_path))
    a, b = _images(3)
    vgg = torch.load(tmp_path / lp.BACKBONE_FILE)

    def relu1_2(img):
        x = torch.from_numpy(img).permute(2, 0, 1)[None]
        x = (x - torch.tensor(lp._SHIFT).view(1, 3, 1, 1)) / torch.tensor(lp._SCALE).view(1, 3, 1, 1)
        x = torch.relu(torch.nn.functional.conv2d(x, vgg["features.0.weight"], vgg["features.0.bias"], padding=1))
        x = torch.relu(torch.nn.functional.conv2d(x, vgg["features.2.weight"], vgg["features.2.bias"], padding=1))
        return x / (x.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)

    d = (relu1_2(a) - relu1_2(b)) ** 2
    expected = float((d * heads["lin0.model.1.weight"]).sum(1).mean())
    assert abs(metric(a, b) - expected) < 1e-5 * max(1.0, expected)


def test_renamed_head_keys_and_comma_syntax(tmp_path):
    _write_random_weights(tmp_path, heads_style="renamed")
    spec = f"{tmp_path / lp.BACKBONE_FILE},{tmp_path / lp.HEADS_FILE}"
    metric, reason = lp.build_lpips(spec)
    assert metric is not None, reason


def test_missing_weights_reported_not_computed(tmp_path, monkeypatch):
    monkeypatch.delenv(lp.ENV_VAR, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "no_torch_home"))
    metric, reason = lp.build_lpips(None)
    assert metric is None and lp.ENV_VAR in reason and "--lpips-weights" in reason
    (tmp_path / "half").mkdir()
    torch.save({}, tmp_path / "half" / lp.HEADS_FILE)
    metric, reason = lp.build_lpips(str(tmp_path / "half"))
    assert metric is None and lp.BACKBONE_FILE in reason
    # the environment variable is honoured, and the hub cache is the last resort
    _write_random_weights(tmp_path)
    monkeypatch.setenv(lp.ENV_VAR, str(tmp_path))
    assert lp.find_lpips_weights().available
    monkeypatch.delenv(lp.ENV_VAR)
    hub = tmp_path / "th" / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    _write_random_weights(hub)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    assert lp.find_lpips_weights().available


def test_corrupt_weights_give_a_reason(tmp_path):
    (tmp_path / lp.BACKBONE_FILE).write_bytes(b"not a checkpoint")
    (tmp_path / lp.HEADS_FILE).write_bytes(b"nope")
    metric, reason = lp.build_lpips(str(tmp_path))
    assert metric is None and "unusable" in reason


def test_minus_one_one_range_differs(tmp_path):
    _write_random_weights(tmp_path)
    m01, _ = lp.build_lpips(str(tmp_path), "zero_one")
    m11, _ = lp.build_lpips(str(tmp_path), "minus_one_one")
    a, b = _images(4)
    assert abs(m01(a, b) - m11(a, b)) > 1e-6
    assert abs(m11(a, a)) < 1e-7
