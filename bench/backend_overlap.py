"""Does starting jax's backend in a thread overlap the project's imports?

On a GPU the backend's start (``jax.devices()``: the CUDA context) took 2.0 s of train.py's
set-up on the H100, after 4.3 s of imports. XLA's client creation releases the GIL, so a thread
could start it while the main thread imports MJX, Brax, flax and optax. This runs, in fresh
processes, alternately: the two in sequence (``import jax``, the backend's start, ``import
regrasp_mjx.run``) and as train.py runs them (``cmdline.start_backend`` before the imports,
``cmdline.wait_backend`` after them), and prints each one's times.

  python bench/backend_overlap.py --repeats 3
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CHILD = r"""
import sys, time
t0 = time.perf_counter()
import jax
from regrasp_mjx import cmdline
t1 = time.perf_counter()
if sys.argv[1] == "thread":
  cmdline.start_backend()  # as train.py does
else:
  cmdline.wait_backend()  # no thread: jax.devices() starts the backend here
t2 = time.perf_counter()
from regrasp_mjx import run  # noqa: F401
t3 = time.perf_counter()
cmdline.wait_backend()  # as run.train does
t4 = time.perf_counter()
print("RESULT", sys.argv[1], t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0, jax.devices()[0].device_kind)
"""


def main(argv=None) -> int:
  p = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  p.add_argument(
    "--repeats", type=int, default=3, help="pairs of runs (the first pair warms files)"
  )
  p.add_argument("--out", default=None, help="JSON file for the rows")
  args = p.parse_args(argv)
  if args.repeats < 1:
    p.error(f"--repeats {args.repeats}: expected at least 1")
  rows = []
  print(f"{'mode':>8} {'import jax':>10} {'backend':>8} {'imports':>8} {'wait':>6} {'total':>6}")
  for _ in range(args.repeats + 1):
    for mode in ("serial", "thread"):
      r = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True)
      line = [x for x in r.stdout.splitlines() if x.startswith("RESULT")]
      if r.returncode or not line:
        print(f"{mode}: failed (rc {r.returncode}): {r.stderr.strip()[-300:]}", file=sys.stderr)
        return 1
      _, m, jax_s, backend_s, imports_s, wait_s, total_s, kind = line[0].split(maxsplit=7)
      row = dict(
        mode=m,
        import_jax_s=float(jax_s),
        backend_s=float(backend_s),
        imports_s=float(imports_s),
        wait_s=float(wait_s),
        total_s=float(total_s),
        device=kind,
      )
      rows.append(row)
      print(
        f"{m:>8} {row['import_jax_s']:10.2f} {row['backend_s']:8.2f} {row['imports_s']:8.2f} "
        f"{row['wait_s']:6.2f} {row['total_s']:6.2f}  {kind}"
      )
  print("(backend: serial, the backend's start; thread, starting the thread; imports:")
  print(" regrasp_mjx.run; wait: wait_backend after them; the first pair warms the file cache)")
  if args.out:
    from regrasp_mjx import io

    io.atomic_write_json(args.out, rows)
  return 0


if __name__ == "__main__":
  sys.exit(main())
