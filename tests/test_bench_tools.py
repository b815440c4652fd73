"""The benchmark scripts' own arithmetic: the profile's attribution, the PPO race table,
state_cost's solver specs and solver_loop's loop names.

``bench/profile_epoch.py`` is checked on a real trace of a small compiled program whose scopes
are known; ``bench/ppo_race.py`` on logs with hand-computed figures.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib
import re

import jax
import jax.numpy as jnp
import pytest

BENCH = pathlib.Path(__file__).resolve().parent.parent / "bench"


def _load(name):
  spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


prof = _load("profile_epoch")
race = _load("ppo_race")


def test_exclusive_time_subtracts_children():
  # A 0-100 parent holding children 10-30 and 40-90 (itself holding 50-60): the parent keeps
  # 100 - 20 - 50 = 30, the middle child 50 - 10 = 40; a later sibling is untouched.
  ev = [(0, 100, "p"), (10, 20, "a"), (40, 50, "b"), (50, 10, "c"), (200, 5, "d")]
  excl = {op: x for _, _, op, x in prof._exclusive(ev)}
  assert excl == {"p": 30, "a": 20, "b": 40, "c": 10, "d": 5}


def test_busy_time_is_the_union():
  # [0, 10) and [5, 20) overlap into 20; [30, 35) adds 5.
  assert prof._busy_ns([(5, 15), (0, 10), (30, 5)]) == 25
  assert prof._busy_ns([]) == 0


def _scoped(x):
  with jax.named_scope("physics"):
    y = jnp.sin(x) @ x
  with jax.named_scope("learning"):
    return jnp.tanh(y).sum()


def test_scopes_are_read_from_hlo_and_a_real_trace(tmp_path):
  x = jnp.ones((64, 64))
  compiled = jax.jit(_scoped).lower(x).compile()
  text = compiled.as_text()
  scopes = prof.op_scopes(text)
  # Every instruction gets a scope, and both named scopes occur.
  assert set(scopes.values()) <= {*prof.SCOPES, "other"}
  assert {"physics", "learning"} <= set(scopes.values())
  assert prof._scope("jit(f)/while/body/env/vmap(physics)/step") == "physics"
  assert prof._scope("jit(f)/learning/discriminator/dot") == "discriminator"
  assert prof._scope("jit(f)/add") == "other"
  jax.block_until_ready(compiled(x))
  with jax.profiler.trace(str(tmp_path)):
    for _ in range(3):
      jax.block_until_ready(compiled(x))
  (xplane,) = tmp_path.rglob("*.xplane.pb")
  module = re.match(r"HloModule (\S+?),", text).group(1)
  per, busy, _ = prof.attribute(jax.profiler.ProfileData.from_file(str(xplane)), module, scopes)
  assert per and busy > 0
  assert set(per) <= {*prof.SCOPES, "other", "unmapped"}
  # The sine runs under physics; the fused dot, tanh and sum end in learning's reduction.
  assert per.get("physics", 0) > 0 and per.get("learning", 0) > 0
  assert busy >= max(per.values())


def _metrics(path, rows):
  cols = ["epoch", "seed", "env_steps", "wall_s", "train_s", "eval/success"]
  lines = [",".join(cols)] + [",".join(str(v) for v in r) for r in rows]
  path.write_text("\n".join(lines) + "\n")


def test_race_table_figures(tmp_path):
  # Ours: 100 env steps per epoch, 0.5 s of training each after the first (1.0 s); the first
  # evaluation >= 0.95 is epoch 3's (0.96, at wall 7.0 s).
  _metrics(
    tmp_path / "metrics.csv",
    [
      (0, 0, 0, 4.0, 0.0, 0.2),
      (1, 0, 100, 5.0, 1.0, ""),
      (2, 0, 200, 6.0, 1.5, 0.9),
      (3, 0, 300, 7.0, 2.0, 0.96),
      (4, 0, 400, 8.0, 2.5, 1.0),
      (1, 1, 100, 5.0, 1.0, 0.0),  # another seed, ignored
    ],
  )
  r = race.ours(tmp_path, 0.95)
  assert r["time_to_target_s"] == 7.0 and r["steps_to_target"] == 300
  assert r["first_log_s"] == 4.0 and r["best_eval_success"] == 1.0
  # After the first interval: (400 - 100) / (2.5 - 1.0) = 200 env steps/s; each interval 200.
  assert r["training_sps"] == pytest.approx(200.0)
  assert r["training_sps_median"] == pytest.approx(200.0)

  # Brax: cumulative training walltime 10 (compiling), 12, 14 over 1000-step intervals.
  log = [
    {"step": 0, "wall_s": 3.0, "eval_success": 0.5, "training_sps": float("nan")},
    {"step": 1000, "wall_s": 14.0, "eval_success": 0.9, "training_sps": 100.0},
    {"step": 2000, "wall_s": 17.0, "eval_success": 0.97, "training_sps": 500.0},
    {"step": 3000, "wall_s": 20.0, "eval_success": 0.99, "training_sps": 500.0},
  ]
  for row, wt in zip(log, [float("nan"), 10.0, 12.0, 14.0], strict=True):
    row["training_walltime_s"] = wt
  (tmp_path / "brax.json").write_text(json.dumps({"log": log}))
  b = race.brax(tmp_path / "brax.json", 0.95)
  assert b["time_to_target_s"] == 17.0 and b["steps_to_target"] == 2000
  assert b["training_sps"] == pytest.approx((3000 - 1000) / (14.0 - 10.0))  # 500
  assert b["training_sps_median"] == 500.0


def test_race_rejects_an_empty_run(tmp_path):
  _metrics(tmp_path / "metrics.csv", [])
  with pytest.raises(SystemExit, match="no rows for seed 0"):
    race.ours(tmp_path, 0.95)


def test_race_clocks_from_process_start_and_without_compiling(tmp_path):
  # Ours hits 0.95 at wall 7.0 s of run.train; its log says 3.5 s compiling, 1.5 s start-up.
  _metrics(tmp_path / "metrics.csv", [(0, 0, 0, 4.0, 0.0, 0.2), (1, 0, 100, 7.0, 1.0, 0.96)])
  log = tmp_path / "train.txt"
  log.write_text(
    "compiled in 3.5 s (cpu, 1 device(s))\n"
    "compile 3.5 s, training 1.0 s, evaluation 1.0 s, logging, checkpoints and export 0.1 s, "
    "total 9.0 s (start-up 1.5 s)\n"
  )
  r = race.ours(tmp_path, 0.95, log)
  assert r["time_to_target_s"] == 7.0
  assert r["time_to_target_from_process_start_s"] == pytest.approx(8.5)
  assert r["time_to_target_without_compile_s"] == pytest.approx(5.0)  # 7.0 + 1.5 - 3.5
  # Brax: hit at 17.0 s of ppo.train, 19.0 s of the process, 12.0 s of it compiling.
  rows = [
    {"step": 0, "wall_s": 3.0, "process_s": 5.0, "compile_s": 2.5, "eval_success": 0.5},
    {"step": 1000, "wall_s": 17.0, "process_s": 19.0, "compile_s": 12.0, "eval_success": 0.97},
  ]
  for row in rows:
    row.update(training_sps=float("nan"), training_walltime_s=float("nan"))
  (tmp_path / "brax.json").write_text(json.dumps({"log": rows}))
  b = race.brax(tmp_path / "brax.json", 0.95)
  assert b["time_to_target_from_process_start_s"] == 19.0
  assert b["time_to_target_without_compile_s"] == pytest.approx(7.0)  # 19.0 - 12.0
  # A log that is not a finished train.py run's is refused with what was expected.
  log.write_text("compiled in 3.5 s\n")
  with pytest.raises(SystemExit, match="start-up"):
    race.ours(tmp_path, 0.95, log)


def test_state_cost_solver_specs():
  """``ITER:LS[:TOL]`` parses with EnvConfig's default tolerance; what EnvConfig refuses, or a
  malformed spec, is argparse's one-line error naming the spec."""
  import argparse

  from regrasp_mjx.config import EnvConfig

  sc = _load("state_cost")
  assert sc.solver_spec("10:5:1e-6") == ("10:5:1e-6", 10, 5, 1e-6)
  assert sc.solver_spec("7:3") == ("7:3", 7, 3, EnvConfig.solver_tolerance)
  for bad, msg in [
    ("10", "expected ITERATIONS:LS_ITERATIONS"),
    ("a:1", "expected ITERATIONS:LS_ITERATIONS"),
    ("10:-2", "ls_iterations must be >= 1"),
    ("10:10:nan", "solver_tolerance must be a finite number"),
  ]:
    with pytest.raises(argparse.ArgumentTypeError, match=f"^{re.escape(bad)}: {msg}"):
      sc.solver_spec(bad)


def test_solver_loop_names():
  """``while`` is MJX's own solve and line search; ``scan`` and ``chunkK`` the masked Newton loops;
  ``+ls`` the line search as a while_loop; anything else is a one-line error naming the loop and
  what is expected."""
  sl = _load("solver_loop")
  assert sl.loop_fns("while") == (sl.solver.solve, sl.solver._while_loop_scan)
  assert sl.loop_fns("scan+ls") == (sl.solve_masked, sl.ls_while)
  solve, ls_loop = sl.loop_fns("chunk4")
  assert callable(solve) and ls_loop is sl.solver._while_loop_scan
  for bad in ["chunk0", "chunk", "chunkx", "for", "while+LS", "+ls"]:
    with pytest.raises(
      ValueError, match=f"^loop '{re.escape(bad)}': expected while, scan or chunkK"
    ):
      sl.loop_fns(bad)
