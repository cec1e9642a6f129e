"""RoMa adapter: weight resolution (no download ever), output conversion, optional real model."""
import importlib.util

import numpy as np
import pytest
import torch

from edgs.errors import EdgsError
from edgs.init.matchers.roma import DINOV2_FILE, ROMA_FILE, RomaMatcher, normalized_to_pixels, resolve_weights


@pytest.fixture
def empty_hub(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.delenv("EDGS_ROMA_WEIGHTS", raising=False)
    monkeypatch.delenv("EDGS_DINOV2_WEIGHTS", raising=False)
    return tmp_path


def test_missing_weights_error_names_files_and_places(empty_hub):
    with pytest.raises(EdgsError) as err:
        RomaMatcher()
    msg = str(err.value)
    assert ROMA_FILE in msg and DINOV2_FILE in msg
    assert "EDGS_ROMA_WEIGHTS" in msg and "EDGS_DINOV2_WEIGHTS" in msg and str(empty_hub / "hub") in msg
    with pytest.raises(EdgsError, match="nope.pth"):
        resolve_weights(roma_weights=str(empty_hub / "nope.pth"))


def test_weights_found_from_env_and_hub_cache(empty_hub, monkeypatch):
    roma = empty_hub / "r.pth"
    roma.write_bytes(b"x")
    hub = empty_hub / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    (hub / DINOV2_FILE).write_bytes(b"x")
    monkeypatch.setenv("EDGS_ROMA_WEIGHTS", str(roma))
    assert resolve_weights() == (roma, hub / DINOV2_FILE)
    explicit = empty_hub / "d.pth"
    explicit.write_bytes(b"x")
    assert resolve_weights(dinov2_weights=str(explicit))[1] == explicit


@pytest.mark.skipif(importlib.util.find_spec("romatch") is not None, reason="romatch installed")
def test_without_romatch_a_clear_error(empty_hub, monkeypatch):
    for env, name in (("EDGS_ROMA_WEIGHTS", "r.pth"), ("EDGS_DINOV2_WEIGHTS", "d.pth")):
        (empty_hub / name).write_bytes(b"x")
        monkeypatch.setenv(env, str(empty_hub / name))
    with pytest.raises(EdgsError, match="romatch"):
        RomaMatcher()


class _FakeRoma:
    """romatch's symmetric output format for a known affine map b = a * 0.5 + (10, 4) (pixels)."""

    def __init__(self, h=24, w=32):
        self.h, self.w = h, w

    def match(self, im_a, im_b, device=None):
        wa, ha = im_a.size
        wb, hb = im_b.size
        h, w = self.h, self.w
        xs = -1 + (2 * np.arange(w) + 1) / w
        ys = -1 + (2 * np.arange(h) + 1) / h
        gx, gy = np.meshgrid(xs, ys)
        ax, ay = (gx + 1) * wa / 2, (gy + 1) * ha / 2  # pixel coordinates in a
        bx, by = ax * 0.5 + 10, ay * 0.5 + 4
        b_norm = np.stack([bx / wb * 2 - 1, by / hb * 2 - 1], -1)
        q = np.concatenate([np.stack([gx, gy], -1), b_norm], -1)
        s = np.concatenate([np.stack([gx, gy], -1), np.stack([gx, gy], -1)], -1)  # B->A: identity
        warp = np.concatenate([q, s], axis=1)[None]
        cert = np.full((1, h, 2 * w), 0.9)
        cert[0, 0, 0] = 0.2
        return torch.from_numpy(warp).float(), torch.from_numpy(cert).float()


def test_output_conversion_to_edgs_pixels():
    np.testing.assert_allclose(normalized_to_pixels(np.array([-1 + 1 / 8, 1 - 1 / 6]), 8, 6), [0.5, 5.5])
    matcher = RomaMatcher(model=_FakeRoma())
    a = np.zeros((48, 64, 3), np.float32)
    b = np.zeros((60, 80, 3), np.float32)
    warp, conf = matcher.match(a, b)
    assert warp.shape == (48, 64, 2) and conf.shape == (48, 64)
    gx, gy = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_allclose(warp[..., 0][inner], (gx * 0.5 + 10)[inner], atol=1e-3)
    np.testing.assert_allclose(warp[..., 1][inner], (gy * 0.5 + 4)[inner], atol=1e-3)
    assert np.allclose(conf[10:-2, 10:-2], 0.9, atol=1e-5) and conf.max() <= 1 and conf[0, 0] < 0.5
    (w_ab, _), (w_ba, c_ba) = matcher.match_both(a, b)
    assert w_ba.shape == (60, 80, 2)


@pytest.mark.skipif(importlib.util.find_spec("romatch") is None, reason="romatch not installed (optional extra)")
def test_random_roma_model_runs_on_a_tiny_pair(monkeypatch):
    import romatch
    from romatch.models.matcher import RegressionMatcher
    from romatch.models.transformer import vit_large

    # random weights: a DINOv2 state dict from a fresh ViT-L, RoMa's own heads left at init
    dinov2 = vit_large(img_size=518, patch_size=14, init_values=1.0, ffn_layer="mlp", block_chunks=0).state_dict()
    original = RegressionMatcher.load_state_dict
    monkeypatch.setattr(RegressionMatcher, "load_state_dict", lambda self, sd, strict=True: original(self, sd, strict=False))
    model = romatch.roma_outdoor("cpu", weights={}, dinov2_weights=dinov2, coarse_res=112, upsample_res=112,
                                 amp_dtype=torch.float32, use_custom_corr=False)
    warp, conf = RomaMatcher(model=model).match(np.random.rand(40, 56, 3), np.random.rand(40, 56, 3))
    assert warp.shape == (40, 56, 2) and np.all((conf >= 0) & (conf <= 1))
