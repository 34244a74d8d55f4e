"""The native (C++) kernel of the attention backbone, built on first use.

:func:`attend_rows` returns the compiled ``csrc/attend_rows.cpp`` (single-query attention over
ragged groups of token hidden layers, forward and backward; see that file), or None when it is
turned off or cannot be built; :mod:`rllib_ff.modules.agent` then takes its pure-torch path, which
computes the same values and gradients more slowly (results/throughput/README.md, "Numbers behind design choices").

- Built with ``torch.utils.cpp_extension.load`` (a C++17 compiler and ninja; ninja comes with the
  project's dependencies) into torch's extension cache (``$TORCH_EXTENSIONS_DIR``, default
  ``~/.cache/torch_extensions``): about 40 s once per machine, then a load in milliseconds in
  every process (processes building at the same time wait for the first).
- Compiled for the building CPU (``-march=native``); the extension's name carries a digest of its
  source, flags and this CPU's model and flags, so machines sharing a home folder never load a
  build made for another CPU.
- ``RLLIB_FF_NATIVE=0`` in the environment turns it off (nothing is built); :data:`ENABLED` is
  the switch in-process (the tests run both paths).
- A failed build warns once per process, naming the error, and leaves the torch path on.
- torch's build lock (a ``lock`` file in the build folder) is left behind by a build that was
  killed, and makes every later build wait for ever; one older than :data:`STALE_LOCK_S` is
  removed before building.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import time
import warnings
from functools import cache
from pathlib import Path
from typing import Any

__all__ = ["ENABLED", "ENV_VAR", "SOURCE", "STALE_LOCK_S", "attend_rows", "clear_stale_lock"]

#: Environment variable: ``0`` (or ``false``/``no``/``off``) turns the native kernel off.
ENV_VAR = "RLLIB_FF_NATIVE"
#: The kernel's source.
SOURCE = Path(__file__).with_name("csrc") / "attend_rows.cpp"
#: Whether :func:`attend_rows` may return the kernel (initially: ``RLLIB_FF_NATIVE`` is not off).
ENABLED: bool = os.environ.get(ENV_VAR, "1").strip().lower() not in ("0", "false", "no", "off")

_CFLAGS = ("-O3", "-march=native", "-ffp-contract=fast")
#: Seconds after which a build lock counts as left behind (a build takes about a minute).
STALE_LOCK_S = 600.0


def clear_stale_lock(build_dir: str | os.PathLike, *, max_age_s: float = STALE_LOCK_S) -> bool:
    """Remove ``build_dir/lock`` if it is older than ``max_age_s`` seconds; True if it removed one."""
    lock = Path(build_dir) / "lock"
    try:
        if time.time() - lock.stat().st_mtime > max_age_s:
            lock.unlink()
            return True
    except FileNotFoundError:
        pass
    return False


def _cpu_signature() -> str:
    """This CPU's model name and feature flags (Linux ``/proc/cpuinfo``), else the platform's name."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return f"{platform.machine()} {platform.processor()}"
    keep = [ln for ln in lines if ln.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep)))


@cache
def _build() -> Any | None:
    try:
        from torch.utils import cpp_extension

        if shutil.which("ninja") is None:
            try:  # the PyPI ninja's binary, when this environment's bin folder is not on PATH
                import ninja

                os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
            except ImportError:
                pass
        digest = hashlib.sha256(
            SOURCE.read_bytes() + " ".join(_CFLAGS).encode() + _cpu_signature().encode()
        ).hexdigest()[:12]
        name = f"rllib_ff_attend_rows_{digest}"
        clear_stale_lock(cpp_extension._get_build_directory(name, verbose=False))
        return cpp_extension.load(name=name, sources=[str(SOURCE)], extra_cflags=list(_CFLAGS), verbose=False)
    except Exception as err:  # no compiler, no ninja, a compile error: the torch path still works
        warnings.warn(
            f"rllib_ff: the native attention kernel ({SOURCE.name}) could not be built, so the attention backbone "
            f"uses its slower pure-torch path ({type(err).__name__}: {str(err).strip()[:500]}). Set {ENV_VAR}=0 to "
            "skip the build.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def attend_rows() -> Any | None:
    """The compiled kernel (``forward``, ``backward``), or None when :data:`ENABLED` is False or the
    build failed (which warned)."""
    return _build() if ENABLED else None
