"""regrasp_mjx PPO against Brax PPO over the same env steps: one table from the two runs' logs.

Reads a ``train.py`` run folder (its ``metrics.csv``) and a ``bench/brax_ppo.py`` JSON, made on
the same machine over the same number of env steps and evaluated as often, and prints for each
trainer: the first log (compile + the untrained policy's evaluation), the first evaluation at or
above the target (success, env steps, wall-clock from the start of training), the training
throughput over the whole run (env steps / training time, evaluations excluded), the median of
its intervals after the first, and the best evaluation. Throughputs leave out each trainer's
first interval between logs (Brax compiles its training step in its first). Both runs go through the same phases of
learning, so their throughputs cover the same kinds of states (MJX's solver cost depends on the
state). Times to target are given three ways: on each trainer's own clock (train.py's ``wall_s``
starts when ``run.train`` is called, after the imports; Brax's at its ``ppo.train`` call), from
the process start for both (ours: plus the ``start-up`` seconds of train.py's log, ``--log``;
Brax: its ``process_s``), and from the process start with compilation taken out (ours: the
``compiled in`` seconds of the log; Brax: the JAX compile events counted before that
evaluation). Writes
the table as JSON with ``--out``.

  python bench/ppo_race.py --run /tmp/run_ppo_race --log ppo_race.txt --brax brax_ppo_race.json
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import pathlib
import re
import statistics

from regrasp_mjx import io


def ours(run: pathlib.Path, target: float, log: pathlib.Path | None = None) -> dict:
  """The summary of a train.py run folder (seed 0) from its metrics.csv (and its log)."""
  compile_s = startup_s = None
  if log is not None:
    text = log.read_text()
    found = re.search(r"compiled in ([0-9.]+) s", text), re.search(r"start-up ([0-9.]+) s", text)
    if None in found:
      raise SystemExit(
        f"error: {log} lacks train.py's 'compiled in N s' or '(start-up N s)' line; "
        "expected the output of a finished train.py run"
      )
    compile_s, startup_s = (float(f.group(1)) for f in found)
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
    # train.py's start-up (imports, CUDA's start) is the whole run's time outside run.train:
    # nearly all of it comes before run.train starts its clock.
    "time_to_target_from_process_start_s": num(hit, "wall_s") + startup_s
    if hit and startup_s is not None
    else None,
    "compile_s": compile_s,
    "time_to_target_without_compile_s": num(hit, "wall_s") + startup_s - compile_s
    if hit and compile_s is not None
    else None,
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
    "time_to_target_from_process_start_s": hit.get("process_s") if hit else None,
    "compile_s": hit.get("compile_s") if hit else None,
    # From the process start, as ours: Brax's start-up (imports, environment) stays in.
    "time_to_target_without_compile_s": hit["process_s"] - hit["compile_s"]
    if hit and "compile_s" in hit
    else None,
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
  p.add_argument("--log", type=pathlib.Path, default=None, help="that run's train.py output")
  p.add_argument(
    "--brax",
    type=pathlib.Path,
    default=None,
    help="bench/brax_ppo.py --out JSON (omit: ours alone)",
  )
  p.add_argument("--target", type=float, default=0.95)
  p.add_argument("--out", type=pathlib.Path, default=None)
  args = p.parse_args()
  rows = []
  for fn, src in ((functools.partial(ours, log=args.log), args.run), (brax, args.brax)):
    if src is None:
      continue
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
    for k, what in (
      ("time_to_target_s", "each trainer's own clock"),
      ("time_to_target_from_process_start_s", "from process start"),
      ("time_to_target_without_compile_s", "compilation taken out"),
    ):
      a, b = rows[0][k], rows[1][k]
      if a and b:
        print(f"time to target ratio (ours / Brax), {what}: {a:.1f} / {b:.1f} s = {a / b:.2f}")
  if args.out:
    io.atomic_write_json(args.out, rows)


if __name__ == "__main__":
  main()
