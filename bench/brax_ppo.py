"""Brax's own PPO (``brax.training.agents.ppo.train``) on the same environment: the peer baseline.

Same task, network sizes (128-128 policy and value), observation normalization, batch shape and
evaluation as ``train.py --preset gpu --algo ppo``: success of the greedy policy (Brax's mode,
``deterministic_eval=True``; ``--stochastic-eval`` gives Brax's default, which samples actions
and scored higher while the policy was still learning in the run measured, BENCHMARKS.md). The three discrete actions
reach Brax's Gaussian head through ``regrasp_mjx.brax_adapter``. Prints env steps/s, the
wall-clock time (and steps) of the first evaluation at or above the target, and writes JSON.
Each log row carries three timings: ``wall_s`` from the call of ``ppo.train``, ``process_s`` from
this script's start (before the jax imports, as train.py's printed ``total``), and
``compile_s``, the seconds JAX has spent so far tracing, lowering and compiling (its
``/jax/core/compile/*`` monitoring events), so that times to target compare with and without
compilation.

  python bench/brax_ppo.py --num-envs 4096 --timesteps 20000000
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib
import statistics
import time

_PROCESS_T0 = time.perf_counter()


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--num-envs", type=int, default=4096)
  p.add_argument("--unroll-length", type=int, default=32)
  p.add_argument("--num-minibatches", type=int, default=8)
  p.add_argument("--update-epochs", type=int, default=2, help="passes over each batch")
  p.add_argument("--timesteps", type=int, default=20_000_000)
  p.add_argument("--evals", type=int, default=20)
  p.add_argument("--eval-envs", type=int, default=1000)
  p.add_argument("--target", type=float, default=0.95)
  p.add_argument("--randomize", action="store_true", help="mu 0.1-0.5, mass 100-200 g")
  p.add_argument(
    "--tilt-shaping", type=float, default=0.0, help="EnvConfig.tilt_shaping (0: paper reward)"
  )
  p.add_argument("--shaping-discount", type=float, default=1.0, help="EnvConfig.shaping_discount")
  p.add_argument("--drop-penalty", type=float, default=None, help="EnvConfig.drop_penalty")
  p.add_argument("--entropy-cost", type=float, default=0.003)
  p.add_argument("--learning-rate", type=float, default=3e-4)
  p.add_argument(
    "--stochastic-eval",
    action="store_true",
    help="evaluate Brax's sampled policy (Brax's default) instead of its mode, the greedy "
    "policy that train.py evaluates and deploys",
  )
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  from regrasp_mjx import cmdline

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them; XLA's GPU defaults

  import jax

  from regrasp_mjx import brax_adapter, io
  from regrasp_mjx.config import EnvConfig

  brax_adapter.install_device_put_replicated()
  compiling = cmdline.compile_clock()
  from brax.training.agents.ppo import networks as ppo_networks
  from brax.training.agents.ppo import train as ppo

  rand = dict(friction_range=(0.1, 0.5), mass_range_g=(100.0, 200.0)) if args.randomize else {}
  extra = {} if args.drop_penalty is None else {"drop_penalty": args.drop_penalty}
  cfg = EnvConfig(
    **rand, tilt_shaping=args.tilt_shaping, shaping_discount=args.shaping_discount, **extra
  )
  env = brax_adapter.make_brax_env(cfg)
  t0 = time.perf_counter()
  log = []

  def progress(step, metrics):
    log.append(
      {
        "step": int(step),
        "wall_s": time.perf_counter() - t0,
        "process_s": time.perf_counter() - _PROCESS_T0,
        "compile_s": compiling["s"],
        "compiles": compiling["compiles"],
        "eval_success": float(metrics.get("eval/episode_success", float("nan"))),
        # Brax's own timing of its training epochs (evaluations excluded; the first includes
        # compiling the training step) and of its evaluations.
        "training_sps": float(metrics.get("training/sps", float("nan"))),
        "training_walltime_s": float(metrics.get("training/walltime", float("nan"))),
        "eval_walltime_s": float(metrics.get("eval/walltime", float("nan"))),
      }
    )
    print(json.dumps(log[-1]), flush=True)
    if args.out:  # the log so far, so that a run stopped by a timeout keeps what it measured
      io.atomic_write_json(args.out, {"summary": None, "log": log})

  batch = args.num_envs * args.unroll_length // args.num_minibatches
  ppo.train(
    environment=env,
    num_timesteps=args.timesteps,
    episode_length=cfg.episode_steps,
    num_envs=args.num_envs,
    batch_size=batch // args.unroll_length * 1,
    num_minibatches=args.num_minibatches,
    unroll_length=args.unroll_length,
    num_updates_per_batch=args.update_epochs,
    learning_rate=args.learning_rate,
    entropy_cost=args.entropy_cost,
    discounting=0.99,
    gae_lambda=0.95,
    reward_scaling=0.01,
    normalize_observations=True,
    clipping_epsilon=0.2,
    max_grad_norm=0.5,
    num_evals=args.evals,
    # train.py's evaluation runs the greedy policy (argmax), as the deployed policy does; Brax's
    # default (deterministic_eval=False) samples its actions, a different policy.
    deterministic_eval=not args.stochastic_eval,
    num_eval_envs=args.eval_envs,
    seed=args.seed,
    network_factory=functools.partial(
      ppo_networks.make_ppo_networks,
      policy_hidden_layer_sizes=(128, 128),
      value_hidden_layer_sizes=(128, 128),
    ),
    progress_fn=progress,
  )
  total = time.perf_counter() - t0
  first = log[0]["wall_s"] if log else float("nan")
  hit = next((r for r in log if r["eval_success"] >= args.target), None)
  steps_s = (
    (log[-1]["step"] - log[0]["step"]) / (log[-1]["wall_s"] - log[0]["wall_s"])
    if len(log) > 1
    else float("nan")
  )
  summary = {
    "device": jax.devices()[0].device_kind,
    "env": cfg.to_dict(),
    "entropy_cost": args.entropy_cost,
    "learning_rate": args.learning_rate,
    "deterministic_eval": not args.stochastic_eval,
    "num_envs": args.num_envs,
    "total_s": total,
    "first_eval_s (compile + eval)": first,
    "env_steps_per_s (incl. evals)": steps_s,
    # Brax's training/sps of each interval after the first (which compiles): evaluations out.
    "training_sps_median": statistics.median(sps)
    if (sps := [r["training_sps"] for r in log[2:]])
    else None,
    "time_to_target_s": hit["wall_s"] if hit else None,
    "time_to_target_from_process_start_s": hit["process_s"] if hit else None,
    "compile_s_before_target": hit["compile_s"] if hit else None,
    "compile_s": compiling["s"],
    "compiles": compiling["compiles"],
    "steps_to_target": hit["step"] if hit else None,
    "best_eval_success": max(r["eval_success"] for r in log) if log else None,
    "peak_device_bytes": (getattr(jax.devices()[0], "memory_stats", lambda: None)() or {}).get(
      "peak_bytes_in_use"
    ),
  }
  print(json.dumps(summary, indent=1))
  if args.out:
    io.atomic_write_json(args.out, {"summary": summary, "log": log})


if __name__ == "__main__":
  main()
