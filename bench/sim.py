"""Batched simulation throughput: env steps/s and physics steps/s against batch size.

Random actions, one jitted program per (object, batch): ``steps`` control steps under a
``lax.scan``. Compile time (the first call, including the run) is reported apart from the run
time of the second call. Prints a table and writes JSON.

  python bench/sim.py --batch 64 256 1024 --steps 100          # CPU
  python bench/sim.py --batch 4096 65536 262144 1048576        # GPU
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

import jax
import jax.numpy as jnp


def bench_one(
  object_name: str, batch: int, steps: int, seed: int = 0, palm: str = "pads", sim_dt: float = 0.004
) -> dict:
  from regrasp_mjx.config import EnvConfig
  from regrasp_mjx.env import RegraspEnv

  env = RegraspEnv(
    EnvConfig(
      object=object_name,
      friction_range=(0.1, 0.5),
      mass_range_g=(100, 200),
      palm=palm,
      sim_dt=sim_dt,
    )
  )

  @jax.jit
  def run(key):
    k_reset, k_act = jax.random.split(key)
    tasks = jax.vmap(env.reset_task)(jax.random.split(k_reset, batch))

    def body(t, k):
      a = jax.random.randint(k, (batch,), 0, 3)
      t, r, d, _ = jax.vmap(env.step_task)(t, a)
      return t, r.mean()

    t, r = jax.lax.scan(body, tasks, jax.random.split(k_act, steps))
    return r.mean() + t.data.qpos.sum() * 0

  t0 = time.perf_counter()
  run(jax.random.PRNGKey(seed)).block_until_ready()
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  run(jax.random.PRNGKey(seed + 1)).block_until_ready()
  run_s = time.perf_counter() - t0
  env_steps = batch * steps
  return {
    "object": object_name,
    "palm": palm,
    "sim_dt": sim_dt,
    "batch": batch,
    "steps": steps,
    "compile_s": round(first - run_s, 2),
    "run_s": round(run_s, 3),
    "env_steps_per_s": round(env_steps / run_s),
    "physics_steps_per_s": round(env_steps * env.cfg.n_substeps / run_s),
  }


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
  p.add_argument("--out", type=pathlib.Path, default=None, help="JSON output path")
  args = p.parse_args()
  device = jax.devices()[0]
  rows = []
  for phys in args.physics:
    palm, sim_dt = phys.split(":")
    for obj in args.objects:
      for b in args.batch:
        try:
          rows.append(bench_one(obj, b, args.steps, palm=palm, sim_dt=float(sim_dt)))
        except Exception as e:  # out of memory at the largest batches: report and go on
          err = f"{type(e).__name__}: {str(e)[:120]}"
          rows.append(
            {"object": obj, "palm": palm, "sim_dt": float(sim_dt), "batch": b, "error": err}
          )
        print(json.dumps(rows[-1]), flush=True)
  meta = {
    "device": str(device.device_kind),
    "platform": device.platform,
    "jax": jax.__version__,
    "python": platform.python_version(),
    "date": time.strftime("%Y-%m-%d"),
  }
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))


if __name__ == "__main__":
  jnp.zeros(())
  main()
