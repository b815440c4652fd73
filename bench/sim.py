"""Batched simulation throughput: env steps/s and physics steps/s against batch size.

Random actions, one jitted program per (object, batch): ``steps`` control steps under a
``lax.scan``. Compile time (lower to executable) is reported apart from the run time of a
second call (the first warms up). Prints a table and writes JSON.

  python bench/sim.py --batch 64 256 1024 --steps 100          # CPU
  python bench/sim.py --batch 4096 65536 262144 1048576        # GPU
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp


def make_env(object_name: str = "cuboid", palm: str = "pads", sim_dt: float = 0.004):
  """The benchmarks' environment: friction 0.1-0.5 and mass 100-200 g drawn per environment."""
  from regrasp_mjx.config import EnvConfig
  from regrasp_mjx.env import RegraspEnv

  return RegraspEnv(
    EnvConfig(
      object=object_name,
      friction_range=(0.1, 0.5),
      mass_range_g=(100, 200),
      palm=palm,
      sim_dt=sim_dt,
    )
  )


def random_rollout(env, batch: int, steps: int, record):
  """``run(key) -> (final tasks, [steps, ...] record(tasks, rewards))``: ``batch`` environments
  reset, then ``steps`` control steps of uniformly random actions in one ``lax.scan``."""

  def run(key):
    k_reset, k_act = jax.random.split(key)
    tasks = jax.vmap(env.reset_task)(jax.random.split(k_reset, batch))

    def body(t, k):
      a = jax.random.randint(k, (batch,), 0, 3)
      t, r, _, _ = jax.vmap(env.step_task)(t, a)
      return t, record(t, r)

    return jax.lax.scan(body, tasks, jax.random.split(k_act, steps))

  return run


def build(
  object_name: str, batch: int, steps: int, palm: str = "pads", sim_dt: float = 0.004
) -> tuple:
  """(lowered program, env) of ``steps`` random-action control steps of ``batch`` envs."""
  env = make_env(object_name, palm, sim_dt)
  rollout = random_rollout(env, batch, steps, lambda t, r: r.mean())

  def run(key):
    t, r = rollout(key)
    return r.mean() + t.data.qpos.sum() * 0

  return jax.jit(run).lower(jax.random.PRNGKey(0)), env


def compile_timed(lowered) -> tuple:
  """(executable, seconds)."""
  t0 = time.perf_counter()
  exe = lowered.compile()
  return exe, time.perf_counter() - t0


def measure(exe, env, object_name, batch, steps, compile_s, palm, sim_dt, seed=0) -> dict:
  """Runs the program once to warm up, then times a second call."""
  exe(jax.random.PRNGKey(seed)).block_until_ready()
  t0 = time.perf_counter()
  exe(jax.random.PRNGKey(seed + 1)).block_until_ready()
  run_s = time.perf_counter() - t0
  env_steps = batch * steps
  return {
    "object": object_name,
    "palm": palm,
    "sim_dt": sim_dt,
    "batch": batch,
    "steps": steps,
    "compile_s": round(compile_s, 2),
    "run_s": round(run_s, 3),
    "env_steps_per_s": round(env_steps / run_s),
    "physics_steps_per_s": round(env_steps * env.cfg.n_substeps / run_s),
  }


def bench_one(
  object_name: str, batch: int, steps: int, seed: int = 0, palm: str = "pads", sim_dt: float = 0.004
) -> dict:
  """Compiles and times one (object, batch, physics) program."""
  lowered, env = build(object_name, batch, steps, palm, sim_dt)
  exe, compile_s = compile_timed(lowered)
  return measure(exe, env, object_name, batch, steps, compile_s, palm, sim_dt, seed)


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--batch", type=int, nargs="+", default=[64, 256, 1024])
  p.add_argument("--steps", type=int, default=100, help="control steps per measured call")
  p.add_argument("--objects", nargs="+", default=["cuboid"])
  p.add_argument(
    "--physics",
    nargs="+",
    default=["pads:0.004"],
    help="PALM:SIM_DT variants (the default pads:0.004; the old model is box:0.002)",
  )
  p.add_argument(
    "--parallel-compile",
    action="store_true",
    help="lower every program first and compile them concurrently (each row's compile time is "
    "then its own compile's wall time among the others')",
  )
  p.add_argument("--out", type=pathlib.Path, default=None, help="JSON output path")
  args = p.parse_args()
  from regrasp_mjx import cmdline, io

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them; XLA's GPU defaults
  rows = []
  jobs = [
    (obj, b, palm, float(dt))
    for palm, dt in (ph.split(":") for ph in args.physics)
    for obj in args.objects
    for b in args.batch
  ]

  def error_row(job, e):  # out of memory at the largest batches: report and go on
    obj, b, palm, dt = job
    err = f"{type(e).__name__}: {str(e)[:120]}"
    return {"object": obj, "palm": palm, "sim_dt": dt, "batch": b, "error": err}

  if args.parallel_compile:
    from concurrent.futures import ThreadPoolExecutor

    built = [build(obj, b, args.steps, palm, dt) for obj, b, palm, dt in jobs]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(min(len(built), 16)) as pool:
      futures = [pool.submit(compile_timed, lo) for lo, _ in built]
      done = []
      for f in futures:
        try:
          done.append(f.result())
        except Exception as e:
          done.append(e)
    print(f"compiled {len(built)} programs concurrently in {time.perf_counter() - t0:.1f} s")
    for job, (_, env), res in zip(jobs, built, done, strict=True):
      obj, b, palm, dt = job
      try:
        if isinstance(res, Exception):
          raise res
        rows.append(measure(res[0], env, obj, b, args.steps, res[1], palm, dt))
      except Exception as e:
        rows.append(error_row(job, e))
      print(json.dumps(rows[-1]), flush=True)
  else:
    for job in jobs:
      obj, b, palm, dt = job
      try:
        rows.append(bench_one(obj, b, args.steps, palm=palm, sim_dt=dt))
      except Exception as e:
        rows.append(error_row(job, e))
      print(json.dumps(rows[-1]), flush=True)
  meta = cmdline.bench_meta()
  print(f"\ndevice: {meta['device']} ({meta['platform']}), jax {meta['jax']}")
  print(
    f"{'object':<14}{'physics':<12}{'batch':>10}{'env steps/s':>14}{'physics/s':>14}{'compile s':>11}"
  )
  for r in rows:
    phys = f"{r['palm']}:{r['sim_dt']}"
    if "error" in r:
      print(f"{r['object']:<14}{phys:<12}{r['batch']:>10}  {r['error']}")
    else:
      print(
        f"{r['object']:<14}{phys:<12}{r['batch']:>10}{r['env_steps_per_s']:>14,}"
        f"{r['physics_steps_per_s']:>14,}{r['compile_s']:>11}"
      )
  if args.out:
    io.atomic_write_json(args.out, {"meta": meta, "rows": rows})


if __name__ == "__main__":
  jnp.zeros(())
  main()
