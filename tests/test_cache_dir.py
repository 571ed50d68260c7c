"""An unwritable numba cache directory gets one warning line, and the compiled code never lands in
the package (issue 19, reproduction 22; ``sdre_cli/core/__init__.py``).

The tests run as root, for whom permission bits do not make a directory unwritable: the cache
directory asked for lies under a regular file, which nobody can create a directory in. The first test runs
``sdre build-table`` on a one-case, two-breakpoint config: it compiles a few small core functions
(about 5 s) and writes their ``.nbi``/``.nbc`` files, so where those land is seen.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

import sdre_cli

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(sdre_cli.__file__).resolve().parent
SDRE = [sys.executable, "-c", "from sdre_cli.cli import main; main()"]


def _compiled(under: Path) -> set[Path]:
    return {p for ext in ("*.nbi", "*.nbc") for p in under.rglob(ext)}


def _tiny_config(path: Path) -> Path:
    d = yaml.safe_load((ROOT / "configs" / "paper.yaml").read_text())
    d["name"] = "tiny"
    d["cases"] = d["cases"][:1]
    d["breakpoints"] = {"sigma": [-1, 1], "omega_deg_s": [-5, 5]}
    path.write_text(yaml.safe_dump(d))
    return path


def _build_table(tmp_path: Path, cache_dir: Path, out: str) -> subprocess.CompletedProcess:
    env = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(cache_dir),
        "TMPDIR": str(tmp_path / "tmp"),
        "PYTHONPATH": str(ROOT),
    }
    cmd = [*SDRE, "build-table", str(_tiny_config(tmp_path / "tiny.yaml")), "--out", str(tmp_path / out)]
    return subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)


def _warnings(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("warning:")]


def test_unwritable_cache_dir_warns_once_and_caches_in_a_private_temporary_dir(tmp_path):
    (tmp_path / "tmp").mkdir()
    (tmp_path / "afile").write_text("")
    bad = tmp_path / "afile" / "cache"
    before = _compiled(PACKAGE)
    r = _build_table(tmp_path, bad, "s1")
    assert r.returncode == 0, r.stderr
    private = tmp_path / "tmp" / f"sdre-{os.getuid()}"
    [line] = _warnings(r.stderr)
    assert line.startswith(f"warning: NUMBA_CACHE_DIR={bad} is not writable (")
    [cache] = private.glob("numba-*")
    assert line.endswith(f"): the compiled kernel is cached in {cache} instead")
    assert r.stderr.count("warning:") == 1
    # The compiled code is in the private directory (0700, this user's), none in the package.
    assert _compiled(cache)
    assert _compiled(PACKAGE) == before
    assert private.stat().st_mode & 0o777 == 0o700 and private.stat().st_uid == os.getuid()
    assert (tmp_path / "afile").read_text() == ""

    # The private directory serves the next command: asked for by name it is writable, no warning,
    # and nothing is compiled again.
    stamps = {p: p.stat().st_mtime_ns for p in _compiled(cache)}
    r = _build_table(tmp_path, cache, "s2")
    assert r.returncode == 0, r.stderr
    assert _warnings(r.stderr) == []
    assert {p: p.stat().st_mtime_ns for p in _compiled(cache)} == stamps


def _import_core(tmp_path: Path, cache_dir: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "TMPDIR": str(tmp_path / "tmp"), "PYTHONPATH": str(ROOT)}
    code = "import os, sdre_cli.core as c; print(c.cache_warning()); print(os.environ['NUMBA_CACHE_DIR'])"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def test_a_temporary_dir_that_is_not_private_is_not_used(tmp_path):
    """``<tmp>/sdre-<uid>`` open to everyone, or a symlink (another user could plant the pickled code
    numba loads there): the command caches in a fresh private directory of its own, which its worker
    processes inherit through ``NUMBA_CACHE_DIR`` and which is removed at exit."""
    (tmp_path / "afile").write_text("")
    bad = tmp_path / "afile" / "cache"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    for kind in ("open", "symlink"):
        (tmp_path / "tmp").mkdir()
        shared = tmp_path / "tmp" / f"sdre-{os.getuid()}"
        if kind == "open":
            shared.mkdir()
            shared.chmod(0o777)
        else:
            shared.symlink_to(elsewhere)
        r = _import_core(tmp_path, bad)
        assert r.returncode == 0, r.stderr
        message, inherited = r.stdout.splitlines()
        assert message.startswith(f"NUMBA_CACHE_DIR={bad} is not writable (")
        head, fresh = message.split("): the kernel is compiled afresh by every command (about 40 s), in ")
        assert inherited == fresh
        assert Path(fresh).parent == tmp_path / "tmp" and Path(fresh).name.startswith("sdre-numba-")
        assert not Path(fresh).exists()  # removed at exit
        assert list(elsewhere.iterdir()) == [] and (kind == "symlink" or list(shared.iterdir()) == [])
        shutil.rmtree(tmp_path / "tmp")


def test_the_cache_key_covers_numba_llvmlite_and_python(monkeypatch):
    """Two environments on one machine (the main one, the Basilisk tests') never share compiled code."""
    import llvmlite
    import numba

    from sdre_cli import core

    base = core._cache_dir()
    for module, attr, other in (
        (numba, "__version__", "0.0.1"),
        (llvmlite, "__version__", "0.0.1"),
        (sys, "version", "3.0"),
    ):
        monkeypatch.setattr(module, attr, other)
        core._source_digest.cache_clear()
        assert core._cache_dir() != base, (module, attr)
        monkeypatch.undo()
    core._source_digest.cache_clear()
    assert core._cache_dir() == base


def test_the_cache_key_is_per_checkout_as_numbas_own_files_are(tmp_path):
    """Numba files a source file's compiled code under the file's directory and keeps it only while
    the file's modification time and size are those it was compiled from: a copy of the core
    elsewhere, or a file of it with another stamp, needs a compile of its own, so it must not find
    this checkout's compiled-variant markers (its processes would skip the compile lock)."""
    from sdre_cli import core

    here = Path(core.__file__).parent
    a, b = tmp_path / "a" / "core", tmp_path / "b" / "core"
    for d in (a, b):
        shutil.copytree(here, d, copy_function=shutil.copy2, ignore=shutil.ignore_patterns("__pycache__"))
    key = core._source_digest
    assert key(a) == key(a) and len({key(here), key(a), key(b)}) == 3  # same files, three directories
    before = key(a)
    key.cache_clear()
    assert key(a) == before  # nothing changed: the same key
    engine = a / "engine.py"
    st = engine.stat()
    os.utime(engine, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # the same bytes, a new stamp
    key.cache_clear()
    assert key(a) != before
    os.utime(engine, ns=(st.st_atime_ns, st.st_mtime_ns))
    key.cache_clear()
    assert key(a) == before
