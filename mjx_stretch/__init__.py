"""The Stretch RE1 cup-placement task in MJX.

Rendering is headless by default: ``MUJOCO_GL=egl`` is set before MuJoCo is imported
where an EGL library exists, else ``MUJOCO_GL=disable`` - MuJoCo's import itself fails
with ``MUJOCO_GL=egl`` on a machine without libEGL (a bare GPU server), and training
needs no OpenGL. An explicit ``MUJOCO_GL`` in the environment wins.
"""

import ctypes.util
import os

GL_DISABLED = ("disable", "disabled", "off", "false", "0")

if "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "disable"
