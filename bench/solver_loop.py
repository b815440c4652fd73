"""MJX's solver loops: its Newton ``while_loop`` and line-search scan against other loops.

On the GPU, XLA's ``WhileThunk`` copies a loop's predicate to the host and waits for the stream
at every iteration unless the trip count is known, and MJX's Newton solver is such a loop (it
stops on its tolerance). This script times the batched environment (random actions, cuboid,
friction 0.1-0.5 and mass 100-200 g) with MJX's solver as it is (``while``) and with its loop
rewritten, the iterations unchanged: ``scan``, a fixed ``opt.iterations``-long scan of masked
iterations (an environment whose loop would have stopped keeps its state), and ``chunkK``, a
``while_loop`` whose body runs K masked iterations (1/K of the host round trips, at most K - 1
iterations of wasted work). The masked loops compute what the ``while_loop`` computes, so the
object's path should only part by float rounding; the table gives the largest deviation from the
``while`` row's path, every step and environment.

The line search inside each Newton iteration is MJX's ``_while_loop_scan``: a fixed
``opt.ls_iterations``-long scan of ``lax.cond`` steps (so that it can be differentiated), and a
batched ``cond`` computes both branches, so every environment pays every line-search iteration.
A ``+ls`` suffix (``while+ls``) makes it a ``while_loop`` that stops when the batch's slowest
search has (the same steps; its condition holds the iteration cap).

  python bench/solver_loop.py --batch 64 --loops while scan chunk2 while+ls   # CPU
  python bench/solver_loop.py --batch 1024 4096 16384 65536               # GPU
"""

from __future__ import annotations

from regrasp_mjx import mjx_import  # noqa: F401  (first: silences MJX's Warp notice)

# isort: split
import argparse
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import solver

MJX_SOLVE = solver.solve
MJX_LS_LOOP = solver._while_loop_scan


def ls_while(cond_fun, body_fun, init_val, max_iter):
  """``_while_loop_scan``'s steps as a ``while_loop`` (the line search's cond holds the cap)."""
  del max_iter
  return jax.lax.while_loop(cond_fun, body_fun, init_val)


def solve_masked(m, d, chunk: int = 0):
  """``solver.solve`` of mujoco-mjx 3.17 (Newton), its loop of masked iterations.

  chunk 0: one scan of ``m.opt.iterations``; chunk K: a ``while_loop`` of K per trip.
  """
  if not isinstance(m.opt._impl, solver.OptionJAX):
    raise ValueError("solve requires JAX backend implementation.")
  if m.opt.solver != solver.SolverType.NEWTON:
    raise NotImplementedError(f"solve_masked: Newton only, got {m.opt.solver}")

  def cond(ctx):
    improvement = solver._rescale(m, d, ctx.prev_cost - ctx.cost)
    gradient = solver._rescale(m, d, mjx_math.norm(ctx.grad))
    done = ctx.solver_niter >= m.opt.iterations
    done |= improvement < m.opt.tolerance
    done |= gradient < m.opt.tolerance
    return ~done

  def body(ctx):
    ctx = solver._linesearch(m, d, ctx)
    ctx = solver._update_constraint(m, d, ctx)
    ctx = solver._update_gradient(m, d, ctx)
    return ctx.replace(search=-ctx.Mgrad, solver_niter=ctx.solver_niter + 1)

  def masked(ctx, _):
    go = cond(ctx)
    return jax.tree.map(lambda new, old: jnp.where(go, new, old), body(ctx), ctx), None

  qacc = d.qacc_smooth
  if not m.opt.disableflags & solver.DisableBit.WARMSTART:
    warm = solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
    smth = solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
    qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
  d = d.replace(qacc=qacc)
  ctx = solver.Context.create(m, d)
  if chunk:
    trip = lambda c: jax.lax.scan(masked, c, None, length=chunk)[0]  # noqa: E731
    ctx = jax.lax.while_loop(cond, trip, ctx)
  else:
    ctx = jax.lax.scan(masked, ctx, None, length=m.opt.iterations)[0]
  return d.tree_replace(
    {
      "qfrc_constraint": ctx.qfrc_constraint,
      "qacc": ctx.qacc,
      "_impl.efc_force": ctx.efc_force,
      "_impl.solver_niter": ctx.solver_niter,  # MJX's solve leaves it 0; read by build()
    }
  )


def loop_fns(loop: str) -> tuple:
  """(solve, line-search loop) of a loop name: while, scan or chunkK, each with or without +ls."""
  newton, plus_ls = loop.removesuffix("+ls"), loop.endswith("+ls")
  ls_loop = ls_while if plus_ls else MJX_LS_LOOP
  if newton == "while":
    return MJX_SOLVE, ls_loop
  if newton == "scan":
    return solve_masked, ls_loop
  if newton.startswith("chunk") and newton[5:].isdigit() and int(newton[5:]) >= 1:
    k = int(newton[5:])
    return (lambda m, d: solve_masked(m, d, chunk=k)), ls_loop
  raise ValueError(f"loop {loop!r}: expected while, scan or chunkK (K >= 1), optionally +ls")


def build(batch: int, steps: int, loop: str):
  """(lowered program, env): ``steps`` random-action control steps.

  The program returns the object's path [T, B] (m) and each control step's last Newton solve's
  iterations [T, B] (the masked loops' count; MJX's own solve leaves 0).
  """
  here = str(pathlib.Path(__file__).parent)
  if here not in sys.path:
    sys.path.insert(0, here)
  from sim import make_env, random_rollout  # bench/sim.py

  env = make_env()
  rollout = random_rollout(
    env,
    batch,
    steps,
    lambda t, _: (t.data.qpos[:, env.ids.object_y_qpos], t.data._impl.solver_niter),
  )

  def run(key):
    return rollout(key)[1]

  # forward.py looks solver.solve up when it is traced, _linesearch _while_loop_scan.
  solver.solve, solver._while_loop_scan = loop_fns(loop)
  try:
    return jax.jit(run).lower(jax.random.PRNGKey(0)), env
  finally:
    solver.solve, solver._while_loop_scan = MJX_SOLVE, MJX_LS_LOOP


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--batch", type=int, nargs="+", default=[64])
  p.add_argument("--steps", type=int, default=50, help="control steps per measured call")
  p.add_argument("--loops", nargs="+", default=["while", "scan", "chunk2"])
  p.add_argument("--repeats", type=int, default=3, help="timed calls per row (fastest kept)")
  p.add_argument("--out", type=pathlib.Path, default=None, help="JSON output path")
  args = p.parse_args()
  if min(args.batch) < 1 or args.steps < 1 or args.repeats < 1:
    p.error("--batch, --steps and --repeats must be >= 1")
  if args.loops[0] != "while":
    p.error("--loops: the first must be while (the others are compared with it)")
  for loop in args.loops:
    try:
      loop_fns(loop)
    except ValueError as e:
      p.error(f"--loops: {e}")
  from regrasp_mjx import cmdline, io

  cmdline.xla_flags(gpu_compile=False)  # as bench/sim.py: CPU_FLAGS, XLA's GPU defaults
  rows = []
  for b in args.batch:
    ref = None
    for loop in args.loops:
      lowered, env = build(b, args.steps, loop)
      t0 = time.perf_counter()
      exe = lowered.compile()
      compile_s = time.perf_counter() - t0
      key = jax.random.PRNGKey(1)
      path, niter = map(np.asarray, exe(key))  # the warm-up call's
      times = []
      for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(exe(key))
        times.append(time.perf_counter() - t0)
      ref = path if ref is None else ref
      dev_mm = np.abs(path - ref).max(axis=0) * 1000.0  # per environment
      rows.append(
        {
          "batch": b,
          "loop": loop,
          "steps": args.steps,
          "compile_s": round(compile_s, 2),
          "run_s": round(min(times), 4),
          "env_steps_per_s": round(b * args.steps / min(times)),
          "max_deviation_mm": round(float(np.nanmax(dev_mm)), 4),
          "envs_over_1mm": round(float((dev_mm > 1.0).mean()), 4),
          # An environment's iterations, and the batch's loop trips (its slowest environment's),
          # in each control step's last substep: the masked loops' count, none for MJX's.
          "newton_iterations_mean": None
          if loop.startswith("while")
          else round(float(niter.mean()), 2),
          "batch_trips_mean": None
          if loop.startswith("while")
          else round(float(niter.max(1).mean()), 2),
        }
      )
      print(json.dumps(rows[-1]), flush=True)
  meta = cmdline.bench_meta()
  if args.out:
    io.atomic_write_json(args.out, {"meta": meta, "rows": rows})
  print(f"\n{meta['device']}, jax {meta['jax']}, {args.steps} steps, fastest of {args.repeats}")
  print(
    "| environments | Newton loop | env steps/s | vs while | compile | max deviation | envs > 1 mm "
    "| iterations: env mean | batch's trips |"
  )
  print("|---|---|---|---|---|---|---|---|---|")
  base = {}
  for r in rows:
    base.setdefault(r["batch"], r["env_steps_per_s"])
    print(
      f"| {r['batch']:,} | {r['loop']} | {r['env_steps_per_s']:,} | "
      f"{r['env_steps_per_s'] / base[r['batch']]:.2f}x | {r['compile_s']} s | "
      f"{r['max_deviation_mm']:.3f} mm | {100 * r['envs_over_1mm']:.2f} % | "
      f"{r['newton_iterations_mean'] or '-'} | {r['batch_trips_mean'] or '-'} |"
    )


if __name__ == "__main__":
  main()
