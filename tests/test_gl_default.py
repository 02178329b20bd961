"""OpenGL selection at import: a machine without libEGL (a bare GPU server) must still
import the env and train; rendering there fails with an error that names the cause."""

import os
import subprocess
import sys

import pytest

_NO_EGL = """
import ctypes.util
_real = ctypes.util.find_library
ctypes.util.find_library = lambda name: None if name == "EGL" else _real(name)
import mjx_stretch, os
print(os.environ["MUJOCO_GL"])
from mjx_stretch.render import render_trajectory
import numpy as np
try:
    render_trajectory(np.zeros((1, 1)), np.zeros(3))
except RuntimeError as e:
    print("ERR", e)
"""


def _run(code: str, **env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], env={**clean, **env},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_without_egl_rendering_is_disabled_and_render_names_the_cause() -> None:
    out = _run(_NO_EGL).splitlines()
    assert out[0] == "disable"
    errors = [line for line in out if line.startswith("ERR")]  # mjx may print warp notes
    assert len(errors) == 1 and "MUJOCO_GL" in errors[0] and "libEGL" in errors[0]


@pytest.mark.parametrize("value", ["egl", "disable"])
def test_explicit_mujoco_gl_wins(value: str) -> None:
    out = _run("import mjx_stretch, os; print(os.environ['MUJOCO_GL'])", MUJOCO_GL=value)
    assert out.strip() == value
