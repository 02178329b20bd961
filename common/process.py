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
CPU_FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters"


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
    flags = environ.get("XLA_FLAGS", "")
    if not _jaxlib_below((0, 11), jaxlib_version) or CPU_SCHEDULER_FLAG in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {CPU_SCHEDULER_FLAG}=false".strip()
    return True


def _jaxlib_below(version: tuple[int, int], jaxlib_version: str | None) -> bool:
    if jaxlib_version is None:
        try:
            jaxlib_version = metadata.version("jaxlib")
        except metadata.PackageNotFoundError:
            return False
    try:
        major, minor = (int(p) for p in jaxlib_version.split(".")[:2])
    except ValueError:
        return False
    return (major, minor) < version


def cpu_compile_speedup(environ: MutableMapping[str, str] = os.environ,
                        jaxlib_version: str | None = None) -> bool:
    """Compile XLA:CPU fusions with the classic emitters under jaxlib < 0.11.

    Why: an MJX program (every env rollout, SAC epoch and evaluation) spends most of a
    short CPU run compiling, and the newer fusion emitters take about a third longer
    to compile it for the same run time (BENCHMARKS.md, "Test suite wall-clock").
    Only the CPU backend reads the flag; it is set only for the jaxlib versions it was
    measured on, since XLA refuses a flag it no longer knows. Returns whether it was
    added; a setting of the user's is left alone.
    """
    flags = environ.get("XLA_FLAGS", "")
    if not _jaxlib_below((0, 11), jaxlib_version) or CPU_FUSION_EMITTERS_FLAG in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {CPU_FUSION_EMITTERS_FLAG}=false".strip()
    return True


def set_defaults(environ: MutableMapping[str, str] = os.environ) -> None:
    """Every default a command sets for its process (an explicit setting wins)."""
    cpu_lapack_workaround(environ)
    cpu_compile_speedup(environ)
