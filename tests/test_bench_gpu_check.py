"""bench/gpu_check.py, the script run first on a CUDA machine, exercised here on the two CPU backends so
that it cannot rot while no GPU is lent; its tolerances must catch a real disagreement."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from edgs.render import cpu

pytestmark = pytest.mark.skipif(not cpu.available(), reason="no C++ compiler for the CPU kernels")


def _gpu_check():
    path = Path(__file__).resolve().parents[1] / "bench" / "gpu_check.py"
    spec = importlib.util.spec_from_file_location("gpu_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cpu_backends_agree_within_the_gpu_checks_tolerances():
    rows = _gpu_check().compare("cpu", "cpu", "reference", "cpu")
    assert len(rows) == 3 and all(row["ok"] for row in rows), rows


def test_the_check_fails_when_a_backend_is_off(monkeypatch):
    check = _gpu_check()
    original = check.render_with_grads

    def scaled(backend, *args, **kwargs):
        image, alpha, radii, grads = original(backend, *args, **kwargs)
        if backend == "reference":
            grads = {k: v * 1.05 for k, v in grads.items()}  # 5 % off: beyond the 2 % gradient tolerance
        return image, alpha, radii, grads

    monkeypatch.setattr(check, "render_with_grads", scaled)
    assert not any(row["ok"] for row in check.compare("cpu", "cpu", "reference", "cpu"))


def test_without_cuda_it_says_so_and_exits_2(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    assert _gpu_check().main(["--skip-train"]) == 2
    assert "no CUDA device" in capsys.readouterr().out
