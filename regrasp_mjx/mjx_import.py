"""Imports ``mujoco.mjx`` without its notice that the optional Warp backend is not installed.

mujoco-mjx 3.17 prints ``Failed to import warp: No module named 'warp'`` and the same line for
``mujoco_warp`` on stdout whenever it is imported without NVIDIA Warp, which this project does not
use (``impl="jax"``); every command's output started with the two lines. Importing this module
first (the modules that import MJX or Brax do) drops those two lines and only those: anything
else the import prints, a broken Warp installation's error included, still reaches stdout.
"""

from __future__ import annotations

import contextlib
import io
import sys

NOTICES = (
  "Failed to import warp: No module named 'warp'",
  "Failed to import mujoco_warp: No module named 'warp'",
)


def import_quietly() -> None:
  """Imports ``mujoco.mjx`` (once per process) and writes what it printed, less ``NOTICES``."""
  if "mujoco.mjx" in sys.modules:
    return
  printed = io.StringIO()
  try:
    with contextlib.redirect_stdout(printed):
      import mujoco.mjx  # noqa: F401
  finally:
    kept = [line for line in printed.getvalue().splitlines(True) if line.rstrip() not in NOTICES]
    sys.stdout.write("".join(kept))


import_quietly()
