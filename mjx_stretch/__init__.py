"""The Stretch RE1 cup-placement task in MJX.

Rendering is headless by default (``MUJOCO_GL=egl``), set before MuJoCo is imported;
an explicit ``MUJOCO_GL`` in the environment wins.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
