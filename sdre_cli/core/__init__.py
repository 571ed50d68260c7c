"""Pure numeric core: kinematics, dynamics, Riccati, interpolation, the integrator.

Nothing here does I/O or knows of YAML, Parquet or the CLI, but for choosing where numba
caches the compiled code, loading scipy's LAPACK bindings for it (:mod:`sdre_cli.core.lapack`),
and loading it without numba's compiler registries (:mod:`sdre_cli.core.cached_load`), at import.

Numba caches compiled kernels on disk, but it invalidates a cached function
only when its *own* source file changes, not when a callee in another file
does. The cache therefore lives in a directory keyed by a hash of the whole
core's source (with its directory and its files' stamps, as numba keys its own
files) and of the numba, llvmlite and Python versions, so an edit anywhere in the
core (or another toolchain) never runs a stale kernel.
Set ``NUMBA_CACHE_DIR`` to override the location.

A cache directory that cannot be written (``NUMBA_CACHE_DIR``, or the default
under ``~/.cache/sdre``) is not handed to numba: numba would quietly fall back
to the package's own ``__pycache__``, which the source-hash keying does not
cover (a stale kernel could load there) and which is no place for generated
files. numba then caches in a private directory of this user under the system's
temporary directory, ``<tmp>/sdre-<uid>/numba-<hash>``, keyed like the normal
one: the next commands and every worker process of a study load from it instead
of each compiling the kernel (about 40 s) afresh. It is used only when it is a
real directory, owned by this user and closed to everyone else (a shared
``/tmp`` must not let another user plant the pickled code numba loads). When it
is not, each command caches in a fresh private directory of its own (which its
worker processes share and which is removed at exit), so the kernel compiles
afresh by every command. :func:`cache_warning` describes the fallback, for the
CLI to print; nothing here prints.
"""

from __future__ import annotations

import atexit
import errno
import functools
import hashlib
import os
import platform
import shutil
import stat
import sys
import tempfile
from pathlib import Path

import llvmlite
import numba
from numba.core import config as _numba_config

from sdre_cli.core import cached_load as _cached_load
from sdre_cli.core import lapack as _lapack

_lapack.preload()  # before numba's first cached function: it would import all of scipy.linalg
_cached_load.install()  # before it too: that load would import and install numba's registries


@functools.cache
def _source_digest(core_dir: Path = Path(__file__).parent) -> str:
    """The cache key: the core's source, and the numba, llvmlite and Python that compile it (two
    environments on one machine, e.g. the main one and the Basilisk tests', never load each
    other's compiled code, nor recompile over it).

    It also holds the core's directory and each file's modification time and size: numba files the
    compiled code of a source file under that file's directory and accepts it only while the file
    keeps the stamp it was compiled from, so another checkout (a fresh clone) must not find the
    compiled-variant markers (:mod:`sdre_cli.study.kernel`) of this one and skip the compile lock:
    each of its processes would compile the kernel on its own."""
    digest = hashlib.sha256()
    toolchain = (numba.__version__, llvmlite.__version__, sys.version, platform.machine())
    digest.update(repr(toolchain).encode())
    digest.update(str(core_dir.resolve()).encode())
    for path in sorted(core_dir.glob("*.py")):
        st = path.stat()
        digest.update(f"{path.name}\0{st.st_mtime}\0{st.st_size}\0".encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _cache_dir() -> str:
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "sdre" / f"numba-{_source_digest()}")


def _writable(path: str) -> str | None:
    """None when ``path`` is (or can be made) a directory a file can be created in, else why not;
    numba's own check of its cache directory."""
    try:
        os.makedirs(path, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def _private_cache_dir() -> str:
    """``<tmp>/sdre-<uid>/numba-<hash>``, made if need be; OSError unless ``sdre-<uid>`` is a real
    directory of this user that no one else may enter and the cache dir inside is writable."""
    root = Path(tempfile.gettempdir()) / f"sdre-{os.getuid()}"
    try:
        root.mkdir(mode=0o700)
    except FileExistsError:
        pass
    st = os.lstat(root)  # not followed: a symlink planted there is refused, not used
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise PermissionError(errno.EACCES, "not a private directory of this user", str(root))
    path = str(root / f"numba-{_source_digest()}")
    if _writable(path) is not None:
        raise PermissionError(errno.EACCES, "not writable", path)
    return path


def _per_command_cache_dir() -> str:
    # mkdtemp makes it 0700 and new; worker processes inherit it through the environment.
    path = tempfile.mkdtemp(prefix="sdre-numba-")
    atexit.register(shutil.rmtree, path, True)
    os.environ["NUMBA_CACHE_DIR"] = path
    return path


def _choose_cache_dir() -> tuple[str, str | None]:
    """The directory numba caches in, and the warning of a fallback (None: the wanted one)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    wanted = env or _cache_dir()
    why = _writable(wanted)
    if why is None:
        return wanted, None
    what = f"NUMBA_CACHE_DIR={env}" if env else f"the kernel cache directory {wanted}"
    try:
        private = _private_cache_dir()
    except OSError:
        # With no usable temporary directory at all, mkdtemp raises (an OSError, which the CLI turns
        # into one line): there is nowhere for the compiled code but the package, so no import.
        fresh = _per_command_cache_dir()
        return fresh, (
            f"{what} is not writable ({why}): the kernel is compiled afresh by every command (about 40 s), in {fresh}"
        )
    return private, f"{what} is not writable ({why}): the compiled kernel is cached in {private} instead"


_numba_config.CACHE_DIR, _CACHE_WARNING = _choose_cache_dir()


def cache_warning() -> str | None:
    """Why numba does not cache where it was asked to, and where it caches instead; None when it does."""
    return _CACHE_WARNING


def cache_dir() -> Path:
    """The directory numba caches the compiled kernel in (for this core's source and toolchain)."""
    return Path(_numba_config.CACHE_DIR or _cache_dir())


def kernel_is_cached() -> bool:
    """True when numba's on-disk cache holds the compiled simulation kernel for this core's source
    (some variant of it: :func:`sdre_cli.study.kernel.kernel_is_cached` tells which)."""
    return any(cache_dir().rglob("engine.simulate_kernel-*.nbi"))
