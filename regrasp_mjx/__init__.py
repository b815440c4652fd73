"""regrasp_mjx: in-hand re-grasp by gravity-driven sliding, trained on MJX.

Importing the package imports nothing heavy: the MJX environment and the trainers live in their
own modules (``regrasp_mjx.env``, ``regrasp_mjx.ppo`` ...), and ``regrasp_mjx.deploy`` runs on
numpy and OpenCV alone.
"""

import os as _os
import platform as _platform
import sys as _sys

__version__ = "0.1.0"


_GL_SWITCHES = {"", *"disable disabled off false 0 enable enabled on true 1".split()}
"""MUJOCO_GL values that turn MuJoCo's rendering off or leave it its default, not a backend."""


def mujoco_gl_error() -> str | None:
  """Why MuJoCo would refuse this process's ``MUJOCO_GL`` when it is imported (its own rule, in
  ``mujoco/rendering/classic/gl_context.py``), or None. MuJoCo raises it from its import, so a
  command's mistyped backend had ended in a traceback before any of the command's own checks."""
  gl = _os.environ.get("MUJOCO_GL", "").lower().strip()
  backends = {"Linux": ["egl", "osmesa", "glx"], "Windows": ["wgl"], "Darwin": ["cgl"]}.get(
    _platform.system(), []
  ) + ["glfw"]
  if gl in _GL_SWITCHES or gl in backends:
    return None
  return (
    f"MUJOCO_GL={_os.environ['MUJOCO_GL']!r} is no rendering backend MuJoCo knows; expected "
    f"{', '.join(backends)} or disable (offscreen: egl on a GPU, osmesa on a CPU)"
  )


_NO_MUJOCO = ("regrasp_mjx.deploy.run", "regrasp_mjx.deploy.calibrate", "regrasp_mjx.deploy.slide")
"""The robot side's commands, which never import MuJoCo: its MUJOCO_GL is not theirs to judge."""


def _a_command() -> bool:
  """This process runs one of the project's commands that use MuJoCo (train.py, eval.py, bench/,
  ``python -m regrasp_mjx...``), not a program that imports the package."""
  argv = getattr(_sys, "orig_argv", _sys.argv)
  if "-m" in argv[:-1]:
    module = argv[argv.index("-m") + 1]
    return module.startswith("regrasp_mjx") and module not in _NO_MUJOCO
  script = next((a for a in argv[1:] if not a.startswith("-")), "")
  return _os.path.basename(script) in ("train.py", "eval.py") or "bench" in script.split(_os.sep)


if _a_command() and (_gl_error := mujoco_gl_error()):
  print(f"error: {_gl_error}", file=_sys.stderr)
  raise SystemExit(2)
