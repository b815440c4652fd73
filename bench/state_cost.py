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
physics' outcomes alone (the physics tests are the real check). Prints a table, writes JSON.

  python bench/state_cost.py --batch 64 --steps 150 --solver 10:10 5:5     # 2-core CPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp


def build(batch: int, steps: int, iters: int, ls: int, mode: str):
  """The lowered program of ``steps`` auto-resetting steps of ``batch`` envs under ``mode``."""
  from regrasp_mjx.config import EnvConfig
  from regrasp_mjx.env import RegraspEnv

  env = RegraspEnv(
    EnvConfig(
      friction_range=(0.1, 0.5),
      mass_range_g=(100.0, 200.0),
      solver_iterations=iters,
      ls_iterations=ls,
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
      return nxt, (stepped.metrics["success"].mean(), stepped.metrics["dropped"].mean(), share)

    _, (win, drop, share) = jax.lax.scan(body, state, jax.random.split(key, steps))
    return win.sum(), drop.sum(), share.mean(0)

  return jax.jit(run).lower(jax.random.PRNGKey(0))


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--batch", type=int, default=64)
  p.add_argument("--steps", type=int, default=150)
  p.add_argument("--solver", nargs="+", default=["10:10", "5:5"], help="ITERATIONS:LS_ITERATIONS")
  p.add_argument(
    "--modes",
    nargs="+",
    default=["random", "hold", "push"],
    choices=["random", "hold", "push", "policy", "policy_fitted"],
  )
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  rows = []
  for spec in args.solver:
    iters, ls = (int(x) for x in spec.split(":"))
    for mode in args.modes:
      t0 = time.perf_counter()
      exe = build(args.batch, args.steps, iters, ls, mode).compile()
      compile_s = time.perf_counter() - t0
      jax.block_until_ready(exe(jax.random.PRNGKey(0)))
      t0 = time.perf_counter()
      win, drop, share = jax.block_until_ready(exe(jax.random.PRNGKey(1)))
      run_s = time.perf_counter() - t0
      rows.append(
        {
          "solver": spec,
          "mode": mode,
          "batch": args.batch,
          "steps": args.steps,
          "env_steps_per_s": round(args.batch * args.steps / run_s),
          "successes_per_env": round(float(win), 3),
          "drops_per_env": round(float(drop), 3),
          "action_share": [round(float(x), 3) for x in share],
          "compile_s": round(compile_s, 1),
        }
      )
      print(json.dumps(rows[-1]), flush=True)
  print(f"\ndevice: {jax.devices()[0].device_kind}")
  print(
    f"{'solver':>7} {'mode':>13} {'env steps/s':>12} {'successes':>10} {'drops':>7}  "
    "actions hold/+/-"
  )
  for r in rows:
    print(
      f"{r['solver']:>7} {r['mode']:>13} {r['env_steps_per_s']:12,d} "
      f"{r['successes_per_env']:10.2f} {r['drops_per_env']:7.2f}  "
      + "/".join(f"{x:.2f}" for x in r["action_share"])
    )
  if args.out:
    from regrasp_mjx import io

    io.atomic_write_json(args.out, {"device": jax.devices()[0].device_kind, "rows": rows})


if __name__ == "__main__":
  main()
