"""Process-wide settings that must be in place before torch is imported.

PyTorch's OpenMP threads with the default (active) wait policy are pathological on
the small shared machines we target (see docs/performance.md): set PASSIVE unless the
user chose otherwise.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("KMP_BLOCKTIME", "0")
