"""Training throughput against environments and seeds, and where an epoch's time goes.

For each (algo, num_envs, seeds) it times three compiled programs over the same control steps
(``updates_per_epoch x unroll_length`` per epoch) and the same batch (seeds x num_envs):

- ``sim``: the environment alone as training steps it (auto-reset included), random actions;
- ``rollout``: what the updates collect, policy network and auto-reset included, no learning;
- ``epoch``: the full training epoch (rollouts, discriminator, GAE, minibatched PPO epochs).

``epoch - rollout`` is what learning costs, ``rollout / epoch`` the share of collecting, and
``epoch / sim`` throughput is the share of pure simulation speed that training keeps. MJX's
Newton solver stops when it converges, so a step's cost depends on the state: random actions
and a policy's can cost differently (an untrained policy acts almost at random). With
``--warm-epochs E`` each configuration first trains E epochs, and the rollout and the epoch are
timed from the state that reached (a policy that has learned the task, the states it visits):
the rollout is then the simulation under that policy, the bound of any trainer's throughput
there, its network's cost aside (0.1% of an epoch's op time, BENCHMARKS.md). All
programs are lowered first and compiled concurrently; compile time is reported apart. Each
program runs once to warm up, then ``--repeats`` times (the table takes the median). Prints a
table and writes JSON. Settings other than the swept ones are the chosen preset's.

  python bench/train_scaling.py --preset gpu --num-envs 1024 4096 16384 65536 --seeds 1 2 8
  python bench/train_scaling.py --preset cpu --num-envs 32 64 --seeds 1 2 --repeats 2   # CPU
  python bench/train_scaling.py --algos ppo --num-envs 4096 --seeds 1 --rollouts-all \
    --warm-epochs 8 --tilt-shaping 2000   # PPO timed after it learned, as Brax's is read
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import platform
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import jax


def random_steps(env, state, key, steps: int):
  """The environment as training steps it, without a network: ``steps`` auto-resetting steps of
  the batch ``state`` [B, ...] under uniform random actions. (final state, mean reward per step)."""
  b = state.obs.shape[0]

  def body(st, k):
    k_act, k_reset = jax.random.split(k)
    a = jax.random.randint(k_act, (b,), 0, 3)
    nst, stepped = jax.vmap(env.step_autoreset)(st, a, jax.random.split(k_reset, b))
    return nst, stepped.reward.mean()

  return jax.lax.scan(body, state, jax.random.split(key, steps))


def _programs(cfg, profile: bool):
  """(name, lowered) for the sim, rollout (when profile) and epoch programs of cfg."""
  from regrasp_mjx import training

  trainer = training.make_trainer(cfg)
  env, s, n = trainer.env, cfg.seeds, cfg.num_envs
  steps = cfg.unroll_length * cfg.updates_per_epoch
  state = training.jit_init(trainer)(training.seed_keys(cfg))
  state = jax.block_until_ready(state)

  def sim(key):
    st, r = random_steps(env, jax.vmap(env.reset)(jax.random.split(key, s * n)), key, steps)
    return r.mean() + 0 * st.obs.sum()

  def rollouts(ts):
    def one(ts, k):
      env_state, traj = trainer.rollout(ts, k)
      return ts.replace(env_state=env_state), traj.reward.mean()

    ts, r = jax.lax.scan(one, ts, jax.random.split(ts.key, cfg.updates_per_epoch))
    return ts, r.mean()

  def epoch(ts):
    ts, m = trainer.epoch(ts)
    return ts, (m["env_steps"], m["train/success_rate"])

  out = [("sim", jax.jit(sim).lower(jax.random.PRNGKey(0)), lambda: (jax.random.PRNGKey(1),))]
  holder = {"ts": jax.tree.map(lambda x: x.copy(), state)}  # the epoch donates its own copy
  if profile:  # from the epochs' state (the initial one, or the one --warm-epochs trained)
    low = jax.jit(training.over_seeds(rollouts, s, n)).lower(state)
    out.append(("rollout", low, lambda: (holder["ts"],)))

  def epoch_args():
    return (holder["ts"],)

  low = jax.jit(training.over_seeds(epoch, s, n), donate_argnums=0).lower(state)
  out.append(("epoch", low, epoch_args))
  return out, holder


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--preset", default="gpu", choices=["cpu", "gpu"])
  p.add_argument("--algos", nargs="+", default=["gail"], choices=["gail", "ppo"])
  p.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 16384, 65536])
  p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 8], help="at the preset's envs")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument(
    "--rollouts-all",
    action="store_true",
    help="time the rollout program at every batch size (default: at the preset's only)",
  )
  p.add_argument(
    "--warm-epochs",
    type=int,
    default=0,
    help="train this many epochs first and time the rollout and the epoch from there",
  )
  p.add_argument(
    "--tilt-shaping", type=float, default=None, help="EnvConfig.tilt_shaping (default: preset's)"
  )
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  from regrasp_mjx import cmdline, io

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them; XLA's GPU defaults

  from regrasp_mjx.config import PRESETS

  jobs = []  # (algo, num_envs, seeds, profile)
  for algo in args.algos:
    base = PRESETS[args.preset](algo=algo)
    for n in args.num_envs:
      jobs.append((algo, n, 1, args.rollouts_all or n == base.num_envs))
    for s in args.seeds:
      if s != 1:
        jobs.append((algo, base.num_envs, s, False))
  lowered = []
  t0 = time.perf_counter()
  for algo, n, s, profile in jobs:
    cfg = dataclasses.replace(PRESETS[args.preset](algo=algo), num_envs=n, seeds=s)
    if args.tilt_shaping is not None:
      cfg = dataclasses.replace(
        cfg, env=dataclasses.replace(cfg.env, tilt_shaping=args.tilt_shaping)
      )
    progs, holder = _programs(cfg, profile)
    for name, low, argf in progs:
      lowered.append(((algo, n, s), cfg, name, low, argf, holder))
  lower_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  with ThreadPoolExecutor(min(len(lowered), 16)) as pool:
    compiled = list(pool.map(lambda x: x[3].compile(), lowered))
  compile_s = time.perf_counter() - t0
  print(f"lowered {len(lowered)} programs in {lower_s:.1f} s, compiled them in {compile_s:.1f} s")

  warm: dict[tuple, list[float]] = {}  # key: the success rate of each warm-up epoch
  for (key, _, name, _, _, holder), fn in zip(lowered, compiled, strict=True):
    if name != "epoch" or not args.warm_epochs:
      continue
    t = time.perf_counter()
    for _ in range(args.warm_epochs):
      holder["ts"], (_, success) = fn(holder["ts"])
      warm.setdefault(key, []).append(round(float(jax.device_get(success).mean()), 3))
    print(
      f"{key[0]} {key[1]} envs x {key[2]} seeds: {args.warm_epochs} warm-up epochs in "
      f"{time.perf_counter() - t:.1f} s, training success per epoch {warm[key]}"
    )
  times: dict[tuple, dict[str, float]] = {}
  for (key, cfg, name, _, argf, holder), fn in zip(lowered, compiled, strict=True):
    runs = []
    for r in range(args.repeats + 1):
      a = argf()
      t = time.perf_counter()
      out = fn(*a)
      jax.block_until_ready(out)
      dt = time.perf_counter() - t
      if name == "epoch":
        holder["ts"] = out[0]
      if r:
        runs.append(dt)
    times.setdefault(key, {"cfg": cfg})[name] = statistics.median(runs)
    # One line per program as it is measured, so that a run cut short keeps what it measured.
    steps = key[2] * cfg.env_steps_per_epoch
    print(
      f"{key[0]} {key[1]} envs x {key[2]} seeds, {name}: {steps / times[key][name]:,.0f} env steps/s"
    )

  rows = []
  for (algo, n, s), t in times.items():
    cfg = t["cfg"]
    env_steps = s * cfg.env_steps_per_epoch
    row = {
      "algo": algo,
      "num_envs": n,
      "seeds": s,
      "env_steps_per_epoch": env_steps,
      "sim_env_steps_per_s": round(env_steps / t["sim"]),
      "train_env_steps_per_s": round(env_steps / t["epoch"]),
      "train_over_sim": round(t["sim"] / t["epoch"], 3),
      "epoch_s": round(t["epoch"], 4),
      "sim_s": round(t["sim"], 4),
    }
    if key_warm := warm.get((algo, n, s)):
      row["warm_success"] = key_warm
    if "rollout" in t:
      row["rollout_s"] = round(t["rollout"], 4)
      row["rollout_env_steps_per_s"] = round(env_steps / t["rollout"])
      row["share_rollout"] = round(t["rollout"] / t["epoch"], 3)
      row["share_learning"] = round((t["epoch"] - t["rollout"]) / t["epoch"], 3)
      row["random_over_policy_actions"] = round(t["sim"] / t["rollout"], 3)
    rows.append(row)

  dev = jax.devices()[0]
  stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
  peak = (stats or {}).get("peak_bytes_in_use")
  hdr = f"{'algo':5} {'envs':>7} {'seeds':>5} {'sim steps/s':>12} {'train steps/s':>14} {'train/sim':>9}"
  print(hdr)
  for r in rows:
    print(
      f"{r['algo']:5} {r['num_envs']:7d} {r['seeds']:5d} {r['sim_env_steps_per_s']:12,d} "
      f"{r['train_env_steps_per_s']:14,d} {r['train_over_sim']:9.2f}"
    )
  for r in rows:
    if "rollout_s" in r:
      print(
        f"{r['algo']} at {r['num_envs']} envs, one epoch {r['epoch_s'] * 1e3:.1f} ms: rollouts "
        f"(physics, policy, resets) {r['share_rollout']:.0%}, learning (discriminator, GAE, PPO) "
        f"{r['share_learning']:.0%}; random-action simulation takes "
        f"{r['random_over_policy_actions']:.2f}x the rollouts' time"
      )
  if peak is not None:
    print(f"peak device memory {peak / 2**30:.2f} GiB (all programs of this process)")
  result = {
    "device": dev.device_kind,
    "platform": platform.platform(),
    "jax": jax.__version__,
    "preset": args.preset,
    "lower_s": round(lower_s, 1),
    "compile_s": round(compile_s, 1),
    "repeats": args.repeats,
    "warm_epochs": args.warm_epochs,
    "tilt_shaping": args.tilt_shaping,
    "peak_bytes_in_use": peak,
    "rows": rows,
  }
  if args.out:
    io.atomic_write_json(args.out, result)
  return result


if __name__ == "__main__":
  main()
