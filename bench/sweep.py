"""Times the evaluation sweep: the default grid for three policies and the expert, twice.

Three random MLPs of the paper's shape (4-128-128-3, seeds 0-2) stand in for the GAIL, PPO and BC
policies unless --policies names real ones; untrained, they rarely grip and most trials run to
the 150-step timeout, so this is the sweep's worst case. Each repeat runs the whole grid through
one Evaluator and prints its compile time (lower + compile of the programs not yet compiled:
zero on the second repeat) apart from its run time; then the total wall time, imports and
environment construction included. No persistent compilation cache unless --cache (then also
eval.py's program store), so compile times are real; --workers compares running the programs
one at a time with running them at once.

  python bench/sweep.py --out bench/results/sweep_gpu.json       # full: 5 objects x 9 cells x 50
  python bench/sweep.py --objects cuboid cylinder --trials 10    # reduced, for a 2-core CPU
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

WALL0 = time.perf_counter()

import jax  # noqa: E402
import numpy as np  # noqa: E402


def random_policies(n: int = 3, hidden: int = 128) -> list:
  """Untrained MLPs of the paper's shape standing in for GAIL, PPO and BC policies."""
  from regrasp_mjx import evaluation as ev

  out = []
  for seed, algo in zip(range(n), ("gail", "ppo", "bc"), strict=False):
    rng = np.random.default_rng(seed)
    dims = [4, hidden, hidden, 3]
    layers = [
      (rng.normal(size=(a, b)) / np.sqrt(a), np.zeros(b))
      for a, b in zip(dims, dims[1:], strict=False)
    ]
    out.append(
      ev.policy_from_arrays(
        f"random_{algo}",
        layers,
        obs_mean=np.array([0.0, 0.0, 0.0, 30.0]),
        obs_std=np.array([0.2, 20.0, 40.0, 15.0]),
        obs_clip=10.0,
        algo=algo,
        source=f"random seed {seed}",
      )
    )
  return out


def main() -> None:
  from regrasp_mjx import cmdline, io
  from regrasp_mjx import evaluation as ev

  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--policies", nargs="*", default=None, help="policy specs (default: 3 random)")
  p.add_argument("--objects", nargs="+", default=list(ev.DEFAULT_OBJECTS))
  p.add_argument("--friction", nargs="+", type=float, default=list(ev.DEFAULT_FRICTION))
  p.add_argument("--mass", nargs="+", type=float, default=list(ev.DEFAULT_MASS_G))
  p.add_argument("--trials", type=int, default=ev.DEFAULT_TRIALS)
  p.add_argument("--repeats", type=int, default=2)
  p.add_argument(
    "--workers",
    type=int,
    nargs="+",
    default=[1],
    help="programs run at once (0: all of them); several values alternate per repeat",
  )
  p.add_argument(
    "--cache",
    type=pathlib.Path,
    default=None,
    help="JAX persistent cache and program store, as eval.py's --cache (default: none)",
  )
  p.add_argument("--out", type=pathlib.Path, default=None, help="JSON output path")
  args = p.parse_args()
  cmdline.xla_flags()  # eval.py's XLA_FLAGS: its programs, its cache keys

  grid = ev.Grid(
    objects=tuple(args.objects),
    friction=tuple(args.friction),
    mass_g=tuple(args.mass),
    trials=args.trials,
  )
  if args.policies is None:
    policies = random_policies() + [ev.expert_policy()]
  else:
    policies = ev.load_policies(args.policies)
  program_dir = None
  if args.cache is not None:
    cmdline.use_compilation_cache(args.cache)
    program_dir = ev.program_store(args.cache)
  evaluator = ev.Evaluator(program_dir=program_dir)
  device = jax.devices()[0]
  n_trials = len(policies) * len(grid.objects) * grid.cells_per_object * grid.trials
  print(
    f"{len(policies)} policies x {len(grid.objects)} objects x {grid.cells_per_object} cells x "
    f"{grid.trials} trials = {n_trials} trials on {device.device_kind}"
  )
  repeats = []
  for i in range(args.repeats):
    workers = args.workers[i % len(args.workers)]
    t0 = time.perf_counter()
    res = evaluator.sweep(
      policies, grid, workers=workers or len(policies) * len(grid.objects) * len(grid.settings)
    )
    wall = time.perf_counter() - t0
    env_steps = sum(r.loop_steps * len(r.policies) * len(r.friction) for r in res.runs)
    row = {
      "repeat": i,
      "workers": workers or "all",
      "compile_s": round(res.compile_s, 2),
      "run_s": round(res.run_s, 3),
      "sweep_wall_s": round(wall, 2),
      "programs": res.programs,
      "compiled": res.compiled,
      "trials": n_trials,
      "env_steps": env_steps,
      "env_steps_per_s": round(env_steps / res.run_s),
      "success": {
        pol.name: round(
          float(np.mean([r["success"] for r in res.records if r["policy"] == pol.name])), 3
        )
        for pol in policies
      },
    }
    repeats.append(row)
    print(
      f"repeat {i} (workers {row['workers']}): compile {row['compile_s']:.1f} s ({res.compiled} of {res.programs} programs), "
      f"run {row['run_s']:.2f} s ({env_steps:,} env steps, {row['env_steps_per_s']:,}/s), "
      f"sweep wall {wall:.1f} s; mean success {row['success']}"
    )
  total = time.perf_counter() - WALL0
  print(f"total wall time {total:.1f} s (imports, environments, {args.repeats} sweeps)")
  if args.out:
    meta = {
      **cmdline.bench_meta(),
      "cpu_count": os.cpu_count(),
      # A shared machine's other work slows both compile and run: record how busy it was.
      "load_avg_1min_at_end": round(os.getloadavg()[0], 2),
      "grid": grid.to_dict(),
      "policies": [q.name for q in policies],
    }
    io.atomic_write_json(
      args.out, {"meta": meta, "repeats": repeats, "total_wall_s": round(total, 2)}
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
