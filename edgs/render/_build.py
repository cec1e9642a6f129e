"""Compile-on-first-use of the C++ kernels (edgs/render/csrc) into a cached shared library.

The library is built with the system C++ compiler (g++ by default, `$CXX` to override)
with `-O3 -march=native -fopenmp` and cached under `$EDGS_CACHE_DIR` (default
`$XDG_CACHE_HOME/edgs` or `~/.cache/edgs`) in a folder keyed by a hash of the sources,
the flags, the compiler version and the CPU's flags, so a new CPU or a source change
rebuilds. The build writes to a temporary name and renames it (safe with concurrent
processes). No build-time torch extension is involved; loading uses ctypes.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCES = ("raster.cpp", "project.h", "ssim.cpp")
FLAGS = ("-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=c++17", "-fno-math-errno", "-fno-trapping-math")
LIB_NAME = "libedgs_kernels.so"

_state: dict = {"lib": None, "error": None}


def cache_dir() -> Path:
    root = os.environ.get("EDGS_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "edgs"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() + platform.machine()


def _compiler() -> str | None:
    cxx = os.environ.get("CXX", "g++")
    return shutil.which(cxx)


def build_key(compiler: str) -> str:
    h = hashlib.sha256()
    src_dir = Path(__file__).with_name("csrc")
    for name in SOURCES:
        h.update(name.encode())
        h.update((src_dir / name).read_bytes())
    h.update(" ".join(FLAGS).encode())
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = compiler
    h.update(version.encode())
    h.update(_cpu_flags().encode())
    return h.hexdigest()[:20]


def _build(compiler: str, target: Path) -> None:
    src_dir = Path(__file__).with_name("csrc")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=LIB_NAME + ".", suffix=".tmp", dir=target.parent)
    os.close(fd)
    cmd = [compiler, *FLAGS, "-o", tmp, str(src_dir / "raster.cpp"), str(src_dir / "ssim.cpp")]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the CPU kernels failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load() -> ctypes.CDLL | None:
    """The kernel library (built if needed), or None with the reason in `error()`."""
    if _state["lib"] is not None or _state["error"] is not None:
        return _state["lib"]
    try:
        import torch  # noqa: F401  (its libgomp must be loaded first so that we share one OpenMP runtime)

        if os.environ.get("EDGS_DISABLE_KERNELS"):
            raise RuntimeError("disabled by EDGS_DISABLE_KERNELS")
        compiler = _compiler()
        if compiler is None:
            raise RuntimeError("no C++ compiler found (install g++ or set $CXX)")
        key = build_key(compiler)
        target = cache_dir() / key / LIB_NAME
        if not target.exists():
            try:
                _build(compiler, target)
            except OSError:  # cache not writable: build under the temporary directory instead
                target = Path(tempfile.gettempdir()) / f"edgs-kernels-{os.getuid()}" / key / LIB_NAME
                if not target.exists():
                    _build(compiler, target)
        _state["lib"] = ctypes.CDLL(str(target))
    except Exception as exc:  # noqa: BLE001 - any failure means "use the fallback"
        _state["error"] = f"{type(exc).__name__}: {exc}"
    return _state["lib"]


def error() -> str | None:
    return _state["error"]
