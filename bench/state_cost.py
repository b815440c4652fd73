"""How a batched step's cost depends on what the policy does, and on the solver's iteration caps.

MJX's Newton solver runs a while loop over the whole batch until its slowest environment has
converged (or hit ``solver_iterations``), so the same batch costs more when some environment is
in a hard state. This times ``--steps`` auto-resetting control steps under three action sources:
``random`` (uniform over the three actions), ``hold`` (action 0 throughout) and ``push`` (keeps
tilting one way, chosen by the goal's side, so that objects slide the rail's length, drop and
reset over and over), ``policy`` (the gpu preset PPO's untrained policy, seed 0, its actions
sampled as training's first rollout samples them, through its initial normalizer, mean 0 and
std 1 on observations in millimetres) and ``policy_fitted`` (the same network with the
normalizer fitted to the batch's first observations), for each ``ITER:LS`` solver cap. The
share of each action taken is reported too. It also reports the
mean per-environment successes and drops over the run, a coarse check that a cap leaves the
physics' outcomes alone (the physics tests are the real check), and how far the object's path
strays from the first ``--solver`` spec's under the same resets and actions (``ITER:LS:TOL``
sets the Newton tolerance too). Prints a table, writes JSON.

  python bench/state_cost.py --batch 64 --steps 150 --solver 10:10 5:5     # 2-core CPU
  python bench/state_cost.py --solver 10:10 10:10:1e-7 10:10:1e-6 10:10:1e-5 --modes random push
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from regrasp_mjx.config import EnvConfig


def build(batch: int, steps: int, iters: int, ls: int, mode: str, tol: float):
  """The lowered program of ``steps`` auto-resetting steps of ``batch`` envs under ``mode``:
  (successes, drops, action shares, the object's position in mm per step and env)."""
  from regrasp_mjx.env import RegraspEnv

  env = RegraspEnv(
    EnvConfig(
      friction_range=(0.1, 0.5),
      mass_range_g=(100.0, 200.0),
      solver_iterations=iters,
      ls_iterations=ls,
      solver_tolerance=tol,
    )
  )

  if mode.startswith("policy"):
    from brax.training.acme import running_statistics

    from regrasp_mjx import networks, training
    from regrasp_mjx.config import TrainConfig

    cfg = TrainConfig.gpu(algo="ppo")
    trainer = training.make_trainer(dataclasses.replace(cfg, env=env.cfg))
    ts0 = trainer.init(jax.random.PRNGKey(cfg.seed))

  def run(key):
    state = jax.vmap(env.reset)(jax.random.split(key, batch))
    if mode.startswith("policy"):
      norm = ts0.normalizer
      if mode == "policy_fitted":
        norm = running_statistics.update(norm, state.obs)

    def body(st, k):
      k_act, k_reset = jax.random.split(k)
      if mode == "random":
        a = jax.random.randint(k_act, (batch,), 0, 3)
      elif mode == "hold":
        a = jnp.zeros((batch,), jnp.int32)
      elif mode == "push":  # one tilt direction per goal side, kept up
        a = jnp.where(st.pipeline_state.goal_mm > 0, 1, 2).astype(jnp.int32)
      else:
        obs_n = networks.normalize(trainer.nets, norm, st.obs)
        a, _, _ = networks.sample_action(trainer.nets, ts0.policy_params, obs_n, k_act)
      nxt, stepped = jax.vmap(env.step_autoreset)(st, a, jax.random.split(k_reset, batch))
      share = jax.nn.one_hot(a, 3).mean(0)
      obj = jax.vmap(env.object_mm)(nxt.pipeline_state)
      return nxt, (stepped.metrics["success"].mean(), stepped.metrics["dropped"].mean(), share, obj)

    _, (win, drop, share, obj) = jax.lax.scan(body, state, jax.random.split(key, steps))
    return win.sum(), drop.sum(), share.mean(0), obj

  return jax.jit(run).lower(jax.random.PRNGKey(0))


def solver_spec(text: str) -> tuple[str, int, int, float]:
  """``ITER:LS[:TOL]`` as (the text, iterations, line-search iterations, tolerance), for
  argparse."""
  parts = text.split(":")
  try:
    if len(parts) not in (2, 3):
      raise ValueError
    iters, ls = int(parts[0]), int(parts[1])
    tol = float(parts[2]) if len(parts) == 3 else EnvConfig.solver_tolerance
  except ValueError:
    raise argparse.ArgumentTypeError(
      f"{text}: expected ITERATIONS:LS_ITERATIONS[:TOLERANCE]"
    ) from None
  try:  # EnvConfig's own checks: the ranges the environment accepts
    EnvConfig(solver_iterations=iters, ls_iterations=ls, solver_tolerance=tol)
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"{text}: {e}") from None
  return text, iters, ls, tol


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--batch", type=int, default=64)
  p.add_argument("--steps", type=int, default=150)
  p.add_argument(
    "--solver",
    nargs="+",
    default=["10:10", "5:5"],
    type=solver_spec,
    help="ITERATIONS:LS_ITERATIONS[:TOLERANCE] (tolerance default EnvConfig's, MuJoCo's 1e-8); "
    "the first is the reference that the others' trajectories are compared with",
  )
  p.add_argument(
    "--modes",
    nargs="+",
    default=["random", "hold", "push"],
    choices=["random", "hold", "push", "policy", "policy_fitted"],
  )
  p.add_argument("--repeats", type=int, default=1, help="timed calls per row; the fastest counts")
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  from regrasp_mjx import cmdline

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them; XLA's GPU defaults
  for name in ("batch", "steps", "repeats"):
    if getattr(args, name) < 1:
      p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
  rows, reference = [], {}
  for spec, iters, ls, tol in args.solver:
    for mode in args.modes:
      t0 = time.perf_counter()
      exe = build(args.batch, args.steps, iters, ls, mode, tol).compile()
      compile_s = time.perf_counter() - t0
      jax.block_until_ready(exe(jax.random.PRNGKey(0)))
      run_s = math.inf
      for _ in range(args.repeats):
        t0 = time.perf_counter()
        win, drop, share, obj = jax.block_until_ready(exe(jax.random.PRNGKey(1)))
        run_s = min(run_s, time.perf_counter() - t0)
      # The same key gives every spec the same resets, goals and random actions: the object's
      # path against the first spec's shows what the solver setting changed.
      obj = np.asarray(obj)
      dev = np.abs(obj - reference.setdefault(mode, obj))
      rows.append(
        {
          "solver": spec,
          "mode": mode,
          "batch": args.batch,
          "steps": args.steps,
          "repeats": args.repeats,
          "env_steps_per_s": round(args.batch * args.steps / run_s),
          "successes_per_env": round(float(win), 3),
          "drops_per_env": round(float(drop), 3),
          "action_share": [round(float(x), 3) for x in share],
          "max_deviation_mm": round(float(dev.max()), 4),
          "envs_deviating_over_1mm": round(float((dev.max(0) > 1.0).mean()), 4),
          "compile_s": round(compile_s, 1),
        }
      )
      print(json.dumps(rows[-1]), flush=True)
  print(f"\ndevice: {jax.devices()[0].device_kind}")
  print(
    f"{'solver':>12} {'mode':>13} {'env steps/s':>12} {'successes':>10} {'drops':>7} "
    f"{'max dev mm':>10} {'envs >1mm':>9}  actions hold/+/-"
  )
  for r in rows:
    print(
      f"{r['solver']:>12} {r['mode']:>13} {r['env_steps_per_s']:12,d} "
      f"{r['successes_per_env']:10.2f} {r['drops_per_env']:7.2f} "
      f"{r['max_deviation_mm']:10.3f} {r['envs_deviating_over_1mm']:9.3f}  "
      + "/".join(f"{x:.2f}" for x in r["action_share"])
    )
  if args.out:
    from regrasp_mjx import io

    io.atomic_write_json(args.out, {"device": jax.devices()[0].device_kind, "rows": rows})


if __name__ == "__main__":
  main()
