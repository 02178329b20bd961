"""Process defaults that entry points set before any JAX computation.

`common.cli.run_main` (every command) and tests/conftest.py call `set_defaults`; code
of your own that runs batched MJX on a CPU with jaxlib < 0.11 should call it first.
(MuJoCo's OpenGL choice cannot wait until then: MuJoCo picks it when it is imported,
so `import mjx_stretch` sets ``MUJOCO_GL``; see mjx_stretch/__init__.py.)
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from importlib import metadata

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def cpu_lapack_workaround(environ: MutableMapping[str, str] = os.environ,
                          jaxlib_version: str | None = None) -> bool:
    """Turn off XLA:CPU's concurrency-optimised scheduler under jaxlib < 0.11.

    Why: jaxlib 0.10's CPU LAPACK kernels (the batched Cholesky that MJX's constraint
    solver calls) split a large batch over XLA's intra-op thread pool and block until
    it is done. The concurrency-optimised scheduler runs several such calls at once;
    with few cores they hold every pool thread and wait on each other for ever (here,
    2 cores: a 256-episode rollout never returned, 64 did). jaxlib 0.11 builds without
    that path. Returns whether the flag was added; a flag the user set is left alone.
    Must run before JAX creates its CPU backend (its first computation).
    """
    if jaxlib_version is None:
        try:
            jaxlib_version = metadata.version("jaxlib")
        except metadata.PackageNotFoundError:
            return False
    try:
        major, minor = (int(p) for p in jaxlib_version.split(".")[:2])
    except ValueError:
        return False
    flags = environ.get("XLA_FLAGS", "")
    if (major, minor) >= (0, 11) or CPU_SCHEDULER_FLAG in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {CPU_SCHEDULER_FLAG}=false".strip()
    return True


def set_defaults(environ: MutableMapping[str, str] = os.environ) -> None:
    """Every default a command sets for its process (an explicit setting wins)."""
    cpu_lapack_workaround(environ)
