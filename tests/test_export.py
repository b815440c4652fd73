"""Export to numpy: the numpy runtime matches the JAX policy; the export CLI on a run folder."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics

from regrasp_mjx import checkpoint, export, networks, training
from regrasp_mjx.config import NetConfig, TrainConfig
from regrasp_mjx.deploy.policy import load_policy


def _state(cfg):
  trainer = training.make_trainer(cfg)
  ts = jax.jit(trainer.init)(jax.random.PRNGKey(3))
  # A normalizer with non-trivial statistics (and one clipped feature at the extremes).
  data = jax.random.normal(jax.random.PRNGKey(4), (512, 4)) * jnp.array([0.3, 40.0, 40.0, 30.0])
  ts = ts.replace(normalizer=running_statistics.update(ts.normalizer, data))
  return trainer, ts


def test_numpy_policy_matches_jax(tmp_path):
  cfg = TrainConfig.cpu(num_envs=4, unroll_length=4, ppo=TrainConfig().ppo)
  trainer, ts = _state(cfg)
  path = export.export_policy(tmp_path / "p.npz", cfg, ts.policy_params, ts.normalizer)
  pol = load_policy(path)
  obs = np.random.default_rng(0).normal(size=(10_000, 4)).astype(np.float32)
  obs *= np.array([0.5, 80.0, 50.0, 60.0], np.float32)
  obs[:50] *= 100.0  # far outside the statistics: exercises the clip
  make_policy = networks.make_inference_fn(trainer.nets)
  policy = jax.jit(make_policy(ts.policy_params, ts.normalizer, deterministic=True))
  actions, probs = policy(jnp.asarray(obs), jax.random.PRNGKey(0))
  np.testing.assert_array_equal(pol.act(obs), np.asarray(actions))
  np.testing.assert_allclose(pol.probs(obs), np.asarray(probs), atol=1e-5)
  for i in range(0, 10_000, 997):  # the single-observation path agrees too
    assert pol.act(obs[i]) == int(actions[i])
  meta = pol.metadata
  assert meta["obs_names"][:2] == ["wrist_angle_rad", "object_pos_mm"]
  assert meta["ctrl_dt_s"] == cfg.env.ctrl_dt and meta["algo"] == "gail"


def test_gaussian_head_exports_its_greedy_policy(tmp_path):
  # The gaussian head's 2 outputs are folded into 3 logits whose argmax is the bin of its mean.
  cfg = TrainConfig.cpu(
    algo="ppo", num_envs=4, unroll_length=4, net=NetConfig(policy_head="gaussian")
  )
  trainer, ts = _state(cfg)
  p = ts.policy_params["params"]  # a wider mean than at initialization, to reach every bin
  out = {"kernel": p["out"]["kernel"] * 10.0, "bias": p["out"]["bias"] + 0.1}
  ts = ts.replace(policy_params={"params": {**p, "out": out}})
  path = export.export_policy(tmp_path / "g.npz", cfg, ts.policy_params, ts.normalizer)
  pol = load_policy(path)
  obs = np.random.default_rng(1).normal(size=(10_000, 4)).astype(np.float32)
  obs *= np.array([0.5, 80.0, 50.0, 60.0], np.float32)
  obs_n = networks.normalize(trainer.nets, ts.normalizer, jnp.asarray(obs))
  mean = trainer.nets.policy.apply(ts.policy_params, obs_n)[..., 0]
  greedy = np.asarray(networks.gaussian_bin(mean))
  assert len(np.unique(greedy)) == 3  # the check sees all three bins
  np.testing.assert_array_equal(pol.act(obs), greedy)
  make_policy = networks.make_inference_fn(trainer.nets)
  actions, _ = jax.jit(make_policy(ts.policy_params, ts.normalizer, deterministic=True))(
    jnp.asarray(obs), jax.random.PRNGKey(0)
  )
  np.testing.assert_array_equal(np.asarray(actions), greedy)


def test_export_cli_from_a_checkpoint(tmp_path):
  cfg = TrainConfig.cpu(num_envs=4, unroll_length=4)
  trainer = training.make_trainer(cfg)
  ts = training.jit_init(trainer)(training.seed_keys(cfg))
  run_dir = tmp_path / "run"
  from regrasp_mjx import io

  io.atomic_write_json(run_dir / "config.json", cfg.to_dict())
  rows = [{"epoch": 1, "seed": 0, "eval/success": 0.75}]
  trained_on = {"backend": "cpu", "device": "test"}
  record = {"train_s": 0.0, "rows": rows, "trained_on": trained_on}
  checkpoint.save(run_dir / "checkpoints", 1, ts, record)
  out = tmp_path / "exported.npz"
  # A bare checkpoint name, from inside the checkpoints folder: its run is two folders up.
  r = subprocess.run(
    [sys.executable, "-m", "regrasp_mjx.export", "ckpt_000001.npz", "--out", str(out)],
    capture_output=True,
    text=True,
    timeout=300,
    cwd=run_dir / "checkpoints",
  )
  assert r.returncode == 0, r.stderr
  pol = load_policy(out)
  one = jax.tree.map(lambda x: x[0], ts)
  w0 = np.asarray(one.policy_params["params"]["hidden_0"]["kernel"])
  np.testing.assert_array_equal(pol._w[0], w0.astype(np.float64))
  # What the run's own export records: its demonstrations, epochs, evaluation and machine.
  meta = pol.metadata
  assert meta["demos"]["sha256"] == training.make_trainer(cfg).demos.to_dict()["sha256"]
  assert (meta["epochs"], meta["eval_success"], meta["trained_on"]) == (1, 0.75, trained_on)
  # A checkpoint that names its demonstrations (written since 2026-12-22) is exported with
  # those, not with the file as it is now (re-recorded since, say: another SHA-256).
  current = training.make_trainer(cfg).demos.to_dict()
  trained = {**current, "sha256": "0" * 64}
  checkpoint.save(run_dir / "checkpoints", 2, ts, {**record, "demos": trained})
  r = subprocess.run(
    [sys.executable, "-m", "regrasp_mjx.export", str(run_dir), "--out", str(out)],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 0, r.stderr
  assert load_policy(out).metadata["demos"] == trained
  # Writing over the source (or anything resume reads) is refused, and the checkpoint stays.
  ckpt = run_dir / "checkpoints" / "ckpt_000001.npz"
  before = ckpt.read_bytes()
  r = subprocess.run(
    [sys.executable, "-m", "regrasp_mjx.export", str(ckpt), "--out", str(ckpt)],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and "which holds its checkpoints" in r.stderr, r.stderr
  assert ckpt.read_bytes() == before
  r = subprocess.run(
    [sys.executable, "-m", "regrasp_mjx.export", str(tmp_path / "none"), "--out", str(out)],
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert r.returncode == 2 and r.stderr.strip().startswith("error:") and "Traceback" not in r.stderr
