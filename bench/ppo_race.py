"""regrasp_mjx PPO against Brax PPO over the same env steps: one table from the two runs' logs.

Reads a ``train.py`` run folder (its ``metrics.csv``) and a ``bench/brax_ppo.py`` JSON, made on
the same machine over the same number of env steps and evaluated as often, and prints for each
trainer: the first log (compile + the untrained policy's evaluation), the first evaluation at or
above the target (success, env steps, wall-clock from the start of training), the training
throughput over the whole run (env steps / training time, evaluations excluded), the median of
its intervals after the first, and the best evaluation. Throughputs leave out each trainer's
first interval between logs (Brax compiles its training step in its first). Both runs go through the same phases of
learning, so their throughputs cover the same kinds of states (MJX's solver cost depends on the
state). Writes the table as JSON with ``--out``.

  python bench/ppo_race.py --run /tmp/run_ppo_race --brax brax_ppo_race.json --target 0.95
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import statistics


def ours(run: pathlib.Path, target: float) -> dict:
  """The summary of a train.py run folder (seed 0) from its metrics.csv."""
  with open(run / "metrics.csv", newline="") as f:
    rows = [r for r in csv.DictReader(f) if r["seed"] == "0"]
  if not rows:
    raise SystemExit(f"error: {run / 'metrics.csv'} has no rows for seed 0")
  num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else math.nan  # noqa: E731
  evals = [r for r in rows if not math.isnan(num(r, "eval/success"))]
  hit = next((r for r in evals if num(r, "eval/success") >= target), None)
  steps = [num(r, "env_steps") for r in rows]
  train = [num(r, "train_s") for r in rows]
  sps = [
    (steps[i] - steps[i - 1]) / (train[i] - train[i - 1])
    for i in range(2, len(rows))
    if train[i] > train[i - 1]
  ]
  return {
    "trainer": "regrasp_mjx PPO",
    "env_steps": steps[-1],
    "first_log_s": num(rows[0], "wall_s"),
    "time_to_target_s": num(hit, "wall_s") if hit else None,
    "steps_to_target": num(hit, "env_steps") if hit else None,
    "success_at_target": num(hit, "eval/success") if hit else None,
    "training_sps": (steps[-1] - steps[1]) / (train[-1] - train[1])
    if len(rows) > 2 and train[-1] > train[1]
    else None,
    "training_sps_median": statistics.median(sps) if sps else None,
    "best_eval_success": max(num(r, "eval/success") for r in evals) if evals else None,
  }


def brax(path: pathlib.Path, target: float) -> dict:
  """The summary of a bench/brax_ppo.py JSON (its per-evaluation log)."""
  log = json.loads(path.read_text())["log"]
  if not log:
    raise SystemExit(f"error: {path} has an empty log")
  hit = next((r for r in log if r["eval_success"] >= target), None)
  sps = [r["training_sps"] for r in log[2:] if math.isfinite(r["training_sps"])]
  # Brax's training/walltime is the cumulative time of its training epochs; its first interval
  # includes compiling the training step, so the throughput starts after it (as ours does).
  wt = [r.get("training_walltime_s", math.nan) for r in log]
  return {
    "trainer": "Brax PPO",
    "env_steps": float(log[-1]["step"]),
    "first_log_s": log[0]["wall_s"],
    "time_to_target_s": hit["wall_s"] if hit else None,
    "steps_to_target": float(hit["step"]) if hit else None,
    "success_at_target": hit["eval_success"] if hit else None,
    "training_sps": (log[-1]["step"] - log[1]["step"]) / (wt[-1] - wt[1])
    if len(log) > 2 and wt[-1] > wt[1]
    else None,
    "training_sps_median": statistics.median(sps) if sps else None,
    "best_eval_success": max(r["eval_success"] for r in log),
  }


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--run", type=pathlib.Path, required=True, help="train.py run folder")
  p.add_argument("--brax", type=pathlib.Path, required=True, help="bench/brax_ppo.py --out JSON")
  p.add_argument("--target", type=float, default=0.95)
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  rows = []
  for fn, src in ((ours, args.run), (brax, args.brax)):
    try:
      rows.append(fn(src, args.target))
    except FileNotFoundError as e:
      print(f"missing: {e.filename}")
  f = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
  print(
    f"{'trainer':16} {'env steps':>11} {'first log s':>11} {'to target s':>11} "
    f"{'steps then':>11} {'train sps':>10} {'median sps':>10} {'best':>5}"
  )
  for r in rows:
    print(
      f"{r['trainer']:16} {r['env_steps']:11,.0f} {r['first_log_s']:11.1f} "
      f"{f(r['time_to_target_s'], '11.1f'):>11} {f(r['steps_to_target'], '11,.0f'):>11} "
      f"{f(r['training_sps'], '10,.0f'):>10} {f(r['training_sps_median'], '10,.0f'):>10} "
      f"{r['best_eval_success']:5.2f}"
    )
  if len(rows) == 2 and all(r["training_sps"] for r in rows):
    print(
      f"training throughput ratio (ours / Brax): {rows[0]['training_sps'] / rows[1]['training_sps']:.2f}"
    )
    a, b = rows[0]["time_to_target_s"], rows[1]["time_to_target_s"]
    if a and b:
      print(f"time to target ratio (ours / Brax): {a / b:.2f}")
  if args.out:
    args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
  main()
