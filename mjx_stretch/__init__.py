"""The Stretch RE1 cup-placement task in MJX.

Importing this package sets two process defaults before MuJoCo or a JAX backend
starts; an explicit setting in the environment always wins.

- Rendering is headless: ``MUJOCO_GL=egl`` where an EGL library exists, else
  ``MUJOCO_GL=disable`` - MuJoCo's import itself fails with ``MUJOCO_GL=egl`` on a
  machine without libEGL (a bare GPU server), and training needs no OpenGL.
- With jaxlib < 0.11, ``XLA_FLAGS`` gains
  ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` (CPU programs only; see
  `cpu_lapack_workaround`): without it a batch of a few hundred envs on a CPU with few
  cores can hang forever.
"""

import ctypes.util
import os
from collections.abc import MutableMapping
from importlib import metadata

GL_DISABLED = ("disable", "disabled", "off", "false", "0")
CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"

if "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "disable"


def cpu_lapack_workaround(environ: MutableMapping[str, str] = os.environ,
                          jaxlib_version: str | None = None) -> bool:
    """Turn off XLA:CPU's concurrency-optimised scheduler under jaxlib < 0.11.

    Why: jaxlib 0.10's CPU LAPACK kernels (the batched Cholesky that MJX's constraint
    solver calls) split a large batch over XLA's intra-op thread pool and block until
    it is done. The concurrency-optimised scheduler runs several such calls at once;
    with few cores they hold every pool thread and wait on each other for ever (here,
    2 cores: a 256-episode rollout never returned, 64 did). jaxlib 0.11 builds without
    that path. Returns whether the flag was added; a flag the user set is left alone.
    Must run before JAX creates its CPU backend, hence at package import.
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


cpu_lapack_workaround()
