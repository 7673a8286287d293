"""JAX's persistent compilation cache for the ``spg-jax`` command.

A run compiles its set-up programs (kernel build, critical-step bounds, mass scaling) and its
time loop before the first step: 10-25 s of a 60-85 s quick drilling run on a 2-core CPU. XLA
keeps the compiled programs on disk, keyed by the program, the JAX version and the device, so
a later command with the same shapes (the same scene at other parameter values, a resumed run,
a study, a calibration) loads them instead of compiling. The results are the same: a loaded
program is the program a compile would give.

Location: ``$SPG_JAX_CACHE_DIR`` when set, else ``$XDG_CACHE_HOME/spg-jax/xla`` (default
``~/.cache/spg-jax/xla``). ``SPG_JAX_CACHE_DIR=off`` turns it off. A cache directory set for
JAX itself (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is used as it is. The cache
holds at most ``MAX_SIZE_BYTES``; the least recently used programs go first. Library users
turn it on with ``enable()`` before their first computation.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

CACHE_ENV = "SPG_JAX_CACHE_DIR"
OFF = "off"
MAX_SIZE_BYTES = 1 << 30  # 1 GiB; a quick drilling run's programs take about 1 MB
# every program is kept: the set-up compiles many small ones (0.1-1 s each, seconds together)
MIN_COMPILE_TIME_S = 0.0


def default_directory() -> Path:
    """``$XDG_CACHE_HOME/spg-jax/xla`` (``~/.cache/spg-jax/xla`` without XDG_CACHE_HOME)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "spg-jax" / "xla"


def directory() -> Path | None:
    """The cache directory ``enable`` would use: JAX's own setting, else ``$SPG_JAX_CACHE_DIR``,
    else ``default_directory()``; None when ``SPG_JAX_CACHE_DIR=off``."""
    import jax

    own = jax.config.jax_compilation_cache_dir
    if own:
        return Path(own)
    value = os.environ.get(CACHE_ENV)
    if value is not None and value.strip().lower() == OFF:
        return None
    return Path(value).expanduser() if value and value.strip() else default_directory()


def enable() -> Path | None:
    """Turn the persistent compilation cache on (before the first compile); returns its
    directory, or None when it is off (``SPG_JAX_CACHE_DIR=off``) or cannot be created (the
    runs then compile as without it)."""
    import jax

    path = directory()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK | os.X_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    # JAX bounds the cache with file locks; without the package it would drop the cache unsaid, so
    # a partial install (filelock is a dependency) gets an unbounded cache instead
    if importlib.util.find_spec("filelock") is not None:
        jax.config.update("jax_compilation_cache_max_size", MAX_SIZE_BYTES)
    return path


# JAX's entries: NAME-KEY-cache (the program) and NAME-KEY-atime (its last use, for the size limit)
ENTRY_SUFFIXES = ("-cache", "-atime")


def entries(path: Path) -> list[Path]:
    """JAX's cache files in ``path`` (nothing else there counts as the cache)."""
    if not path.is_dir():
        return []
    return sorted(p for p in path.iterdir() if p.is_file() and p.name.endswith(ENTRY_SUFFIXES))


def usage(path: Path) -> tuple[int, int]:
    """(number of compiled programs, bytes of JAX's cache files) in ``path``."""
    files = entries(path)
    return sum(p.name.endswith("-cache") for p in files), sum(p.stat().st_size for p in files)


def clear(path: Path) -> int:
    """Remove JAX's cache files from ``path`` (other files are left alone; the directory too
    when nothing else is in it); returns the bytes freed."""
    _, size = usage(path)
    for p in entries(path):
        p.unlink(missing_ok=True)
    if path.is_dir() and not any(path.iterdir()):
        path.rmdir()
    return size


__all__ = ["CACHE_ENV", "MAX_SIZE_BYTES", "clear", "default_directory", "directory", "enable", "entries", "usage"]
