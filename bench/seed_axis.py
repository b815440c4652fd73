"""One seed under ``jax.vmap`` or indexed (``training.over_seeds``): tracing, compiling, running.

``train.py`` keeps a leading seed axis on its state. With one seed the programs can map over it
(``jax.vmap``, what several seeds need) or index it away and put it back
(``training.over_seeds``). The computation is the same; the traced and compiled programs are
not. For the training epoch, the evaluation and the environment alone (random actions, the
epoch's steps, auto-reset) this times both forms: tracing and lowering (the indexed form first,
which favours vmap's), XLA's compile, and the run (median of ``--repeats`` after one warm-up
run), the programs' runs interleaved. Prints a
table and writes JSON.

  python bench/seed_axis.py --preset cpu --algo ppo
  python3 bench/seed_axis.py --preset gpu --algo ppo --repeats 5      # on the GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import statistics
import time

import jax


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--preset", default="cpu", choices=["cpu", "gpu"])
  p.add_argument("--algo", default="ppo", choices=["gail", "ppo"])
  p.add_argument("--num-envs", type=int, default=None, help="default: the preset's")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument(
    "--programs",
    nargs="+",
    default=["epoch", "evaluate", "sim"],
    choices=["epoch", "evaluate", "sim"],
  )
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  from regrasp_mjx import cmdline

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them; XLA's GPU defaults
  if args.repeats < 1:
    p.error(f"--repeats must be >= 1, got {args.repeats}")

  from train_scaling import random_steps  # bench/, this script's folder

  from regrasp_mjx import io, training
  from regrasp_mjx.config import PRESETS

  cfg = PRESETS[args.preset](algo=args.algo)
  if args.num_envs is not None:
    cfg = dataclasses.replace(cfg, num_envs=args.num_envs)
  cfg = dataclasses.replace(cfg, seeds=1)
  trainer = training.make_trainer(cfg)
  ts = jax.block_until_ready(training.jit_init(trainer)(training.seed_keys(cfg)))
  eval_keys = jax.random.split(jax.random.PRNGKey(5), 1)
  env, steps = trainer.env, cfg.unroll_length * cfg.updates_per_epoch

  def sim(ts):
    return random_steps(env, ts.env_state, ts.key, steps)

  programs = {"epoch": (trainer.epoch, (ts,)), "evaluate": (trainer.evaluate, (ts, eval_keys))}
  programs["sim"] = (sim, (ts,))
  programs = {k: programs[k] for k in args.programs}
  # Indexed first: the first trace in a process pays one-time costs that the second reuses, so
  # this order favours vmap's lowering times, not the indexed form's.
  forms = {"indexed": lambda f: training.over_seeds(f, 1), "vmap": jax.vmap}
  rows, compiled = [], {}
  for name, (fn, fargs) in programs.items():
    for form, wrap in forms.items():
      t0 = time.perf_counter()
      lowered = jax.jit(wrap(fn)).lower(*fargs)
      t1 = time.perf_counter()
      compiled[name, form] = lowered.compile()
      t2 = time.perf_counter()
      rows.append({"program": name, "form": form, "lower_s": t1 - t0, "compile_s": t2 - t1})
      print(f"{name} {form}: lowered in {t1 - t0:.2f} s, compiled in {t2 - t1:.2f} s", flush=True)
  runs = {k: [] for k in compiled}
  for rep in range(args.repeats + 1):  # the first run of each warms up
    for (name, form), exe in compiled.items():
      t0 = time.perf_counter()
      jax.block_until_ready(exe(*programs[name][1]))
      if rep:
        runs[name, form].append(time.perf_counter() - t0)
  for r in rows:
    r["run_s"] = statistics.median(runs[r["program"], r["form"]])
    r["runs_s"] = runs[r["program"], r["form"]]
  device = jax.devices()[0]
  print(
    f"\ndevice: {device.device_kind} ({device.platform}), {args.preset} preset, {args.algo}, {cfg.num_envs} envs"
  )
  print(f"{'program':9} {'form':8} {'lower s':>8} {'compile s':>9} {'run s':>8}")
  for r in rows:
    print(
      f"{r['program']:9} {r['form']:8} {r['lower_s']:8.2f} {r['compile_s']:9.2f} {r['run_s']:8.3f}"
    )
  if args.out:
    io.atomic_write_json(
      args.out,
      {
        "device": device.device_kind,
        "jax": jax.__version__,
        "preset": args.preset,
        "algo": args.algo,
        "num_envs": cfg.num_envs,
        "repeats": args.repeats,
        "rows": rows,
      },
    )


if __name__ == "__main__":
  main()
