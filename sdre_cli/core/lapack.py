"""scipy's LAPACK and BLAS bindings for numba, without scipy.linalg's Python package.

Numba's compiled ``np.linalg`` calls (the kernel's plant inverse, the inertia check's
eigenvalues) reach LAPACK through the Cython modules ``scipy.linalg.cython_lapack`` and
``scipy.linalg.cython_blas``. The first cached function a process loads makes numba import them
(``numba.np.linalg.ensure_blas``), and the import statement brings in the whole of
``scipy.linalg`` first: 0.15 to 0.4 s of start-up in every process (the CLI, and each worker of
a study), of which the two extension modules are a few milliseconds.

:func:`preload` loads the two extension modules alone, under their own names, before numba asks:
numba then finds them in ``sys.modules`` and binds the same LAPACK and BLAS functions, so no
number changes. ``scipy.linalg`` itself still imports normally when something uses it (the gain
table's fallback solver): its own import finds the two modules already loaded, and a one-shot
import hook (:class:`_AttachToLinalg`) then sets them as its attributes, as the normal import
would have. Whenever anything about the layout is unexpected, nothing is preloaded and numba
imports them the usual way.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
from pathlib import Path

MODULES = ("cython_blas", "cython_lapack")
"""The extension modules of ``scipy.linalg`` that numba's LAPACK and BLAS calls use (BLAS first:
the LAPACK one imports it)."""


def _extension(directory: Path, name: str) -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = directory / f"{name}{suffix}"
        if path.is_file():
            return path
    return None


class _AttachToLinalg:
    """A one-shot ``sys.meta_path`` finder: when ``scipy.linalg`` is imported after :func:`preload`,
    the preloaded modules become its attributes once its ``__init__`` has run (an import of a
    submodule sets that attribute on its parent; these were loaded without the parent)."""

    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name != "scipy.linalg":
            return None
        if cls in sys.meta_path:
            sys.meta_path.remove(cls)
        spec = importlib.util.find_spec(name)  # the normal finders, now that this one is gone
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        run = spec.loader.exec_module

        def exec_module(module) -> None:
            run(module)
            for sub in MODULES:
                if f"{name}.{sub}" in sys.modules:
                    setattr(module, sub, sys.modules[f"{name}.{sub}"])

        spec.loader.exec_module = exec_module  # this spec's own loader object only
        return spec


def preload() -> bool:
    """Load :data:`MODULES` into ``sys.modules`` without running ``scipy/linalg/__init__.py``;
    True when both are loaded (now or before), False when it left them to the normal import."""
    if "scipy.linalg" in sys.modules:  # imported already: nothing to save
        return True
    spec = importlib.util.find_spec("scipy")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return False
    directory = Path(next(iter(spec.submodule_search_locations))) / "linalg"
    for name in MODULES:
        full = f"scipy.linalg.{name}"
        if full in sys.modules:
            continue
        path = _extension(directory, name)
        if path is None:
            return False
        module_spec = importlib.util.spec_from_file_location(full, path)
        if module_spec is None or module_spec.loader is None:
            return False
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[full] = module
        try:
            module_spec.loader.exec_module(module)
        except Exception:  # an unexpected build: the normal import decides (and reports) instead
            del sys.modules[full]
            return False
    if _AttachToLinalg not in sys.meta_path:
        sys.meta_path.insert(0, _AttachToLinalg)
    return True
