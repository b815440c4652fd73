"""The evaluation sweep (eval.py, regrasp_mjx.evaluation, regrasp_mjx.render) on a tiny grid.

One program (cuboid; a random numpy policy, hold and the expert; mu 0.3 and 0.5 at 150 g; two
trials per cell) is traced into eval.py's program store and compiled once for the module, and the
command-line test runs the same shapes, so the store and the persistent compilation cache serve it. Everything else is host arithmetic or a
subprocess that imports no jax.
"""

import ctypes.util
import dataclasses
import importlib.util
import json
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from regrasp_mjx import evaluation as ev
from regrasp_mjx import expert
from regrasp_mjx.config import EnvConfig
from regrasp_mjx.deploy import policy as np_policy

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = dict(objects=("cuboid",), friction=(0.3, 0.5), mass_g=(150.0,), trials=2)
TINY_FLAGS = ["--objects", "cuboid", "--friction", "0.3", "0.5", "--mass", "150", "--trials", "2"]


def _save_random_policy(path, obs_dim=4, hidden=(16, 16), seed=0, algo="bc"):
  rng = np.random.default_rng(seed)
  dims = [obs_dim, *hidden, 3]
  layers = [
    (rng.normal(size=(a, b)) / np.sqrt(a), rng.normal(size=b) * 0.1)
    for a, b in zip(dims, dims[1:], strict=False)
  ]
  names = list(EnvConfig(obs_velocities=obs_dim == 6).obs_names)
  meta = {
    "obs_names": names,
    "obs_units": ["?"] * obs_dim,
    "actions": ["hold", "+0.01 rad", "-0.01 rad"],
    "ctrl_dt_s": 0.02,
    "wrist_step_rad": 0.01,
    "algo": algo,
    "config": {},
  }
  mean = np.array([0.0, 0.0, 0.0, 30.0, 0.0, 0.0][:obs_dim])
  std = np.array([0.2, 20.0, 40.0, 15.0, 50.0, 1.0][:obs_dim])
  return np_policy.save_policy(path, layers, mean, std, 10.0, meta)


@pytest.fixture(scope="module")
def cli():
  """eval.py as a module (it lives at the repository root, outside the package)."""
  spec = importlib.util.spec_from_file_location("eval_cli", ROOT / "eval.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
  return _save_random_policy(tmp_path_factory.mktemp("pol") / "rand.npz")


def _program_dir() -> pathlib.Path:
  """eval.py's program store under the session's compilation cache (conftest.py)."""
  return ev.program_store(jax.config.jax_compilation_cache_dir)


@pytest.fixture(scope="module")
def evaluator():
  # With eval.py's program store, so the command-line test finds the program traced here.
  return ev.Evaluator(program_dir=_program_dir())


@pytest.fixture(scope="module")
def swept(evaluator, policy_file):
  policies = ev.load_policies([str(policy_file), "hold"])
  assert [p.name for p in policies] == ["rand", "hold", "expert"]
  return evaluator.sweep(policies, ev.Grid(**TINY))


def _records(result, policy):
  rs = [r for r in result.records if r["policy"] == policy]
  assert len(rs) == 2  # two frictions x one mass
  return rs


def test_hold_reports_zero_success_in_every_cell(swept):
  run = swept.runs[0]
  for r in _records(swept, "hold"):
    assert r["success"] == r["success_paper"] == r["success_settled"] == 0.0
    assert r["successes"] == 0 and r["time_to_goal_s"] is None and r["overshoot_mm"] is None
    # A level palm holds the object at the centre, so the final error is the goal's distance.
    assert r["final_error_mm"] == pytest.approx(np.abs(run.goal_mm[:2]).mean(), abs=0.5)
  # Hold never grips, so its trials run the paper's full 150-step horizon and no further.
  assert (run.summary["end_step"][1] == 150).all()


def test_expert_matches_single_environment_rollouts(swept, cuboid_env, vstep):
  """The sweep's trials, replayed through the MJX env's own step, end the same way.

  The reference is the session's jitted step of 4 environments (the fixture grid has exactly 4
  trials), driven from the host with the numpy expert, each trial read at its first done.
  """
  env, run, p = cuboid_env, swept.runs[0], 2  # the expert is the third policy
  ids, n = env.ids, len(run.friction)
  assert n == 4
  tasks = jax.jit(jax.vmap(env.reset_task))(run.keys, run.friction, run.mass_g, run.goal_mm)
  ended, steps = np.zeros(n, bool), np.zeros(n, int)
  wins, err = np.zeros(n, bool), np.zeros(n)
  while not ended.all():
    t = jax.device_get(tasks)
    obj, vel = t.data.qpos[:, ids.object_y_qpos] * 1000.0, t.data.qvel[:, ids.object_y_dof] * 1000.0
    tasks, _, done, m = vstep(tasks, expert.expert_action(obj, t.goal_mm, vel))
    first = ~ended & (np.asarray(done) > 0)
    steps[~ended] += 1
    wins[first], err[first] = (
      np.asarray(m["success"])[first] > 0,
      np.asarray(m["distance_mm"])[first],
    )
    ended |= first
  np.testing.assert_array_equal(run.summary["grip_step"][p], np.where(wins, steps, -1))
  np.testing.assert_allclose(run.summary["paper_error_mm"][p], err, atol=1e-3)
  assert wins.sum() >= 3, "the expert should reach most goals; the comparison needs successes"
  rates = [r["success_paper"] for r in _records(swept, "expert")]
  assert rates == [wins[:2].mean(), wins[2:].mean()]


def test_wilson_interval_known_counts():
  # 47/50: p = 0.94, z^2/n = 3.8415/50 = 0.076829; centre = (0.94 + 0.038415) / 1.076829
  # = 0.908608; half = 1.959964 / 1.076829 * sqrt(0.94 * 0.06 / 50 + 3.8415 / 10000)
  # = 1.820126 * sqrt(0.001128 + 0.000384) = 1.820126 * 0.038886 = 0.070778 -> [0.8378, 0.9794].
  lo, hi = ev.wilson_interval(47, 50)
  assert lo == pytest.approx(0.83783, abs=1e-4) and hi == pytest.approx(0.97939, abs=1e-4)
  # 0/50: centre = half = 0.038415 / 1.076829 = 0.035674 -> [0, 0.0713].
  assert ev.wilson_interval(0, 50) == pytest.approx((0.0, 0.071349), abs=1e-5)
  lo, hi = ev.wilson_interval(50, 50)
  assert lo == pytest.approx(1 - 0.071349, abs=1e-5) and hi == 1.0
  with pytest.raises(ValueError):
    ev.wilson_interval(3, 2)


def test_results_round_trip_through_json_and_csv(swept, tmp_path):
  ev.write_json(tmp_path / "r.json", swept.records, {"note": "x"})
  ev.write_csv(tmp_path / "r.csv", swept.records)
  assert ev.load_results(tmp_path / "r.json") == swept.records
  assert ev.load_results(tmp_path / "r.csv") == swept.records
  assert any(r["time_to_goal_s"] is None for r in swept.records)  # None survives both
  bad = tmp_path / "bad.json"
  bad.write_text(json.dumps({"records": [{"policy": "x"}]}))
  with pytest.raises(ValueError, match="lacks algo"):
    ev.load_results(bad)
  # A file from before the static friction axis meant MuJoCo's one coefficient, ratio 1.
  old = [{k: v for k, v in r.items() if k != "static_friction_ratio"} for r in swept.records]
  ev.write_json(tmp_path / "old.json", old, {})
  assert ev.load_results(tmp_path / "old.json") == swept.records


def test_a_step_gone_non_finite_keeps_the_last_finite_errors():
  # Its metrics measure the object at 0 mm: the overshoot had been |0 - grip position|.
  obj, goal, gripped, grip_pos = (jnp.array(v) for v in ([38.0, 38.0], 40.0, [True, False], 35.0))
  m = {
    "nonfinite": jnp.array([1.0, 1.0]),
    "distance_mm": jnp.zeros(2),  # what the env reports for a non-finite step
    "overshoot_mm": jnp.array([35.0, 0.0]),  # |0 - 35| for the gripped one
  }
  dist, over = ev.finite_errors(obj, goal, gripped, grip_pos, m)
  np.testing.assert_allclose(dist, [2.0, 2.0])
  np.testing.assert_allclose(over, [3.0, 0.0])
  fine = {**m, "nonfinite": jnp.zeros(2), "distance_mm": jnp.array([1.0, 4.0])}
  dist, over = ev.finite_errors(obj, goal, gripped, grip_pos, fine)  # a finite step: its own
  np.testing.assert_allclose(dist, [1.0, 4.0])
  np.testing.assert_allclose(over, [35.0, 0.0])


def test_policy_names_are_unique_as_file_names(tmp_path):
  # "a b" and "a_b" had written one heat map; "x x x#2" had named two policies x#2.
  src = ROOT / "policies" / "paper_bc.npz"
  for name in ("a b", "a_b", "x", "x#2"):
    shutil.copy(src, tmp_path / f"{name}.npz")
  specs = [str(tmp_path / f"{n}.npz") for n in ("a b", "a_b", "x", "x", "x#2")]
  names = [p.name for p in ev.load_policies(specs, include_expert=False)]
  assert names == ["a b", "a_b#2", "x", "x#2", "x#2#2"], names
  assert len({ev.safe_name(n) for n in names}) == len(names)


def test_static_friction_axis_maps_to_the_envs_range():
  setting = ev.Grid(friction=(0.3,), mass_g=(150,), static_friction_ratio=(1.0, 1.25)).settings
  assert [s["static_friction_ratio"] for s in setting] == [1.0, 1.25]
  ranges = [
    ev._internal_config(EnvConfig(), "cuboid", s).static_friction_ratio_range for s in setting
  ]
  assert ranges == [None, (1.25, 1.25)]  # 1: the program without the switch


def test_bad_grids_rejected_by_the_cli():
  no_gl = {"MUJOCO_GL": "glx", "DISPLAY": ""}  # a backend MuJoCo knows, with no X server to use
  cases = {
    "empty friction axis": (["--friction"], {}),
    "mass values must be finite and > 0 g, got -5.0": (["--mass", "-5"], {}),
    "static friction ratio values must be in [1, 3], got [0.5]": (
      ["--static-friction-ratio", "0.5"],
      {},
    ),
    "unknown object 'anvil'": (["--objects", "cuboid", "anvil"], {}),
    # The cuboid leaves the pads at 135 mm: a goal whose grip window reaches past it, refused.
    "goals must lie within +-125 mm for the cuboid": (
      ["--goals", "130", "--objects", "cuboid"],
      {},
    ),
    "no such run folder, checkpoint or policy file": (["no/such/run"], {}),
    # Within the grip radius of the start: every policy "succeeds" at once (hold did, 1.00).
    "goals must lie beyond +-10 mm (the grip radius": (["--goals", "5", "40"], {}),
    # tan(0.88 rad) = 1.21: the object would not slide at the wrist's limit (train.py refuses it)
    "friction x static friction ratio must stay below tan(wrist_limit_rad 0.88) = 1.210": (
      ["--friction", "0.3", "0.5", "--static-friction-ratio", "1", "3", "--objects", "cuboid"],
      {},
    ),
    "obs delay values must be at most the episode's 150 steps, got [0, 160]": (
      ["--obs-delay", "0", "160", "--objects", "cuboid"],
      {},
    ),
    "--video needs an OpenGL backend": (["--video", "1", "--objects", "cuboid"], no_gl),
  }
  # In parallel: each process imports jax and mujoco (about 2 s) before it checks anything.
  procs = {
    msg: subprocess.Popen(
      [sys.executable, str(ROOT / "eval.py"), *flags],
      cwd=ROOT,
      env={**os.environ, **env},
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
    )
    for msg, (flags, env) in cases.items()
  }
  for msg, proc in procs.items():
    out, err = proc.communicate(timeout=60)
    err_lines = err.splitlines()
    assert proc.returncode == 2, (msg, err)
    assert len(err_lines) == 1 and err_lines[0].startswith("error: ") and msg in err_lines[0], err
    assert out == ""


def test_same_seed_gives_the_same_table(swept, evaluator):
  again = evaluator.sweep(swept.policies, ev.Grid(**TINY))
  assert again.compile_s == 0.0  # the cached program
  assert again.records == swept.records
  assert ev.format_table(again.records) == ev.format_table(swept.records)
  a = ev.trial_arrays(ev.Grid(**TINY), EnvConfig())
  b = ev.trial_arrays(ev.Grid(**TINY, seed=1), EnvConfig())
  assert not np.array_equal(a["goal_mm"], b["goal_mm"])
  assert ((np.abs(a["goal_mm"]) >= 30) & (np.abs(a["goal_mm"]) <= 50)).all()


def test_program_store_survives_a_corrupt_file(swept, tmp_path):
  """A stored program is rebuilt untraced; a damaged one is traced again and rewritten. The
  results never change (XLA's persistent cache serves the compiled program throughout)."""

  def sweep():
    return ev.Evaluator(program_dir=tmp_path).sweep(swept.policies, ev.Grid(**TINY))

  first = sweep()
  (stored,) = tmp_path.glob("rollout_*.jaxexport")
  assert first.loaded == 0 and first.records == swept.records
  stored.write_bytes(b"not a jax.export program")
  again = sweep()
  assert again.loaded == 0 and again.records == swept.records
  assert stored.read_bytes() != b"not a jax.export program"
  third = sweep()
  assert third.loaded == 1 and third.records == swept.records
  assert [f.name for f in tmp_path.iterdir()] == [stored.name]  # no temporary left behind


def test_chunked_sweep_matches_one_batch(swept, evaluator):
  """A grid bigger than max_batch runs in chunks through one program and gives the same trials.

  The fixture's 3 policies x 4 trials with max_batch 6: two chunks of 2 trials (one new program).
  """
  chunked = ev.Evaluator(program_dir=_program_dir(), max_batch=6)
  chunked._envs = evaluator._envs  # the same MJX model, no second build
  res = chunked.sweep(swept.policies, ev.Grid(**TINY))
  assert res.compiled + res.loaded >= 1 and res.programs == 1
  a, b = swept.runs[0], res.runs[0]
  for f in ("grip_step", "end_step", "paper_end_step", "settled_success", "paper_dropped"):
    np.testing.assert_array_equal(a.summary[f], b.summary[f], err_msg=f)
  for f in ("paper_error_mm", "settled_error_mm"):
    np.testing.assert_allclose(a.summary[f], b.summary[f], atol=1e-4, err_msg=f)
  np.testing.assert_allclose(a.object_mm, b.object_mm, atol=1e-4)
  assert [r["success"] for r in res.records] == [r["success"] for r in swept.records]
  assert a.loop_steps == b.loop_steps


def test_chunks_pad_and_join_on_the_host():
  """chunk_trials pads the last chunk with trial 0 and points recorded trials at their chunk;
  join_chunks drops the padding and takes each recorded trial from its own chunk."""
  k, n_pol, t1, nq = 5, 2, 3, 2
  assert ev.chunk_size(5, 2, 100) == 5
  assert ev.chunk_size(5, 2, 4) == 2  # 2 per chunk fit; 3 chunks of 2 (one padded)
  assert ev.chunk_size(1000, 3, 1000) == 250  # 333 fit: 4 chunks, evened out to 250
  trials = {
    "friction": np.arange(k, dtype=np.float32),
    "mass_g": np.arange(k, dtype=np.float32) + 100,
    "goal_mm": np.arange(k, dtype=np.float32) - 50,
    "keys": np.arange(2 * k, dtype=np.uint32).reshape(k, 2),
  }
  vk = np.array([1, 4], np.int32)
  chunks = ev.chunk_trials(trials, vk, 2)
  assert len(chunks) == 3
  np.testing.assert_array_equal(chunks[2][0], [4.0, 0.0])  # padded with trial 0
  np.testing.assert_array_equal([c[4] for c in chunks], [[1, 0], [0, 0], [0, 0]])
  assert ev.chunk_trials(trials, vk, 5)[0][4] is vk

  def fake(c):  # what the program would return for chunk c: values that name their trial
    fr = c[0]
    per = np.concatenate([fr + 10 * p for p in range(n_pol)])  # [P * size]
    summary = ev.TrialSummary(*[per + i for i in range(len(ev.TrialSummary._fields))])
    traj = np.stack([per * (t + 1) for t in range(t1)])
    q = np.zeros((t1, n_pol, len(vk), nq)) + fr[c[4]][None, None, :, None]
    return ev.RolloutOutput(summary, traj, -traj, q, np.int32(len(fr)))

  joined = ev.join_chunks([fake(c) for c in chunks], n_pol, k, vk)
  whole = fake(ev.chunk_trials(trials, vk, 5)[0])
  for f in ev.TrialSummary._fields:
    np.testing.assert_array_equal(getattr(joined.summary, f), getattr(whole.summary, f))
  np.testing.assert_array_equal(joined.object_mm, whole.object_mm)
  np.testing.assert_array_equal(joined.wrist_rad, whole.wrist_rad)
  np.testing.assert_array_equal(joined.qpos, whole.qpos)  # trials 1 and 4, from chunks 0 and 2


def _encoded_run(grid, n_policies=2):
  """An ObjectRun built by the sweep's host functions (trial_arrays, then _merge of a program
  output) whose summary encodes each trial's own friction and mass: no program runs.

  Paper error 100 mu + mass / 10 + 100 p mm (one value per cell and policy); trial n of a cell grips (at step 10 + c) when
  n < c, where c = 3 i_mu + i_m names the cell by the indices of its mu and mass on the axes;
  gripped trials settle, except in the last cell, where every grip drops after it.
  """
  t = ev.trial_arrays(grid, EnvConfig())
  k, n = len(t["friction"]), grid.trials
  i_mu = np.searchsorted(grid.friction, t["friction"].astype(np.float64).round(6))
  i_m = np.searchsorted(grid.mass_g, t["mass_g"].astype(np.float64))
  c = 3 * i_mu + i_m
  gripped = (np.arange(k) % n) < c  # trials of a cell are contiguous: n = k mod N
  per_policy = np.arange(n_policies)[:, None]
  error = 100 * t["friction"].astype(np.float64) + t["mass_g"] / 10 + 100 * per_policy
  last_cell = c == 3 * (len(grid.friction) - 1) + len(grid.mass_g) - 1
  settled = gripped & ~last_cell

  def flat(a):
    return np.broadcast_to(a, (n_policies, k)).reshape(-1)

  summary = ev.TrialSummary(
    grip_step=flat(np.where(gripped, 10 + c, -1)),
    paper_end_step=flat(np.where(gripped, 10 + c, 150)),
    paper_error_mm=flat(error),
    paper_dropped=flat(np.zeros(k, bool)),
    settled_success=flat(settled),
    settled_error_mm=flat(error + 0.5),
    settled_dropped=flat(gripped & last_cell),
    overshoot_mm=flat(np.zeros(k)),
    nonfinite=flat(np.zeros(k, bool)),
    end_step=flat(np.where(gripped, 20 + c, 150)),
  )
  traj = np.zeros((2, n_policies * k))
  out = ev.RolloutOutput(summary, traj, traj, np.zeros((2, n_policies, 0, 1)), np.int32(150))
  policies = [ev.Policy(f"p{i}") for i in range(n_policies)]
  vk = np.zeros(0, np.int32)
  run = ev._merge(
    "cuboid", grid.settings[0], policies, t, vk, [(list(range(n_policies)), out)], 0.02
  )
  return run, policies, c


def test_each_cell_gets_its_own_friction_and_mass():
  """On a 2-friction x 3-mass grid, the trials, the records and the table all put each cell's
  friction and mass where they belong (a swap of the two axes anywhere fails here)."""
  grid = ev.Grid(objects=("cuboid",), friction=(0.2, 0.4), mass_g=(100.0, 150.0, 200.0), trials=5)
  run, policies, _ = _encoded_run(grid)
  n = grid.trials
  # ObjectRun's documented order: trial k = (i_mu * n_mass + i_m) * N + n.
  for i_mu, mu in enumerate(grid.friction):
    for i_m, mass in enumerate(grid.mass_g):
      k = slice((i_mu * 3 + i_m) * n, (i_mu * 3 + i_m + 1) * n)
      np.testing.assert_allclose(run.friction[k], mu, rtol=1e-6)
      np.testing.assert_array_equal(run.mass_g[k], mass)
  records = ev.cell_records(run, grid, policies)
  assert len(records) == 2 * 6
  cells = {(r["policy"], round(r["friction"], 6), r["mass_g"]) for r in records}
  assert cells == {(p.name, mu, m) for p in policies for mu in (0.2, 0.4) for m in grid.mass_g}
  for r in records:
    p = int(r["policy"][1:])
    cell = 3 * grid.friction.index(r["friction"]) + grid.mass_g.index(r["mass_g"])
    assert r["final_error_mm"] == pytest.approx(100 * r["friction"] + r["mass_g"] / 10 + 100 * p)
    assert r["successes"] == cell and r["success"] == cell / n
    assert r["time_to_goal_s"] == (pytest.approx((10 + cell) * 0.02) if cell else None)
  # The table: rows policy x mass, columns friction (one object).
  table = ev.format_table(records, "final_error_mm").splitlines()
  for p in range(2):
    for mass in grid.mass_g:
      (line,) = [ln for ln in table if ln.split()[:2] == [f"p{p}", f"{mass:g}"]]
      got = [float(v) for v in line.split("|")[1].split()]
      assert got == [round(100 * mu + mass / 10 + 100 * p, 1) for mu in grid.friction], line
  rates = ev.format_table(records, "success").splitlines()
  for i_m, mass in enumerate(grid.mass_g):
    (line,) = [ln for ln in rates if ln.split()[:2] == ["p0", f"{mass:g}"]]
    assert line.split("|")[1].split() == [f"{(3 * i + i_m) / n:.2f}" for i in range(2)], line


def test_video_captions_use_the_tables_criterion(cli):
  """A gripped trial that then drops is a paper success but a settled failure: the caption of
  its video says what the table counts."""
  grid = ev.Grid(objects=("cuboid",), friction=(0.2, 0.4), mass_g=(100.0, 150.0, 200.0), trials=5)
  run, policies, c = _encoded_run(grid)
  k_drop = int(np.flatnonzero(c == 5)[0])  # the last cell: gripped, then dropped
  k_won, k_none = int(np.flatnonzero(c == 4)[0]), int(np.flatnonzero(c == 0)[0])
  for after, want in ((False, "success"), (True, "fail")):
    g = dataclasses.replace(grid, success_after_grip=after)
    result = ev.SweepResult(
      ev.cell_records(run, g, policies), [run], g, EnvConfig(), policies, 0, 0, 1, 0
    )
    assert cli.trial_outcome(result, run, 1, k_drop) == want
    assert cli.trial_outcome(result, run, 1, k_won) == "success"
    assert cli.trial_outcome(result, run, 1, k_none) == "fail"
    # The same count as the table's record of the cell.
    (rec,) = [
      r
      for r in result.records
      if r["policy"] == "p1" and r["mass_g"] == 200.0 and r["friction"] == 0.4
    ]
    outcomes = [cli.trial_outcome(result, run, 1, k) for k in range(k_drop, k_drop + grid.trials)]
    assert outcomes.count("success") == rec["successes"]


def test_recorded_trials_get_their_own_video_files(cli):
  # Explicit goals repeat across a cell's trials (and random ones can round to one millimetre):
  # the trial index keeps every recorded trial's file.
  grid = ev.Grid(objects=("cuboid",), friction=(0.3,), mass_g=(150.0,), trials=5, goals_mm=(40.0,))
  tr = ev.trial_arrays(grid, EnvConfig())
  ks = ev.video_trials(grid, 3, 0)
  stems = {
    cli.video_stem("gail", "cuboid", tr["friction"][k], tr["mass_g"][k], tr["goal_mm"][k], k)
    for k in ks
  }
  assert len(ks) == 3 and len(stems) == 3, stems


def test_write_video_leaves_no_partial_file(tmp_path):
  """An interrupted write (Ctrl-C mid-encoding) keeps the previous file and leaves no temporary;
  MP4 and GIF both."""
  import cv2
  from PIL import Image

  from regrasp_mjx import render

  frames = [np.full((48, 64, 3), 50 * i, np.uint8) for i in range(4)]
  for name in ("v.mp4", "v.gif"):
    assert render.write_video(frames, tmp_path / name, fps=10.0) == tmp_path / name
  cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
  n = 0
  while cap.read()[0]:
    n += 1
  assert n == 4
  with Image.open(tmp_path / "v.gif") as im:
    assert im.n_frames == 4

  class Interrupted(list):
    """Frames whose iteration stops at the third, as a KeyboardInterrupt would."""

    def __iter__(self):
      yield from self[:2]
      raise KeyboardInterrupt

  for name in ("v.mp4", "v.gif"):
    before = (tmp_path / name).read_bytes()
    with pytest.raises(KeyboardInterrupt):
      render.write_video(Interrupted(frames[::-1]), tmp_path / name, fps=10.0)
    assert (tmp_path / name).read_bytes() == before, name
  assert sorted(p.name for p in tmp_path.iterdir()) == ["v.gif", "v.mp4"]  # no temporary left
  with pytest.raises(ValueError, match="no frames"):
    render.write_video([], tmp_path / "empty.mp4", fps=10.0)
  assert not (tmp_path / "empty.mp4").exists()
  # OpenCV drops a frame it cannot write without a word (here one of another size; a full disk
  # likewise): the short video is refused, and nothing is published under the final name.
  odd = [*frames[:3], np.zeros((24, 32, 3), np.uint8)]
  with pytest.raises(OSError, match="short.mp4: the video holds 3 of its 4 frames"):
    render.write_video(odd, tmp_path / "short.mp4", fps=10.0)
  assert sorted(p.name for p in tmp_path.iterdir()) == ["v.gif", "v.mp4"]


def test_a_grid_too_big_for_memory_is_refused_before_it_runs():
  grid = ev.Grid(objects=("cuboid",), trials=10**9)
  with pytest.raises(ValueError, match=r"need about .* GiB of host memory .* use fewer --trials"):
    ev.check_host_memory(grid, 2, 175)
  ev.check_host_memory(ev.Grid(**TINY), 3, 175)  # the fixture's grid fits
  with pytest.raises(ValueError, match="seed must be an integer"):
    ev.Grid(**{**TINY, "seed": -1})
  with pytest.raises(ValueError, match="max_batch must be"):
    ev.Evaluator(max_batch=0)


def test_jnp_policy_matches_the_numpy_runtime(policy_file, tmp_path):
  """The sweep's MLP (zero-padded to a wider policy's width) acts as the deployment runtime."""
  wide = _save_random_policy(tmp_path / "wide.npz", hidden=(32, 24), seed=1)
  pols = [ev.load_policy(str(policy_file)), ev.load_policy(str(wide))]
  pb = ev.stack_policies(pols + [ev.expert_policy()], 4)
  assert pb.w[1].shape == (3, 32, 32)
  obs = np.random.default_rng(2).normal(size=(256, 4)) * [0.3, 40, 40, 30]
  for i, path in enumerate([policy_file, wide]):
    want = np_policy.load_policy(path).act(obs)
    got = ev.mlp_action(
      [w[i] for w in pb.w], [b[i] for b in pb.b], pb.obs_mean[i], pb.obs_std[i], pb.obs_clip[i], obs
    )
    np.testing.assert_array_equal(np.asarray(got), want)


def test_cli_evaluates_a_numpy_policy_file(cli, swept, policy_file, tmp_path, capsys):
  """The command line on the fixture's grid: same records (same seed), table and files."""
  cache = jax.config.jax_compilation_cache_dir or str(tmp_path / "cache")
  out = tmp_path / "out"
  out.mkdir()
  (out / "heatmap_gone.png").write_bytes(b"an earlier sweep's policy")
  rc = cli.main([str(policy_file), "hold", *TINY_FLAGS, "--out", str(out), "--cache", cache])
  printed = capsys.readouterr().out
  assert rc == 0
  assert "mu 0.5" in printed and "sweep run" in printed and "compile" in printed
  # The fixture traced the program into the store; the command line rebuilt it untraced.
  assert "1 of them read from the program store untraced" in printed
  assert "paper BC" in printed  # the random policy claims algo bc: Table 4's 150 g row matches
  assert ev.load_results(out / "results.csv") == swept.records
  for f in ("table.txt", "results.json", "heatmap_rand.png", "trajectories_expert.png"):
    assert (out / f).stat().st_size > 0, f
  # An earlier sweep's plots do not stay beside results they do not show; nor after --no-plots.
  assert not (out / "heatmap_gone.png").exists()
  again = [str(policy_file), "hold", *TINY_FLAGS, "--out", str(out), "--cache", cache, "--no-plots"]
  assert cli.main(again) == 0  # the same program, from the store
  assert not list(out.glob("heatmap_*.png")) and not list(out.glob("trajectories_*.png"))
  assert "|goal| in [30, 50] mm" in (out / "table.txt").read_text().splitlines()[1]  # random
  explicit = dataclasses.replace(swept, grid=ev.Grid(**TINY, goals_mm=(-40.0, 40.0)))
  assert ev.full_report(explicit).splitlines()[1] == "2 trials per cell, goals [-40.0, 40.0] mm"


def test_program_key_covers_the_settings_a_trace_reads():
  # JAX_DEFAULT_MATMUL_PRECISION=highest had been served the default-precision program.
  args = (np.zeros(3, np.float32),)
  key = ev._program_key(EnvConfig(), 150, args)
  with jax.default_matmul_precision("highest"):
    assert ev._program_key(EnvConfig(), 150, args) != key
  assert ev._program_key(EnvConfig(), 150, args) == key


def test_policy_with_velocity_observations_is_refused(cli, tmp_path, capsys):
  path = _save_random_policy(tmp_path / "vel.npz", obs_dim=6)
  with pytest.raises(ValueError, match="takes 6-D observations but the environment gives 4-D"):
    ev.check_policies([ev.load_policy(str(path))], EnvConfig())
  assert cli.main([str(path), *TINY_FLAGS, "--out", str(tmp_path)]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: ") and "--obs-velocities" in err and "\n" not in err


@pytest.mark.skipif(
  ctypes.util.find_library("OSMesa") is None, reason="libosmesa6 is not installed (no headless GL)"
)
def test_render_writes_a_video(tmp_path):
  """A few frames through MuJoCo's offscreen renderer (OSMesa, in a fresh process)."""
  out = tmp_path / "v.mp4"
  code = (
    "import numpy as np; from regrasp_mjx import assets, mdp, render; "
    "m = assets.load_model('cylinder'); q = np.tile(m.qpos0, (4, 1)); "
    "q[:, mdp.model_ids(m).wrist_qpos] = [0, .1, .2, .3]; "
    f"print(render.render_trial('cylinder', q, {str(out)!r}, goal_mm=40.0, caption='test'))"
  )
  env = {**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": str(ROOT)}
  r = subprocess.run(
    [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
  )
  assert r.returncode == 0, r.stderr
  import cv2

  cap = cv2.VideoCapture(r.stdout.strip().splitlines()[-1])
  frames = []
  while True:
    ok, f = cap.read()
    if not ok:
      break
    frames.append(f)
  assert len(frames) == 4 and frames[0].shape == (480, 640, 3)
  assert np.abs(frames[0].astype(int) - frames[3].astype(int)).mean() > 0.5  # the wrist moved
