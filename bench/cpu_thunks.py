"""Where XLA:CPU spends a batched simulation's time: JAX's profiler on the CPU, thunk by thunk.

XLA:CPU runs a compiled program as a sequence of thunks (fusions, loops, library calls), and
``jax.profiler`` records each one's execution. This compiles the environment alone (random
actions, ``STEPS`` control steps, one seed) in both seed-axis forms of ``training.over_seeds``
(the axis indexed away, or under ``jax.vmap``), counts the program's YNNPACK fusions
(``__ynn_fusion``), times a few runs, then profiles one run of each form and prints its costliest
thunks (a loop's time holds its body's). XLA_FLAGS get ``cmdline.CPU_FLAGS`` unless they set those flags; XLA's default YNNPACK
reductions: ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=+reduce``.

  XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=+reduce python bench/cpu_thunks.py
  python bench/cpu_thunks.py --num-envs 256 --top 12 --out bench/results/cpu_thunks.json
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time


def thunk_times(trace_dir: str) -> tuple[collections.Counter, collections.Counter]:
  """(total microseconds, calls) per event name in the profile under ``trace_dir``."""
  (path,) = pathlib.Path(trace_dir).rglob("*.trace.json.gz")
  total, calls = collections.Counter(), collections.Counter()
  with gzip.open(path) as f:
    for e in json.load(f)["traceEvents"]:
      if e.get("ph") == "X":
        total[e["name"]] += e.get("dur", 0)
        calls[e["name"]] += 1
  return total, calls


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--num-envs", type=int, default=256)
  p.add_argument("--steps", type=int, default=16, help="control steps per program call")
  p.add_argument("--repeats", type=int, default=5, help="timed runs per form (median)")
  p.add_argument("--top", type=int, default=10, help="thunks printed per form")
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  if min(args.num_envs, args.steps, args.repeats, args.top) < 1:
    p.error("--num-envs, --steps, --repeats and --top must be >= 1")
  from regrasp_mjx import cmdline

  cmdline.xla_flags(gpu_compile=False)
  import jax

  sys.path.insert(0, str(pathlib.Path(__file__).parent))
  from train_scaling import random_steps  # bench/, this script's folder

  from regrasp_mjx import io, training
  from regrasp_mjx.config import PRESETS

  cfg = dataclasses.replace(PRESETS["gpu"](algo="ppo"), num_envs=args.num_envs, seeds=1)
  trainer = training.make_trainer(cfg)
  ts = jax.block_until_ready(training.jit_init(trainer)(training.seed_keys(cfg)))

  def sim(ts):
    return random_steps(trainer.env, ts.env_state, ts.key, args.steps)

  forms = {"indexed": lambda f: training.over_seeds(f, 1), "vmap": jax.vmap}
  rows = []
  for form, wrap in forms.items():
    exe = jax.jit(wrap(sim)).lower(ts).compile()
    ynn = exe.as_text().count('"__ynn_fusion"')
    jax.block_until_ready(exe(ts))  # warm-up
    runs = []
    for _ in range(args.repeats):
      t0 = time.perf_counter()
      jax.block_until_ready(exe(ts))
      runs.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as d:
      with jax.profiler.trace(d):
        jax.block_until_ready(exe(ts))
      total, calls = thunk_times(d)
    # The executor's own spans hold the thunks; Python's frames (names starting "$") are host.
    thunks = [(k, v) for k, v in total.most_common() if not k.startswith(("$", "ThunkExecutor"))]
    top = [{"thunk": k, "ms": v / 1e3, "calls": calls[k]} for k, v in thunks[: args.top]]
    rows.append(
      {
        "form": form,
        "ynn_fusions": ynn,
        "run_s": statistics.median(runs),
        "runs_s": runs,
        "top": top,
      }
    )
    print(f"\n{form}: {ynn} YNNPACK fusions, run {statistics.median(runs):.3f} s (median)")
    for t in top:
      print(f"  {t['ms']:9.1f} ms {t['calls']:7d} calls  {t['thunk']}")
  flags = os.environ.get("XLA_FLAGS", "")
  print(
    f"\n{jax.devices()[0].device_kind}, {args.num_envs} envs x {args.steps} steps, XLA_FLAGS={flags!r}"
  )
  if args.out:
    io.atomic_write_json(
      args.out,
      {
        "jax": jax.__version__,
        "num_envs": args.num_envs,
        "steps": args.steps,
        "xla_flags": flags,
        "rows": rows,
      },
    )


if __name__ == "__main__":
  main()
