"""Where a training epoch's time goes: physics, env logic, policy, discriminator, learning, idle.

Traces ``--epochs`` runs of the compiled epoch with ``jax.profiler``, reads the trace back with
``jax.profiler.ProfileData`` (no TensorBoard needed) and gives each device op's time to the
named scope of the JAX code that emitted it. ``training.py`` and ``env.py`` label the parts:
``physics`` (the MJX substeps), ``env`` (the rest of the environment step and the auto-reset),
``policy`` (acting), ``discriminator`` (GAIL's updates and rewards) and ``learning`` (values,
GAE, the minibatched PPO passes, the normalizer). An op's scope is read from the compiled
program's HLO metadata (a fusion takes its root's; an op without a name, its computation's
most common); ops outside every scope are ``other``.
Time is exclusive (a while loop's own thunk on the CPU does not count its body's ops twice).
``idle`` is the epochs' wall-clock minus the time some device op was running: launches, host
work and the synchronisation on each while loop's predicate. Prints a table, writes JSON.

On a GPU, run it with ``XLA_FLAGS=--xla_gpu_enable_command_buffer=``: command buffers (CUDA
graphs) show in the trace as ``command_buffer_N``, not as the instructions they hold, and land in
``unmapped`` (``bench/gpu.sh``'s ``profile`` job sets the flag). On a CPU, tracing every thunk
slows the epoch 2-4x (``epoch_ms`` against ``epoch_ms_untraced``).

  python bench/profile_epoch.py --preset gpu --algo gail --epochs 3
  python bench/profile_epoch.py --preset cpu --algo ppo --epochs 1      # 2-core CPU
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import pathlib
import re
import tempfile
import time

import jax

SCOPES = ("physics", "discriminator", "policy", "env", "learning")
"""Checked in this order: an op under env/physics is physics, under learning/discriminator is
discriminator."""

_COMP = re.compile(r"^(?:ENTRY\s+)?%([\w.\-]+)\s*\(")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_CALLS = re.compile(r"calls=%([\w.\-]+)")


def _scope(op_name: str) -> str:
  words = set(re.split(r"\W+", op_name))  # "vmap(physics)" names the physics scope too
  return next((s for s in SCOPES if s in words), "other")


def op_scopes(hlo_text: str) -> dict[str, str]:
  """Instruction name -> scope (one of SCOPES or "other") from a compiled module's HLO text.

  An instruction without an op_name takes its fused computation's most common scope (a
  fusion), else its own computation's.
  """
  own: dict[str, str | None] = {}
  calls: dict[str, str] = {}
  members: dict[str, list[str]] = collections.defaultdict(list)
  comp = None
  for line in hlo_text.splitlines():
    if m := _COMP.match(line):
      comp = m.group(1)
    elif m := _INSTR.match(line):
      name = m.group(1)
      op = _OP_NAME.search(line)
      own[name] = _scope(op.group(1)) if op else None
      if c := _CALLS.search(line):
        calls[name] = c.group(1)
      members[comp].append(name)

  def common(comp_name):
    votes = collections.Counter(own[n] for n in members.get(comp_name, ()) if own[n])
    return votes.most_common(1)[0][0] if votes else None

  home = {n: c for c, ns in members.items() for n in ns}
  return {
    n: sc or (n in calls and common(calls[n])) or common(home[n]) or "other"
    for n, sc in own.items()
  }


def _exclusive(events: list[tuple[int, int, str]]) -> list[tuple[int, int, str, int]]:
  """(start, duration, op, exclusive duration) of one timeline's events, children subtracted."""
  events = sorted(events, key=lambda e: (e[0], -e[1]))
  excl = [d for _, d, _ in events]
  stack: list[int] = []
  for i, (s, d, _) in enumerate(events):
    while stack and events[stack[-1]][0] + events[stack[-1]][1] <= s:
      stack.pop()
    if stack:
      excl[stack[-1]] -= min(d, events[stack[-1]][0] + events[stack[-1]][1] - s)
    stack.append(i)
  return [(s, d, op, max(x, 0)) for (s, d, op), x in zip(events, excl, strict=True)]


def _busy_ns(intervals: list[tuple[int, int]]) -> int:
  """Length of the union of [start, start + duration) intervals."""
  total, end = 0, None
  for s, d in sorted(intervals):
    e = s + d
    if end is None or s > end:
      total += d
      end = e
    elif e > end:
      total += e - end
      end = e
  return total


def attribute(data, module: str, scopes: dict[str, str]) -> tuple[dict, int, dict]:
  """(exclusive ns per scope, device-busy ns, ns of the costliest unmapped ops) of a trace
  (a ``jax.profiler.ProfileData``)."""
  per, unmapped = collections.Counter(), collections.Counter()
  busy = []
  for plane in data.planes:
    gpu = plane.name.startswith("/device:")
    if not (gpu or plane.name == "/host:CPU"):
      continue
    for line in plane.lines:
      # A GPU plane also holds derived timelines (XLA Ops, XLA Modules, ...): streams only.
      if gpu and not line.name.startswith("Stream"):
        continue
      evs = []
      for e in line.events:
        st = dict(e.stats)
        if st.get("hlo_module", module) != module or ("hlo_op" not in st and not gpu):
          continue
        evs.append((int(e.start_ns), int(e.duration_ns), str(st.get("hlo_op", e.name))))
      for s, d, op, x in _exclusive(evs):
        # A kernel may be named like its instruction with "_N" for ".N". Ops the HLO text does
        # not name (a GPU's memcpys, library kernels): "unmapped", kept by name for a look.
        scope = scopes.get(op) or scopes.get(re.sub(r"_(\d+)$", r".\1", op))
        per[scope or "unmapped"] += x
        if not scope:
          unmapped[op] += x
        busy.append((s, d))
  return dict(per), _busy_ns(busy), dict(unmapped.most_common(8))


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--preset", default="gpu", choices=["cpu", "gpu"])
  p.add_argument("--algo", nargs="+", default=["gail"], choices=["gail", "ppo"])
  p.add_argument("--num-envs", type=int, default=None, help="default: the preset's")
  p.add_argument("--epochs", type=int, default=3, help="epochs traced (after one warm-up)")
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  from regrasp_mjx import cmdline

  cmdline.xla_flags(gpu_compile=False)  # CPU_FLAGS as train.py sets them; XLA's GPU defaults

  from jax.profiler import ProfileData

  from regrasp_mjx import io, training
  from regrasp_mjx.config import PRESETS

  results = []
  for algo in args.algo:
    cfg = PRESETS[args.preset](algo=algo)
    if args.num_envs:
      cfg = dataclasses.replace(cfg, num_envs=args.num_envs)
    trainer = training.make_trainer(cfg)
    ts = jax.block_until_ready(training.jit_init(trainer)(training.seed_keys(cfg)))
    t0 = time.perf_counter()
    compiled = (
      jax.jit(training.over_seeds(trainer.epoch, cfg.seeds, cfg.num_envs), donate_argnums=0)
      .lower(ts)
      .compile()
    )
    compile_s = time.perf_counter() - t0
    text = compiled.as_text()
    module = re.match(r"HloModule (\S+?),", text).group(1)
    scopes = op_scopes(text)
    ts, _ = jax.block_until_ready(compiled(ts))  # warm-up
    t0 = time.perf_counter()
    ts, _ = jax.block_until_ready(compiled(ts))  # untraced, to show what tracing costs
    untraced_ms = (time.perf_counter() - t0) * 1e3
    with tempfile.TemporaryDirectory() as d:
      with jax.profiler.trace(d):
        t0 = time.perf_counter()
        for _ in range(args.epochs):
          ts, _ = compiled(ts)
        jax.block_until_ready(ts)
        wall_ns = (time.perf_counter() - t0) * 1e9
      (xplane,) = pathlib.Path(d).rglob("*.xplane.pb")
      data = ProfileData.from_file(str(xplane))
      per, busy, unmapped = attribute(data, module, scopes)
      if not per:  # no device timeline (a GPU without CUPTI): say what the trace held
        planes = [(pl.name, len(list(pl.lines))) for pl in data.planes]
        print("no op events of", module, "in planes", planes)
    total = sum(per.values())
    row = {
      "algo": algo,
      "num_envs": cfg.num_envs,
      "device": jax.devices()[0].device_kind,
      "epochs": args.epochs,
      "compile_s": round(compile_s, 1),
      "epoch_ms": round(wall_ns / args.epochs / 1e6, 1),
      "epoch_ms_untraced": round(untraced_ms, 1),
      "env_steps_per_s": round(cfg.env_steps_per_epoch * args.epochs / (wall_ns / 1e9)),
      "op_ms_per_epoch": {k: round(v / args.epochs / 1e6, 2) for k, v in sorted(per.items())},
      # Shares of the wall-clock: each scope's op time (exclusive; on a CPU ops of several
      # threads overlap, so these can sum past 1), and the time no op ran.
      "share_of_wall": {k: round(v / wall_ns, 3) for k, v in sorted(per.items())},
      "share_of_op_time": {k: round(v / max(total, 1), 3) for k, v in sorted(per.items())},
      "idle_share": round(max(wall_ns - busy, 0) / wall_ns, 3),
      "top_unmapped_ms": {k: round(v / args.epochs / 1e6, 2) for k, v in unmapped.items()},
    }
    results.append(row)
    print(json.dumps(row), flush=True)

  print(
    f"\n{'algo':5} {'envs':>6} {'epoch ms':>9} {'untraced':>9}  share of op time (of wall)  idle"
  )
  for r in results:
    parts = ", ".join(
      f"{k} {v:.0%} ({r['share_of_wall'][k]:.0%})"
      for k, v in sorted(r["share_of_op_time"].items(), key=lambda kv: -kv[1])
    )
    print(
      f"{r['algo']:5} {r['num_envs']:6d} {r['epoch_ms']:9.1f} {r['epoch_ms_untraced']:9.1f}  "
      f"{parts}  {r['idle_share']:.0%}"
    )
  if args.out:
    io.atomic_write_json(args.out, {"rows": results})
  return results


if __name__ == "__main__":
  main()
