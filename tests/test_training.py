"""Tiny training runs of GAIL, PPO and BC; seeds, exact resume, corrupt checkpoints, bad flags.

All runs share one small configuration per algorithm, so each program compiles once and later
runs are served by the persistent compilation cache.
"""

import csv
import dataclasses
import hashlib
import os
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import tiny

from regrasp_mjx import checkpoint, cmdline, demos, export, io, run, training
from regrasp_mjx.config import EnvConfig, NetConfig, TrainConfig
from regrasp_mjx.deploy.policy import load_policy


def _rows(path):
  with open(path) as f:
    return list(csv.DictReader(f))


def test_an_error_names_a_checkpoint_only_where_one_was_saved(tmp_path):
  # A diverged update within the first --checkpoint-every-s had pointed at a folder never made.
  assert run._kept(tmp_path, 30.0) == (
    "no checkpoint had been saved yet (one every 30 s: --checkpoint-every-s)"
  )
  checkpoint.save(tmp_path, 1, {"x": np.zeros(2)}, {"epoch": 1})
  assert run._kept(tmp_path, 30.0) == f"the last good checkpoint is kept in {tmp_path}"


def test_gail_learns_and_seeds_differ(gail_two_seeds):
  out, res, logged = gail_two_seeds
  rows = _rows(out / "metrics.csv")
  assert {r["seed"] for r in rows} == {"0", "1"}
  # Epoch 0 is the untrained policy (its greedy action is one fixed tilt or a hold).
  start = [float(r["eval/success"]) for r in rows if r["epoch"] == "0"]
  assert max(res.eval_success) >= 0.8, res.eval_success
  assert np.mean(res.eval_success) >= np.mean(start) + 0.3, (start, res.eval_success)
  s0 = [r["disc/d_policy"] for r in rows if r["seed"] == "0"]
  s1 = [r["disc/d_policy"] for r in rows if r["seed"] == "1"]
  assert s0 != s1, "two seeds gave the same run"
  # The timed parts of run.train account for its wall time (each timed apart, and the epoch-0
  # evaluation's overlap with compiling, which a busy machine can give, counted once).
  parts = res.setup_s + res.compile_s + res.train_s + res.eval_s + res.host_s - res.overlap_s
  assert 0 < res.backend_s <= res.setup_s and 0.95 * res.wall_s <= parts <= res.wall_s, res
  assert 0.0 <= res.overlap_s <= min(res.eval_s, res.compile_s), res
  for f in ("config.json", "curves.png", "policy.npz", "policy_seed1.npz"):
    assert (out / f).is_file(), f
  assert checkpoint.list_checkpoints(out / "checkpoints")
  # The shipped demonstrations were recorded in the training environment: no warning, and the
  # policy names the file it learned from by its hash.
  assert not [m for m in logged if m.startswith("warning:")], logged
  shipped = demos.DEFAULT_DEMOS
  # Weights repeat only on the same CPU model and versions: the policy says where it was made.
  made = load_policy(out / "policy_seed1.npz").metadata["trained_on"]
  assert made["backend"] == jax.default_backend() and made["jax"] == jax.__version__, made
  assert made["cpu"] == cmdline.cpu_description() and made["mujoco-mjx"], made
  assert load_policy(out / "policy_seed1.npz").metadata["demos"] == {
    "path": "demos/cuboid.npz",
    "sha256": hashlib.sha256(shipped.read_bytes()).hexdigest(),
    "episodes": 6,
  }


def test_demonstrations_of_another_environment_are_named(tmp_path):
  # The shipped arrays with only their recorded environment changed to the file's state before
  # 2026-12-18 (2 ms steps, no palm field). The warning comes before anything compiles: the run
  # is stopped right after it by an output folder that cannot be made (below a file).
  arrays = io.load_npz(demos.DEFAULT_DEMOS)
  meta = io.array_to_json(arrays["metadata"])
  meta["env"]["sim_dt"] = 0.002
  del meta["env"]["palm"]
  path = io.atomic_save_npz(tmp_path / "old.npz", {**arrays, "metadata": io.json_to_array(meta)})
  (tmp_path / "file").write_text("")
  logged = []
  cfg = tiny("gail", seeds=2, epochs=1, demos=str(path))
  with pytest.raises(OSError):
    run.train(cfg, tmp_path / "file" / "run", progress=False, log=logged.append)
  assert len(logged) == 1, logged
  assert logged[0].startswith(
    f"warning: demonstrations {path} were recorded in another environment"
  )
  assert "palm not recorded (training 'pads')" in logged[0]
  assert "sim_dt 0.002 (training 0.004)" in logged[0]
  assert training.make_trainer(cfg).demos.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_bc_learns_from_demos(tmp_path):
  # Two seeds, as gail_two_seeds: BC's evaluation is that run's program (the compilation cache
  # serves it), and only BC's own small update compiles.
  cfg = tiny("bc", seeds=2, epochs=4)
  res = run.train(cfg, tmp_path, progress=False, log=lambda *_: None)
  rows = _rows(tmp_path / "metrics.csv")
  # Epoch 0 is the untrained policy, evaluated on the same trials as every later epoch.
  before = [float(r["eval/success"]) for r in rows if r["epoch"] == "0"]
  # BC sees [W_p, O_p, G_p, R_p] but the expert also watched the object's velocity, so
  # imitation is imperfect; each seed must still beat its untrained policy clearly.
  assert all(a >= b + 0.2 for a, b in zip(res.eval_success, before, strict=True)), (
    before,
    res.eval_success,
  )
  assert float(rows[-1]["bc/loss"]) < np.log(3)


def test_ppo_improves_its_return(tmp_path):
  cfg = tiny("ppo", epochs=3)
  res = run.train(cfg, tmp_path, progress=False, log=lambda *_: None)
  rows = _rows(tmp_path / "metrics.csv")
  assert res.env_steps == 3 * cfg.env_steps_per_epoch
  # rows[0] is the untrained evaluation (epoch 0); compare the first and last trained epochs.
  assert float(rows[-1]["reward/env"]) > float(rows[1]["reward/env"])


def test_ppo_gaussian_head_trains_and_exports(tmp_path):
  # One compiled epoch (run.train's epoch program, not its evaluation: the head changes what is
  # learnt and exported, and the run loop around it is the categorical head's, above).
  cfg = tiny("ppo", epochs=1, net=NetConfig(policy_head="gaussian"))
  trainer = training.make_trainer(cfg)
  ts = training.jit_init(trainer)(training.seed_keys(cfg))
  epoch = jax.jit(training.over_seeds(trainer.epoch, cfg.seeds, cfg.num_envs))
  ts, m = jax.device_get(epoch(ts))
  assert float(m["env_steps"][0]) == cfg.env_steps_per_epoch
  # Brax's entropy estimate of a tanh-Gaussian (it has no lower bound) is finite; the KL
  # estimate, (r - 1) - log r >= 0 per sample, is finite and above 0: the policy moved. (No upper
  # bound: this first epoch's last minibatch measured 7.8e5 here, against 0.04 for the
  # categorical head and 0.009 in the gaussian head's second epoch: the normalizer's early
  # statistics, BENCHMARKS.md "PPO's learning rate at large batches", the gaussian head.)
  kl = float(m["ppo/approx_kl"][0])
  assert np.isfinite(float(m["ppo/entropy"][0])) and np.isfinite(kl) and kl > 0.0, kl
  one = jax.tree.map(lambda x: x[0], ts)
  path = export.export_policy(tmp_path / "policy.npz", cfg, one.policy_params, one.normalizer)
  pol = load_policy(path)
  assert pol.act(np.zeros(4, np.float32)) in (0, 1, 2) and len(pol.metadata["actions"]) == 3


def test_resume_equals_uninterrupted(tmp_path):
  # seeds=2, as gail_two_seeds: the same compiled programs (only the epoch count differs).
  cfg = tiny("gail", seeds=2, epochs=2)
  run.train(cfg, tmp_path / "a", progress=False, log=lambda *_: None)
  run.train(dataclasses.replace(cfg, epochs=1), tmp_path / "b", progress=False, log=lambda *_: None)
  run.train(cfg, tmp_path / "b", resume=True, progress=False, log=lambda *_: None)
  a, b = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "b" / "metrics.csv")
  keys = [k for k in a[0] if k not in ("wall_s", "train_s")]
  assert [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]
  # Resuming the finished run trains nothing and keeps its result: the epoch count, and each
  # seed's last evaluation (restored from the checkpoint's rows, not NaN) in result and export.
  res = run.train(cfg, tmp_path / "b", resume=True, progress=False, log=lambda *_: None)
  last = [float(r["eval/success"]) for r in b if r["epoch"] == "2"]
  assert res.epochs == 2 and res.eval_success == last, (res.epochs, res.eval_success, last)
  meta = load_policy(tmp_path / "b" / "policy_seed1.npz").metadata
  assert (meta["epochs"], meta["eval_success"]) == (2, last[1])
  assert len(_rows(tmp_path / "b" / "metrics.csv")) == len(b)
  # A resume that would not continue the same run is refused before config.json changes: fewer
  # epochs than it has trained, or other demonstrations than its checkpoint names.
  before = (tmp_path / "b" / "config.json").read_bytes()
  quiet = dict(resume=True, progress=False, log=lambda *_: None)
  with pytest.raises(ValueError, match=r"--epochs 1: .*ckpt_000002.npz has trained 2 epochs"):
    run.train(dataclasses.replace(cfg, epochs=1), tmp_path / "b", **quiet)
  d = demos.load(demos.DEFAULT_DEMOS)
  copy = dataclasses.replace(d, metadata={**d.metadata, "note": "another recording"})
  other = demos.save(tmp_path / "other.npz", copy)
  with pytest.raises(ValueError, match=r"other.npz .* are not the ones .* trained on"):
    run.train(dataclasses.replace(cfg, demos=str(other)), tmp_path / "b", **quiet)
  # A folder in use (its lock held, here by this process's own open file) is refused, and a
  # new run into a folder that holds one (an --out given twice at once) too. The calls above
  # each took and released the lock: it outlives no run.train.
  with io.lock_folder(tmp_path / "b"):
    with pytest.raises(io.FolderBusy, match=rf"run folder .*b: in use by .*pid {os.getpid()}"):
      run.train(cfg, tmp_path / "b", **quiet)
  with pytest.raises(ValueError, match="holds a run already; resume it or use another folder"):
    run.train(cfg, tmp_path / "b", progress=False, log=lambda *_: None)
  assert (tmp_path / "b" / "config.json").read_bytes() == before


def test_a_new_run_stopped_before_it_saves_leaves_nothing(tmp_path):
  # Stopped (Ctrl-C here, XLA out of memory in use) after its folder and config.json were made
  # and its programs compiled, before its first checkpoint: the folder it made goes, a folder
  # it was given empty is left empty, and the next run can take either name.
  def stop(msg):
    if msg.startswith("compiled in"):
      raise KeyboardInterrupt

  cfg = tiny("gail", seeds=2, epochs=1)  # test_resume_equals_uninterrupted's programs
  with pytest.raises(KeyboardInterrupt):
    run.train(cfg, tmp_path / "made", progress=False, log=stop)
  assert not (tmp_path / "made").exists()
  (tmp_path / "given").mkdir()
  with pytest.raises(KeyboardInterrupt):
    run.train(cfg, tmp_path / "given", progress=False, log=stop)
  assert (tmp_path / "given").is_dir() and not any((tmp_path / "given").iterdir())
  # train.py's default folder, made empty for the run (made_folder): it goes as one the run made
  # (train.py had removed it only on the errors it caught, not on Ctrl-C).
  (tmp_path / "default").mkdir()
  with pytest.raises(KeyboardInterrupt):
    run.train(cfg, tmp_path / "default", progress=False, log=stop, made_folder=True)
  assert not (tmp_path / "default").exists()


def test_out_of_memory_is_one_line_naming_the_flags():
  # The GPU's XLA (jax 0.11.2, H100) ran out of memory while autotuning 4,194,304 environments'
  # epoch; this is its error's text. Other runtime errors pass through.
  e = jax.errors.JaxRuntimeError(
    "RESOURCE_EXHAUSTED: Failed to get configs for: 13 out of 472 instructions. See logs for all "
    "failures. Example failure: \nOut of memory while trying to allocate 64.02GiB with allocator "
    "GPU_0_bfc on device 0. [tf-allocator-allocation-error='']"
  )
  got = run.out_of_memory(e, "compiling an epoch", tiny("gail", num_envs=16, eval_envs=8))
  assert str(got) == (
    "compiling an epoch: out of CPU memory (Out of memory while trying to allocate 64.02GiB); "
    "use fewer environments (--num-envs 16, --eval-envs 8, --seeds 1)"
  )
  assert run.out_of_memory(jax.errors.JaxRuntimeError("INTERNAL: boom"), "x", tiny("gail")) is None
  # This CPU's own: 2 TiB of ones (refused at the allocation, more than any machine here has).
  with pytest.raises(jax.errors.JaxRuntimeError) as info:
    jax.jit(lambda: jnp.ones((2**41,), jnp.uint8))().block_until_ready()
  got = str(run.out_of_memory(info.value, "training", tiny("gail", num_envs=16, eval_envs=8)))
  assert got.startswith("training: out of CPU memory (RESOURCE_EXHAUSTED: Out of memory alloc")


def test_max_episodes_stop_evaluates_the_policy_it_exports(tmp_path):
  # Evaluations every 5th epoch, but the episode limit stops the run after the first: the
  # reported and exported success is that policy's, not the untrained one's (epoch 0).
  cfg = tiny("gail", seeds=2, epochs=3, eval_every=5, max_episodes=1)
  res = run.train(cfg, tmp_path, progress=False, log=lambda *_: None)
  rows = _rows(tmp_path / "metrics.csv")
  assert res.epochs == 1 and [r["epoch"] for r in rows] == ["0", "0", "1", "1"]
  stopped = [float(r["eval/success"]) for r in rows if r["epoch"] == "1"]
  assert res.eval_success == stopped
  assert load_policy(tmp_path / "policy.npz").metadata["eval_success"] == stopped[0]
  # Resumed, the stopped run stays stopped: it had trained one more epoch and checkpoint.
  said = []
  res = run.train(cfg, tmp_path, resume=True, progress=False, log=said.append)
  assert res.epochs == 1 and res.eval_success == stopped and res.train_s == res.resumed_train_s
  assert res.compile_s == 0.0 and not any(m.startswith("compiled in") for m in said)
  assert len(_rows(tmp_path / "metrics.csv")) == len(rows)
  assert [p.name for p in (tmp_path / "checkpoints").glob("ckpt_*.npz")] == ["ckpt_000001.npz"]
  assert "the run had stopped at epoch 1 (max_episodes 1 reached); nothing to train" in said


def test_compile_fns_calls_meanwhile_once_and_returns_its_result(monkeypatch):
  # A stand-in trainer of two tiny programs (only cfg, epoch and evaluate are used), with its
  # own cache so no other test sees its programs.
  monkeypatch.setattr(run, "_COMPILED", {})
  trainer = types.SimpleNamespace(
    cfg=tiny("ppo"),
    epoch=lambda ts: (ts * 2.0, {"n": ts.sum()}),
    evaluate=lambda ts, key: {"eval/success": ts.mean() + key.sum() * 0.0},
  )
  state = jnp.ones((1, 4))
  keys = jnp.zeros((1, 2), jnp.uint32)
  calls = []

  def meanwhile(wait_evaluate):
    # The evaluation's program, usable while the epoch may still be compiling.
    calls.append(float(wait_evaluate()(state, keys)["eval/success"][0]))
    return "state"

  epoch, evaluate, made, compile_s = run.compile_fns(trainer, state, meanwhile)
  assert made == "state" and calls == [1.0] and compile_s > 0.0
  assert float(evaluate(state, keys)["eval/success"][0]) == 1.0
  # A second call is served from the cache (nothing compiles) and still calls meanwhile.
  again = run.compile_fns(trainer, state, lambda wait: wait() is evaluate and "again")
  assert again == (epoch, evaluate, "again", 0.0)
  out, m = epoch(state)
  assert out.tolist() == [[2.0] * 4] and float(m["n"][0]) == 4.0
  # Each compiled program is checked against a device's free bytes by XLA's own account (the
  # 16-byte state, outputs less the donated state they reuse, temporaries): the epoch's 52
  # bytes on jax 0.10's CPU and the evaluation's 20 fit 64 bytes and not 16.
  need = run.program_bytes(epoch, run.tree_bytes(state))
  assert need is not None and 16 <= need <= 64, need
  monkeypatch.setattr(run, "_COMPILED", {})
  run.compile_fns(trainer, state, free=64)
  monkeypatch.setattr(run, "_COMPILED", {})
  with pytest.raises(ValueError, match=r"^an (epoch|evaluation): 0.00 GiB of CPU memory needed, "):
    run.compile_fns(trainer, state, free=16)


def test_corrupt_checkpoint_falls_back(tmp_path, capsys):
  cfg = tiny("gail", seeds=2, epochs=2)
  run.train(cfg, tmp_path, progress=False, log=lambda *_: None)
  ckpts = checkpoint.list_checkpoints(tmp_path / "checkpoints")
  assert len(ckpts) == 2
  data = bytearray(ckpts[-1].read_bytes())
  data[len(data) // 2] ^= 0xFF
  ckpts[-1].write_bytes(bytes(data))
  trainer = training.make_trainer(cfg)
  template = training.jit_init(trainer).eval_shape(training.seed_keys(cfg))
  warnings = []
  ts, record, path = checkpoint.load_latest(tmp_path / "checkpoints", template, warnings.append)
  assert path == ckpts[0] and record["epoch"] == 1
  assert len(warnings) == 1 and str(ckpts[-1]) in warnings[0]
  ckpts[0].write_bytes(ckpts[0].read_bytes()[:100])
  with pytest.raises(checkpoint.CheckpointError, match="not a readable .npz"):
    checkpoint.load(ckpts[0], template)
  # None loads: --resume starts again and sets the old ones aside, where save() would otherwise
  # prune the new run's lower-numbered checkpoints as the oldest.
  logged = []
  run.train(cfg, tmp_path, resume=True, progress=False, log=logged.append)
  assert any("2 unloadable checkpoint(s) moved to" in m for m in logged), logged
  new = checkpoint.list_checkpoints(tmp_path / "checkpoints")
  assert [p.name for p in new] == ["ckpt_000001.npz", "ckpt_000002.npz"]
  assert checkpoint.load(new[-1], template)[1]["epoch"] == 2
  aside = sorted(p.name for p in (tmp_path / "checkpoints" / "unloadable_0").iterdir())
  assert aside == ["ckpt_000001.npz", "ckpt_000002.npz"]


@pytest.mark.parametrize(
  "flags, msg",
  [
    (["--num-envs", "-4"], "num_envs must be >= 1, got -4"),
    (
      ["--num-envs", "10", "--unroll-length", "3", "--ppo.num-minibatches", "4"],
      "num_envs x unroll_length = 10 x 3 = 30 is not divisible by ppo.num_minibatches = 4",
    ),
    (["--demos", "missing.npz"], "--demos missing.npz: no such file"),
    (["--object", "anvil"], "unknown object 'anvil'"),
    (["--friction", "0.5", "0.1"], "friction_range must satisfy"),
    (["--ppo.discount", "1.5"], "need 0 < discount < 1"),
    (["--net.obs-clip", "-1"], "obs_clip must be a finite number >= 0, got -1.0"),
    (["--net.policy-head", "beta"], "unknown policy_head 'beta'; expected one of categorical"),
    (["--algo", "bc", "--net.policy-head", "gaussian"], "'gaussian' is for ppo and gail"),
    (["--resume", "nowhere"], "no config.json there"),
    (["--resume", "r", "--seeds", "4"], "--seeds cannot change it (only --epochs can"),
    (["--env.sim-dt", "0"], "--env.sim-dt: sim_dt must be a finite number > 0, got 0.0"),
    (["--env.ctrl-dt", "inf"], "--env.ctrl-dt: ctrl_dt must be a finite number > 0, got inf"),
    (["--gail.learning-rate", "nan"], "--gail.learning-rate: learning_rate must be a finite"),
    (["--checkpoint-every-s", "nan"], "checkpoint_every_s must be a finite number >= 0, got nan"),
  ],
)
def test_bad_flags_fail_before_compiling(flags, msg):
  r = subprocess.run(
    [sys.executable, "train.py", *flags], capture_output=True, text=True, timeout=120
  )
  assert r.returncode == 2, r.stderr
  assert r.stderr.strip().splitlines() == [f"error: {msg}"] or msg in r.stderr.strip()
  assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_normalizer_std_floor_bounds_what_normalizes_not_what_is_tracked():
  from regrasp_mjx import networks

  res = jnp.asarray(EnvConfig().obs_resolution)  # 0.01 rad, 1 mm, 1 mm, 1 mm
  still = jnp.tile(jnp.array([0.0, 0.5, 40.0, 39.5]), (64, 1))  # nothing has moved yet
  still = still.at[:, 2].set(jnp.linspace(-50.0, 50.0, 64))  # the goals vary
  norm = networks.update_normalizer(networks.init_normalizer(4), still, res)
  np.testing.assert_allclose(np.asarray(norm.std)[[0, 1, 3]], [0.01, 1.0, 1.0])
  assert float(norm.std[2]) > 25.0  # a spread quantity keeps its own std
  assert float(networks.update_normalizer(networks.init_normalizer(4), still).std[1]) < 1e-3
  # The next update recomputes the std from the tracked variance (not from the floored std).
  moved = still.at[:, 1].set(jnp.linspace(-100.0, 100.0, 64))
  a = networks.update_normalizer(norm, moved, res)
  b = networks.update_normalizer(
    networks.update_normalizer(networks.init_normalizer(4), still), moved
  )
  np.testing.assert_allclose(np.asarray(a.std)[1], np.asarray(b.std)[1], rtol=1e-6)


def test_obs_clip_defaults_per_algorithm():
  """PPO does not clip its normalized observations, GAIL and BC clip at 10; a given value stays."""
  assert TrainConfig(algo="ppo").net.obs_clip == 0.0
  assert TrainConfig(algo="gail").net.obs_clip == TrainConfig(algo="bc").net.obs_clip == 10.0
  cfg = TrainConfig.gpu(algo="ppo", net=NetConfig(obs_clip=5.0))
  assert cfg.net.obs_clip == 5.0
  assert TrainConfig.from_dict(cfg.to_dict()) == cfg
  assert TrainConfig.from_dict(TrainConfig(algo="gail").to_dict()).net.obs_clip == 10.0


def test_invalid_demos_file_is_rejected(tmp_path):
  bad = tmp_path / "bad.npz"
  np.savez(bad, obs=np.zeros((3, 4), np.float32))
  r = subprocess.run(
    [sys.executable, "train.py", "--demos", str(bad)], capture_output=True, text=True, timeout=120
  )
  assert r.returncode == 2 and "missing arrays" in r.stderr and str(bad) in r.stderr


def test_presets_per_algorithm_through_train_py():
  """The gpu preset's PPO steps at 1e-4, GAIL at 3e-4; train.py passes --algo to the preset."""
  import train

  assert TrainConfig.gpu(algo="ppo").ppo.learning_rate == 1e-4
  assert TrainConfig.gpu(algo="gail").ppo.learning_rate == TrainConfig.gpu().ppo.learning_rate
  assert TrainConfig.gpu().ppo.learning_rate == 3e-4
  cfg = train.build_config(train.parse(["--preset", "gpu", "--algo", "ppo"]))
  assert cfg.algo == "ppo" and cfg.ppo.learning_rate == 1e-4
  # The algorithm's own defaults reach train.py (the preset was once built as GAIL's, so PPO
  # runs got GAIL's observation clip of 10).
  assert cfg.net.obs_clip == 0.0
  assert train.build_config(train.parse(["--algo", "ppo"])).net.obs_clip == 0.0
  assert train.build_config(train.parse(["--algo", "gail"])).net.obs_clip == 10.0
  cfg = train.build_config(
    train.parse(["--preset", "gpu", "--algo", "ppo", "--ppo.learning-rate", "3e-4"])
  )
  assert cfg.ppo.learning_rate == 3e-4 and cfg.ppo.num_minibatches == 8


def test_over_seeds_indexes_one_seed_and_maps_several():
  def f(tree, key):
    noise = jax.random.normal(key, tree["x"].shape)
    return {"y": tree["x"] * 2 + noise, "n": tree["n"] + 1, "const": 0.5}

  for seeds in (1, 3):
    tree = {"x": np.arange(seeds * 4.0).reshape(seeds, 4), "n": np.arange(seeds)}
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    got = jax.jit(training.over_seeds(f, seeds))(tree, keys)
    want = jax.jit(jax.vmap(f))(tree, keys)
    for k in want:
      assert np.shape(got[k]) == np.shape(want[k]) and got[k].dtype == want[k].dtype, k
      np.testing.assert_allclose(got[k], want[k], rtol=1e-6)
  assert training.over_seeds(f, 1).__name__ == "f"  # the programs keep their names in logs


def test_over_seeds_vmaps_cpu_physics_under_the_cpu_flags(monkeypatch):
  # The form run.train compiles the epoch and the evaluation in (BENCHMARKS.md "Compiling: the
  # seed axis"): the indexed form squeezes the seed axis away, vmap's batches the sum over it.
  from regrasp_mjx import cmdline

  def indexed(seeds, batch):
    fn = training.over_seeds(lambda x: x.sum(), seeds, batch)
    return "squeeze" in str(jax.make_jaxpr(fn)(np.ones((seeds, 3))))

  assert jax.default_backend() == "cpu" and cmdline.cpu_flags_set()  # conftest's XLA_FLAGS
  small = TrainConfig.cpu().num_envs
  assert small <= 64 and TrainConfig.cpu().seeds == 1
  assert not indexed(1, small) and not indexed(1, 1024)
  assert indexed(1, None)  # no batch of physics: indexed
  # Under XLA's default YNNPACK reductions (flags not set) only small CPU batches keep vmap.
  monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=+reduce")
  assert not indexed(1, small) and indexed(1, 128)
  assert not indexed(2, 128)
