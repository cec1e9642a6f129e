"""edgs: dense-initialised 3D Gaussian Splatting (EDGS) on CPU and CUDA."""
from edgs import _env  # noqa: F401  (must run before torch is imported)

__version__ = "0.1.0"
