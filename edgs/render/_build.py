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
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCES = ("raster.cpp", "project.h", "project_lanes.h", "composite_avx512.h", "ssim.cpp")
FLAGS = ("-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=c++17", "-fno-math-errno", "-fno-trapping-math")
LIB_NAME = "libedgs_kernels.so"
# The portable compositing loops instead of the AVX-512 ones (csrc/composite_avx512.h); also chosen by
# EDGS_PORTABLE_COMPOSITING=1 in the environment. Tests build both and compare them.
PORTABLE_COMPOSITING = ("-DEDGS_PORTABLE_COMPOSITING",)
# The scalar float projection + SH (one Gaussian at a time, as the double path) instead of the 8-lane one
# (csrc/project_lanes.h); also chosen by EDGS_SCALAR_PROJECTION=1 in the environment. Tests compare them.
SCALAR_PROJECTION = ("-DEDGS_SCALAR_PROJECTION",)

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


def source_dir() -> Path:
    """The package's kernel sources (edgs/render/csrc)."""
    return Path(__file__).with_name("csrc")


def build_key(compiler: str, src_dir: Path | None = None, defines: tuple = ()) -> str:
    """Hash of the sources in `src_dir` (default: the package's), the flags (with `defines`), the compiler
    and the CPU."""
    h = hashlib.sha256()
    src_dir = source_dir() if src_dir is None else Path(src_dir)
    for name in SOURCES:
        h.update(name.encode())
        h.update((src_dir / name).read_bytes())
    h.update(" ".join(FLAGS + tuple(defines)).encode())
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = compiler
    h.update(version.encode())
    h.update(_cpu_flags().encode())
    return h.hexdigest()[:20]


def _build(compiler: str, target: Path, src_dir: Path, defines: tuple = ()) -> None:
    from edgs.io.files import atomic_path

    with atomic_path(target) as tmp:
        cmd = [compiler, *FLAGS, *defines, "-o", str(tmp), str(src_dir / "raster.cpp"), str(src_dir / "ssim.cpp")]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the CPU kernels failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")


def build_library(src_dir: Path, compiler: str | None = None, defines: tuple = ()) -> Path:
    """The shared library built from the kernel sources in `src_dir` (cached by build_key), with the
    extra compiler `defines` (e.g. PORTABLE_COMPOSITING).

    Any folder holding SOURCES works: the package's own, or an earlier revision's for A/B benchmarks."""
    compiler = compiler or _compiler()
    if compiler is None:
        raise RuntimeError("no C++ compiler found (install g++ or set $CXX)")
    defines = tuple(defines)
    key = build_key(compiler, src_dir, defines)
    target = cache_dir() / key / LIB_NAME
    if not target.exists():
        try:
            _build(compiler, target, Path(src_dir), defines)
        except OSError:  # cache not writable: build under the temporary directory instead
            target = Path(tempfile.gettempdir()) / f"edgs-kernels-{os.getuid()}" / key / LIB_NAME
            if not target.exists():
                _build(compiler, target, Path(src_dir), defines)
    return target


def abi_signature(src_dir: Path | None = None) -> str:
    """The kernels' C interface (every `extern "C"` declaration, whitespace normalised): two source
    trees with the same signature can be driven by the same Python bindings."""
    src_dir = source_dir() if src_dir is None else Path(src_dir)
    decls = []
    for name in SOURCES:
        text = (src_dir / name).read_text()
        for match in re.finditer(r'extern "C"([^{;]*)', text):
            decls.append(" ".join(match.group(1).replace("\\", " ").split()))
    return "\n".join(decls)


def _env_defines() -> tuple:
    return ((PORTABLE_COMPOSITING if os.environ.get("EDGS_PORTABLE_COMPOSITING") else ())
            + (SCALAR_PROJECTION if os.environ.get("EDGS_SCALAR_PROJECTION") else ()))


def _native_macros(compiler: str) -> str:
    """The compiler's predefined macros with -march=native ("" where that fails)."""
    try:
        return subprocess.run([compiler, "-march=native", "-dM", "-E", "-x", "c++", os.devnull],
                              capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def compositing_path(defines: tuple | None = None, compiler: str | None = None) -> str:
    """"avx512" where kernels built with `defines` (default: as load() builds them) composite with the
    AVX-512 loops (the compiler targets AVX-512 F, VL and BW with -march=native), else "portable"."""
    defines = _env_defines() if defines is None else tuple(defines)
    compiler = compiler or _compiler()
    if compiler is None or PORTABLE_COMPOSITING[0] in defines:
        return "portable"
    macros = _native_macros(compiler)
    found = all(f"#define __{isa}__ 1" in macros for isa in ("AVX512F", "AVX512VL", "AVX512BW", "BMI2"))
    return "avx512" if found else "portable"


def projection_path(defines: tuple | None = None, compiler: str | None = None) -> str:
    """"lanes" where kernels built with `defines` (default: as load() builds them) project float Gaussians
    8 at a time (csrc/project_lanes.h: the compiler targets AVX2 and FMA), else "scalar"."""
    defines = _env_defines() if defines is None else tuple(defines)
    compiler = compiler or _compiler()
    if compiler is None or SCALAR_PROJECTION[0] in defines:
        return "scalar"
    macros = _native_macros(compiler)
    return "lanes" if all(f"#define __{isa}__ 1" in macros for isa in ("AVX2", "FMA")) else "scalar"


def load() -> ctypes.CDLL | None:
    """The kernel library (built if needed), or None with the reason in `error()`."""
    if _state["lib"] is not None or _state["error"] is not None:
        return _state["lib"]
    try:
        import torch  # noqa: F401  (its libgomp must be loaded first so that we share one OpenMP runtime)

        if os.environ.get("EDGS_DISABLE_KERNELS"):
            raise RuntimeError("disabled by EDGS_DISABLE_KERNELS")
        _state["lib"] = ctypes.CDLL(str(build_library(source_dir(), defines=_env_defines())))
    except Exception as exc:  # noqa: BLE001 - any failure means "use the fallback"
        _state["error"] = f"{type(exc).__name__}: {exc}"
    return _state["lib"]


def error() -> str | None:
    return _state["error"]
