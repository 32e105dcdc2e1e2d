"""JAX's persistent compilation cache: compile a program once per machine, not once per process.

Most of the wall time of a short run is XLA compiling the same filters and NUTS kernels that the
previous run compiled (the demo's first prior of the first fold spends ~30 s there). With the
cache on, a compiled program is written to disk and a later process -- the next CLI command,
experiment, notebook kernel or test -- loads it instead of compiling again.

The command line, the experiments and the notebooks call :func:`enable` before their first
compilation; a script of one's own does the same with one line::

    import hbm.cache; hbm.cache.enable()

Where the cache lives, first match wins:

* ``GRASP_HBM_CACHE=off`` (or ``0``, ``no``, ``false``): no cache, nothing written;
* ``GRASP_HBM_CACHE=/some/folder``: that folder;
* ``JAX_COMPILATION_CACHE_DIR``, or a folder already set in ``jax.config``: left as the user set it;
* otherwise ``$XDG_CACHE_HOME/grasp-hbm/jax`` (``~/.cache/grasp-hbm/jax``).

The package's own folders get one subfolder per machine kind (CPU architecture and feature
flags, JAX version): a home folder shared by hosts of different CPUs never hands one host
another's executables. The cache is trusted code -- keep it in a folder only you can write
(JAX's documentation says the same). Deleting the folder is always safe; JAX sets no size limit
unless ``JAX_COMPILATION_CACHE_MAX_SIZE`` (bytes) asks it to drop the least recently used entries.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
import warnings
from pathlib import Path

ENV = "GRASP_HBM_CACHE"
_OFF = {"off", "0", "no", "false", "none"}
#: compilations faster than this are not written. 0: every program, the op-by-op ones included.
#: A NUTS run compiles hundreds of single primitives outside ``jit`` (NumPyro's initialisation,
#: key splits, array preparation) at 0.05-0.3 s each; loading them from disk is faster. Measured
#: (docs/architecture.md): a small pooled and a hierarchical NUTS fit, warm, 39.4 s with 0.2 s
#: here, 24.9 s with 0; the folder grew from 2.1 to 4.6 MB.
MIN_COMPILE_S = 0.0

_state: dict = {"folder": None, "decided": False}


def _machine_tag() -> str:
    from importlib.metadata import version

    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    key = f"{platform.machine()}|{platform.processor()}|{flags}|jax {version('jax')}|jaxlib {version('jaxlib')}"
    return f"{platform.machine()}-{hashlib.sha256(key.encode()).hexdigest()[:12]}"


def default_folder() -> Path:
    """The package's cache folder for this machine, whether or not the cache is on."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "grasp-hbm" / "jax" / _machine_tag()


def _users_own() -> str | None:
    if "jax" in sys.modules:
        return sys.modules["jax"].config.jax_compilation_cache_dir
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or None


def enable(folder: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent compilation cache on (the module text says where); returns the folder
    in use, or ``None`` where it is off. Call it before the first compilation (it does not import
    JAX: before JAX is imported it sets JAX's environment variables, which child processes such
    as notebook kernels inherit). A second call changes nothing unless ``folder`` is given. It
    never fails a run: a folder that cannot be created leaves the cache off, with a warning."""
    if folder is None:
        if _state["decided"]:
            return _state["folder"]
        setting = os.environ.get(ENV, "").strip()
        if setting.lower() in _OFF:
            _off()
            _state.update(folder=None, decided=True)
            return None
        own = None if setting else _users_own()
        if own:
            _state.update(folder=Path(own), decided=True)
            return _state["folder"]
        folder = Path(setting).expanduser() / _machine_tag() if setting else default_folder()
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        warnings.warn(f"compilation cache off: cannot create {folder} ({e.strerror}); set {ENV}=off "
                      f"to silence this or {ENV}=FOLDER to choose another", stacklevel=2)
        _state.update(folder=None, decided=True)
        return None
    _configure({"jax_compilation_cache_dir": str(folder),
                "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_S})
    _state.update(folder=folder, decided=True)
    return folder


def _off() -> None:
    """No persistent cache at all, even where the user's environment set a JAX cache folder
    (``JAX_COMPILATION_CACHE_DIR``): ``off`` means nothing is written (found by review)."""
    _configure({"jax_enable_compilation_cache": False})


def _configure(settings: dict) -> None:
    """JAX's cache settings: in ``jax.config`` once JAX is imported (a cache decided at an
    earlier compilation is decided again), else as environment variables, which JAX and child
    processes such as notebook kernels read."""
    if "jax" in sys.modules:
        jax = sys.modules["jax"]
        for k, v in settings.items():
            jax.config.update(k, v)
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()
    else:
        for k, v in settings.items():
            os.environ[k.upper()] = str(v)


def folder() -> Path | None:
    """The folder :func:`enable` chose, or ``None`` (off, or never enabled)."""
    return _state["folder"]
