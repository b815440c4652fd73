"""JAX's compile events of one ``train.py`` run: where its start-up time goes before training.

Runs ``train.py`` in this process with the arguments given (all of them passed through) and
listens to JAX's monitoring events: tracing (``jaxpr_trace_duration``), lowering to MLIR
(``jaxpr_to_mlir_module_duration``) and XLA's compilation (``backend_compile_duration``). Prints
each event of 0.3 s or more as it happens (seconds since this script started, the program's
name), then the totals. Compilations run concurrently in train.py, so the totals can exceed the
wall-clock time they took.

  python bench/compile_events.py --preset gpu --algo ppo --num-envs 64 --epochs 1 \\
      --eval-envs 16 --out /tmp/run_ce --cache /tmp/cache_ce
"""

from __future__ import annotations

import time

_T0 = time.perf_counter()

import pathlib  # noqa: E402
import runpy  # noqa: E402
import sys  # noqa: E402

from regrasp_mjx import cmdline  # noqa: E402


def main() -> int:
  def show(event, duration, fun_name):
    if duration >= 0.3:
      name = event.rsplit("/", 1)[-1].removesuffix("_duration")
      print(
        f"  t={time.perf_counter() - _T0:6.1f} s  {name:22} {duration:6.2f} s  {fun_name}",
        flush=True,
      )

  clock = cmdline.compile_clock(show)
  train = pathlib.Path(__file__).resolve().parent.parent / "train.py"
  sys.argv = [str(train), *sys.argv[1:]]
  rc = 0
  try:
    runpy.run_path(str(train), run_name="__main__")
  except SystemExit as e:
    rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
  for event in cmdline.COMPILE_EVENTS:
    print(f"{event}: {clock[event]:.2f} s")
  print(f"{clock['compiles']} compilations; this process: {time.perf_counter() - _T0:.1f} s")
  return rc


if __name__ == "__main__":
  sys.exit(main())
