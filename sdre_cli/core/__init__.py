"""Pure numeric core: kinematics, dynamics, Riccati, interpolation, the integrator.

Nothing here does I/O or knows of YAML, Parquet or the CLI.

Numba caches compiled kernels on disk, but it invalidates a cached function
only when its *own* source file changes, not when a callee in another file
does. The cache therefore lives in a directory keyed by a hash of the whole
core's source, so an edit anywhere in the core never runs a stale kernel.
Set ``NUMBA_CACHE_DIR`` to override the location.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from numba.core import config as _numba_config


def _cache_dir() -> str:
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "sdre" / f"numba-{digest.hexdigest()[:16]}")


if not os.environ.get("NUMBA_CACHE_DIR"):
    _numba_config.CACHE_DIR = _cache_dir()


def kernel_is_cached() -> bool:
    """True when numba's on-disk cache holds the compiled simulation kernel for this core's source."""
    cache = Path(_numba_config.CACHE_DIR or _cache_dir())
    return any(cache.rglob("engine.simulate_kernel-*.nbi"))
