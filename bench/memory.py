"""Device memory of a training run: what ``run.train``'s checks count against what it used.

For one configuration (a preset, an algorithm, ``--num-envs``), in a fresh process: the bytes
of the training state and of the evaluation's environment states (the check made before
anything is compiled, ``run.check_fits``), each compiled program's need by XLA's memory
analysis (``run.program_bytes``: the state, outputs less the donated state, temporaries), the
device's free bytes at the start (``run.free_device_bytes``), and, after ``--epochs`` epochs and
an evaluation have run, the allocator's peak (``memory_stats()["peak_bytes_in_use"]``, GPUs
only). One process per configuration: the peak covers the whole process. Prints one line,
writes JSON.

  python bench/memory.py --preset gpu --algo gail --num-envs 4096 --out DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import tempfile
import time

from regrasp_mjx import cmdline, io


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--preset", default="gpu")
  p.add_argument("--algo", default="gail")
  p.add_argument("--num-envs", type=int, required=True)
  p.add_argument("--epochs", type=int, default=1)
  p.add_argument("--out", type=pathlib.Path, default=None, help="folder for the JSON")
  args = p.parse_args(argv)
  cmdline.start_jax(pathlib.Path(tempfile.mkdtemp(prefix="memory_cache_")))
  import jax

  from regrasp_mjx import run, training
  from regrasp_mjx.config import EVAL_SEED_OFFSET, PRESETS

  cfg = dataclasses.replace(PRESETS[args.preset](algo=args.algo), num_envs=args.num_envs)
  free = run.free_device_bytes()
  trainer = training.make_trainer(cfg)
  init = training.jit_init(trainer)
  template = init.eval_shape(training.seed_keys(cfg))  # traced once, for init's call too
  per_env = run.tree_bytes(template.env_state) / (cfg.seeds * cfg.num_envs)
  states = run.states_bytes(template, cfg)
  t0 = time.perf_counter()
  epoch, evaluate, _, _ = run.compile_fns(trainer, template, free=free)
  compile_s = time.perf_counter() - t0
  resident = run.tree_bytes(template)
  need = {n: run.program_bytes(c, resident) for n, c in (("epoch", epoch), ("eval", evaluate))}
  ts = training.shard_batch(init(training.seed_keys(cfg)))
  for _ in range(args.epochs):
    ts, _ = epoch(ts)
  keys = jax.random.split(jax.random.PRNGKey(cfg.seed + EVAL_SEED_OFFSET), cfg.seeds)
  jax.block_until_ready(evaluate(ts, keys))
  stats = getattr(jax.devices()[0], "memory_stats", lambda: None)() or {}
  row = {
    **cmdline.bench_meta(),
    "preset": args.preset,
    "algo": args.algo,
    "num_envs": cfg.num_envs,
    "eval_envs": cfg.eval_envs,
    "seeds": cfg.seeds,
    "state_bytes_per_env": per_env,
    "states_check_bytes": states,
    "epoch_need_bytes": need["epoch"],
    "eval_need_bytes": need["eval"],
    "free_bytes": free,
    "peak_bytes_in_use": stats.get("peak_bytes_in_use"),
    "compile_s": round(compile_s, 1),
  }
  gib = lambda b: "-" if b is None else f"{b / 2**30:.3f}"  # noqa: E731
  print(
    f"{args.algo} {args.preset} num_envs {cfg.num_envs:>7,} eval_envs {cfg.eval_envs:,}: "
    f"state {per_env:,.0f} B/env, states check {gib(states)} GiB, epoch need "
    f"{gib(need['epoch'])}, eval need {gib(need['eval'])}, peak {gib(row['peak_bytes_in_use'])}, "
    f"free {gib(free)} GiB ({row['device']})"
  )
  if args.out:
    name = f"memory_{args.algo}_{args.preset}_{cfg.num_envs}.json"
    io.atomic_write_json(args.out / name, row)


if __name__ == "__main__":
  main()
