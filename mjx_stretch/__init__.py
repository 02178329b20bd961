"""The Stretch RE1 cup-placement task in MJX.

Importing this package sets one process default, because MuJoCo picks its OpenGL
backend when it is imported (which importing the env does) and an explicit setting
always wins: ``MUJOCO_GL=egl`` where an EGL library exists, else ``MUJOCO_GL=disable``
- MuJoCo's import itself fails with ``MUJOCO_GL=egl`` on a machine without libEGL (a
bare GPU server), and training needs no OpenGL.  Every other process default is set by
the entry points (`common.process.set_defaults`).
"""

import ctypes.util
import os

GL_DISABLED = ("disable", "disabled", "off", "false", "0")

if "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "disable"
