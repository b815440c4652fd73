"""The error contract of every command: bad input is one ``error: ...`` line and exit status 2.

argparse's own errors (an unknown flag, an invalid choice, a missing argument) print a usage
block first, which for ``train.py`` runs to a hundred lines; ``Parser`` prints only the error
line, as the commands do for the errors they find themselves. Standard library only, so the
deployment package uses it too. ``preload`` and ``use_compilation_cache`` are the
commands' other start-up helpers.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import sys
import threading


class Parser(argparse.ArgumentParser):
  """argparse with its usage errors as one ``error: ...`` line on stderr and exit status 2."""

  def error(self, message: str):
    print(f"error: {' '.join(message.split())}", file=sys.stderr)
    sys.exit(2)


def use_compilation_cache(path: pathlib.Path) -> None:
  """Points JAX's persistent compilation cache at ``path`` (created), for programs that took
  over a second to compile. jax is imported here, not at module level (see above)."""
  import jax

  path.mkdir(parents=True, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", str(path))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def preload(*modules: str) -> threading.Thread:
  """Imports ``modules`` in a background thread and returns it (join it before use).

  matplotlib and TensorBoard's writer take a second or more each to import; XLA compiles and
  runs outside the GIL, so importing them meanwhile takes them off a command's wall-clock time.
  ``matplotlib.pyplot`` is imported with the Agg backend. Missing modules are skipped (the
  caller's own import then reports or tolerates them).
  """

  def work():
    for name in modules:
      try:
        if name == "matplotlib.pyplot":
          import matplotlib

          matplotlib.use("Agg")
        importlib.import_module(name)
      except ImportError:
        pass

  thread = threading.Thread(target=work, name="regrasp_mjx-preload", daemon=True)
  thread.start()
  return thread
