"""The kernel build: sources of another tree (an earlier revision) build and run beside the package's own,
and their C interface is compared before the current bindings drive them (bench_rasterize --baseline)."""
from __future__ import annotations

import shutil

import pytest
import torch

from edgs.render import _build, cpu

pytestmark = pytest.mark.skipif(not cpu.available(), reason="no C++ compiler for the CPU kernels")


def test_the_abi_signature_lists_every_kernel_and_notices_a_changed_argument(tmp_path):
    signature = _build.abi_signature()
    for name in ("project_fwd", "project_bwd", "bin_count", "bin_fill", "raster_fwd", "raster_bwd",
                 "ssim_fwd", "ssim_bwd"):
        assert f"edgs_{name}_##SUF(" in signature, name
    for name in _build.SOURCES:
        shutil.copy(_build.source_dir() / name, tmp_path / name)
    assert _build.abi_signature(tmp_path) == signature
    assert _build.build_key("g++", tmp_path) == _build.build_key("g++")  # same sources, same cached library
    text = (tmp_path / "ssim.cpp").read_text().replace("T scale, T* scratch", "T scale, int extra, T* scratch")
    (tmp_path / "ssim.cpp").write_text(text)
    assert _build.abi_signature(tmp_path) != signature
    assert _build.build_key("g++", tmp_path) != _build.build_key("g++")


def test_use_library_swaps_the_kernels_for_the_block_and_restores_them():
    from edgs.render.ssim import fused_ssim

    gen = torch.Generator().manual_seed(0)
    x, y = torch.rand(1, 3, 40, 50, generator=gen), torch.rand(1, 3, 40, 50, generator=gen)
    own = cpu.kernel("ssim_fwd", torch.float32)
    other = _build.build_library(_build.source_dir())  # the same sources: the same results expected
    with cpu.use_library(other):
        inside = cpu.kernel("ssim_fwd", torch.float32)
        value_inside = fused_ssim(x, y)
    assert inside is not own  # a fresh binding was used in the block
    assert cpu.kernel("ssim_fwd", torch.float32) is own
    assert torch.equal(value_inside, fused_ssim(x, y))
