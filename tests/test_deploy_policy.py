"""The numpy policy file: round trip, reference values, and every malformed file refused.

Also checks that the deployment package imports without jax (it runs on a robot's CPU).
"""

import json
import os
import pathlib
import pickle
import subprocess
import sys

import numpy as np
import pytest

from regrasp_mjx.deploy.policy import (
  FORMAT_VERSION,
  NumpyPolicy,
  PolicyFileError,
  load_policy,
  save_policy,
)
from regrasp_mjx.io import json_to_array

REPO = pathlib.Path(__file__).resolve().parent.parent
META = {
  "obs_names": ["wrist_angle_rad", "object_pos_mm", "goal_pos_mm", "distance_mm"],
  "obs_units": ["rad", "mm", "mm", "mm"],
  "actions": ["hold", "+0.01 rad", "-0.01 rad"],
  "ctrl_dt_s": 0.05,
  "wrist_step_rad": 0.01,
  "algo": "gail",
  "config": {"hidden": [16, 16]},
}


def random_layers(rng, dims=(4, 16, 16, 3)):
  return [
    (rng.normal(size=(a, b)) / np.sqrt(a), rng.normal(size=b) * 0.1)
    for a, b in zip(dims[:-1], dims[1:], strict=True)
  ]


def reference_logits(layers, mean, std, clip, obs):
  """A plain float64 forward pass, written independently of the runtime."""
  x = (np.asarray(obs, np.float64) - mean) / std
  if clip > 0:
    x = np.clip(x, -clip, clip)
  for i, (w, b) in enumerate(layers):
    x = x @ np.asarray(w, np.float32).astype(np.float64) + np.asarray(b, np.float32)
    if i < len(layers) - 1:
      x = np.maximum(x, 0)
  return x


@pytest.fixture
def saved(tmp_path):
  rng = np.random.default_rng(0)
  layers = random_layers(rng)
  mean = np.array([0.0, 10.0, 50.0, 40.0], np.float32)
  std = np.array([0.3, 30.0, 30.0, 30.0], np.float32)
  path = save_policy(tmp_path / "policy.npz", layers, mean, std, 5.0, META)
  return path, layers, mean, std


def good_arrays(saved_path):
  with np.load(saved_path, allow_pickle=False) as z:
    return {k: z[k] for k in z.files}


def write_npz(path, arrays):
  np.savez(path, **arrays)
  return path


def test_round_trip(saved):
  path, layers, mean, std = saved
  pol = load_policy(path)
  assert (pol.obs_dim, pol.n_actions) == (4, 3)
  assert pol.metadata["format"] == "regrasp_mjx.policy"
  assert pol.metadata["format_version"] == FORMAT_VERSION
  assert pol.metadata["activation"] == "relu"
  assert pol.metadata["config"] == META["config"]
  assert isinstance(pol.metadata["source_version"], str)
  assert pol.actions == META["actions"]
  z = good_arrays(path)
  assert z["format_version"].dtype == np.int64 and z["format_version"].shape == ()
  assert z["policy/w0"].dtype == np.float32 and z["obs_clip"].shape == ()
  rng = np.random.default_rng(1)
  for obs in rng.normal([0, 0, 50, 50], [0.5, 60, 60, 60], size=(20, 4)):
    np.testing.assert_allclose(
      pol.logits(obs), reference_logits(layers, mean, std, 5.0, obs), rtol=1e-12, atol=1e-12
    )


def test_batch_matches_single(saved):
  pol = load_policy(saved[0])
  obs = np.random.default_rng(2).normal([0, 0, 50, 50], [0.5, 60, 60, 60], size=(64, 4))
  logits = pol.logits(obs)
  assert logits.shape == (64, 3) and logits.dtype == np.float64
  single = np.stack([pol.logits(o) for o in obs])
  np.testing.assert_allclose(logits, single, rtol=1e-12, atol=1e-12)
  acts = pol.act(obs)
  assert acts.shape == (64,) and acts.dtype == np.int64
  assert [pol.act(o) for o in obs] == acts.tolist()
  assert isinstance(pol.act(obs[0]), int)
  p = pol.probs(obs)
  np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=1e-12)
  np.testing.assert_allclose(p[5], pol.probs(obs[5]), rtol=1e-12)
  # The single path reuses buffers: a returned array must not change on the next call.
  first = pol.logits(obs[0])
  snapshot = first.copy()
  pol.logits(obs[1])
  np.testing.assert_array_equal(first, snapshot)
  # Lists work too.
  assert pol.act(obs[3].tolist()) == acts[3]


def test_hand_computed_network():
  # obs (3, 1), mean (1, 1), std (2, 1): x = ((3-1)/2, (1-1)/1) = (1, 0).
  # Layer 0: w0 = [[1, -2], [5, 5]], b0 = (0.5, 1): x @ w0 + b0 = (1.5, -1) -> ReLU (1.5, 0).
  # Layer 1: w1 = [[2, 0, -1], [7, 7, 7]], b1 = (0, 1, 0): (3, 1, -1.5).
  w0, b0 = np.array([[1, -2], [5, 5]]), np.array([0.5, 1])
  w1, b1 = np.array([[2, 0, -1], [7, 7, 7]]), np.array([0, 1, 0])
  pol = NumpyPolicy([(w0, b0), (w1, b1)], np.array([1, 1]), np.array([2, 1]), 0.0, META)
  np.testing.assert_allclose(pol.logits([3, 1]), [3, 1, -1.5])
  assert pol.act([3, 1]) == 0
  # softmax(3, 1, -1.5) = exp(0, -2, -4.5) / sum.
  e = np.exp([0, -2, -4.5])
  np.testing.assert_allclose(pol.probs([3, 1]), e / e.sum(), rtol=1e-12)
  # Clipping at 0.5: x = (0.5, 0) -> layer 0 (1, -0) -> (1, 0) -> logits (2, 1, -1).
  clipped = NumpyPolicy([(w0, b0), (w1, b1)], np.array([1, 1]), np.array([2, 1]), 0.5, META)
  np.testing.assert_allclose(clipped.logits([3, 1]), [2, 1, -1])


def test_softmax_is_stable_for_huge_logits():
  w, b = np.zeros((4, 3)), np.array([1000.0, 999.0, -1000.0])
  pol = NumpyPolicy([(w, b)], np.zeros(4), np.ones(4), 0.0, META)
  p = pol.probs(np.zeros(4))
  assert np.all(np.isfinite(p))
  np.testing.assert_allclose(
    p, [1 / (1 + np.exp(-1)), np.exp(-1) / (1 + np.exp(-1)), 0], atol=1e-12
  )


@pytest.mark.parametrize(
  "obs, msg",
  [
    (np.zeros(3), r"shape \(3,\); expected \(4,\)"),
    (np.zeros((2, 5)), r"shape \(2, 5\)"),
    (np.zeros((2, 2, 4)), r"shape \(2, 2, 4\)"),
    (np.array([0.0, np.nan, 1.0, 2.0]), r"non-finite value at index \[1\]"),
    (np.array([[0.0, 1, 2, 3], [0, 1, np.inf, 3]]), r"non-finite value at index \[1, 2\]"),
  ],
)
def test_bad_observation(saved, obs, msg):
  pol = load_policy(saved[0])
  with pytest.raises(ValueError, match=msg):
    pol.act(obs)


def test_huge_finite_observation_is_not_refused(saved):
  # 1e308 + 1e308 overflows the one-pass sum check, but every value is finite: the policy must
  # act. With obs_clip 5 a huge value normalizes to the clip, as any value far out does.
  pol = load_policy(saved[0])
  huge, far = np.array([1e308, 1e308, 0.0, 0.0]), np.array([1e6, 1e6, 0.0, 0.0])
  with np.errstate(over="ignore"):  # (1e308 - mean) / std overflows to inf before the clip
    np.testing.assert_array_equal(pol.logits(huge), pol.logits(far))
    assert pol.act(huge) == pol.act(far)
    np.testing.assert_array_equal(pol.act(np.stack([far, huge])), [pol.act(far)] * 2)
    np.testing.assert_array_equal(pol.logits(-huge), pol.logits(-far))
    # A NaN beside the huge values is still found, at its own index.
    with pytest.raises(ValueError, match=r"non-finite value at index \[0, 2\]: nan"):
      pol.act([[1e308, 1e308, np.nan, 0.0], [0.0, 0.0, 0.0, 0.0]])


def _mutations():
  """(name, change to the arrays of a good file, expected message)."""

  def drop(k):
    return lambda a: a.pop(k)

  def setv(k, v):
    return lambda a: a.__setitem__(k, v)

  def bad_std(a):
    a["obs_std"] = a["obs_std"].copy()
    a["obs_std"][2] = 0.0

  def nan_weight(a):
    a["policy/w1"] = a["policy/w1"].copy()
    a["policy/w1"][3, 4] = np.nan

  return [
    ("missing obs_std", drop("obs_std"), "missing array.*obs_std"),
    ("missing bias", drop("policy/b1"), "missing array policy/b1"),
    ("missing metadata", drop("metadata"), "missing array.*metadata"),
    ("missing version", drop("format_version"), "missing array format_version"),
    ("mean shape", setv("obs_mean", np.zeros(3, np.float32)), r"obs_mean has shape \(3,\)"),
    ("bias shape", setv("policy/b0", np.zeros(5, np.float32)), r"policy/b0 has shape \(5,\)"),
    ("no chain", setv("policy/w1", np.zeros((15, 16), np.float32)), "layers do not chain"),
    ("wrong dtype", setv("policy/w0", np.zeros((4, 16))), "dtype float64, expected float32"),
    ("non-finite", nan_weight, "policy/w1.*non-finite"),
    ("std zero", bad_std, "obs_std must be > 0"),
    ("clip shape", setv("obs_clip", np.zeros(2, np.float32)), "obs_clip must be a scalar"),
    ("version 2", setv("format_version", np.asarray(2, np.int64)), "unknown format_version 2"),
    ("version float", setv("format_version", np.asarray(1.0)), "must be an integer scalar"),
    ("bad json", setv("metadata", np.frombuffer(b"{not json", np.uint8)), "not valid JSON"),
    ("metadata dtype", setv("metadata", np.zeros(3, np.int32)), "1-D uint8 JSON array"),
    ("metadata keys", setv("metadata", json_to_array({"format": "x"})), "metadata lacks"),
    (
      "metadata version",
      setv("metadata", _meta_with(format_version=7)),
      "metadata format_version 7",
    ),
    ("obs names", setv("metadata", _meta_with(obs_names=["a"])), "'obs_names' must be 4 strings"),
    ("activation", setv("metadata", _meta_with(activation="tanh")), "activation 'tanh'"),
    ("extra array", setv("policy/x0", np.zeros(1, np.float32)), "unexpected array 'policy/x0'"),
    ("layer gap", setv("policy/w5", np.zeros((3, 3), np.float32)), "missing array policy/w3"),
    ("control", setv("metadata", _meta_with()), None),
  ]


def _meta_with(**kw):
  from regrasp_mjx import __version__

  meta = {**META, "format": "regrasp_mjx.policy", "format_version": 1, "activation": "relu"}
  meta["source_version"] = __version__
  meta.update(kw)
  return json_to_array(meta)


@pytest.mark.parametrize("name, change, msg", _mutations(), ids=[m[0] for m in _mutations()])
def test_malformed_file_rejected(saved, tmp_path, name, change, msg):
  arrays = good_arrays(saved[0])
  change(arrays)
  path = write_npz(tmp_path / "bad.npz", arrays)
  if msg is None:  # the control: the mutation machinery itself yields a loadable file
    load_policy(path)
    return
  with pytest.raises(PolicyFileError, match=msg) as e:
    load_policy(path)
  assert str(path) in str(e.value)  # the message names the file


class _Exploit:
  """Unpickling this creates a file: the proof that a loader ran pickle."""

  def __init__(self, marker):
    self.marker = str(marker)

  def __reduce__(self):
    return (open, (self.marker, "w"))


def test_pickle_file_refused_and_not_run(tmp_path):
  marker = tmp_path / "PWNED"
  path = tmp_path / "policy.npz"
  path.write_bytes(pickle.dumps(_Exploit(marker)))
  with pytest.raises(PolicyFileError, match="pickle") as e:
    load_policy(path)
  assert str(path) in str(e.value)
  assert not marker.exists()
  # The control: the payload does create the file when something does unpickle it.
  armed = tmp_path / "ARMED"
  pickle.loads(pickle.dumps(_Exploit(armed))).close()
  assert armed.exists()


def test_object_array_in_npz_refused_and_not_run(saved, tmp_path):
  marker = tmp_path / "PWNED"
  arrays = good_arrays(saved[0])
  arrays["obs_mean"] = np.array([_Exploit(marker)] * 4, dtype=object)
  path = tmp_path / "policy.npz"
  np.savez(path, **arrays)  # numpy pickles object arrays inside the .npz
  with pytest.raises(PolicyFileError, match="pickle"):
    load_policy(path)
  assert not marker.exists()


@pytest.mark.parametrize(
  "content, msg",
  [(None, "no such file"), (b"", "file is empty"), (b"PK\x03\x04junk", "not a readable")],
)
def test_unreadable_files(tmp_path, content, msg):
  path = tmp_path / "p.npz"
  if content is not None:
    path.write_bytes(content)
  with pytest.raises(PolicyFileError, match=msg):
    load_policy(path)


def test_save_validates(tmp_path):
  rng = np.random.default_rng(0)
  layers = random_layers(rng)
  ok = dict(obs_mean=np.zeros(4), obs_std=np.ones(4), obs_clip=0.0)
  with pytest.raises(PolicyFileError, match="metadata lacks actions"):
    save_policy(
      tmp_path / "a.npz", layers, **ok, metadata={k: v for k, v in META.items() if k != "actions"}
    )
  with pytest.raises(PolicyFileError, match="'actions' must be 3 strings"):
    save_policy(tmp_path / "a.npz", layers, **ok, metadata={**META, "actions": ["a", "b"]})
  with pytest.raises(PolicyFileError, match="layers do not chain"):
    save_policy(tmp_path / "a.npz", [layers[0], layers[0]], **ok, metadata=META)
  with pytest.raises(PolicyFileError, match="obs_std must be > 0"):
    save_policy(tmp_path / "a.npz", layers, np.zeros(4), -np.ones(4), 0.0, META)
  with pytest.raises(PolicyFileError, match="not JSON-serialisable"):
    save_policy(tmp_path / "a.npz", layers, **ok, metadata={**META, "config": {"f": object()}})
  with pytest.raises(PolicyFileError, match="non-finite"):
    save_policy(tmp_path / "a.npz", [(np.full((4, 3), 1e300), np.zeros(3))], **ok, metadata=META)
  assert not list(tmp_path.iterdir())  # nothing written on failure
  # The metadata JSON on disk is exactly what was saved (plus the filled-in keys).
  p = save_policy(tmp_path / "b.npz", layers, **ok, metadata=META)
  meta = json.loads(good_arrays(p)["metadata"].tobytes())
  assert {k: meta[k] for k in META} == META


def test_deploy_imports_without_jax():
  """Importing the deployment package and every module in it must not pull in jax."""
  code = """
import importlib, pkgutil, sys
import regrasp_mjx.deploy as d
names = [m.name for m in pkgutil.iter_modules(d.__path__, "regrasp_mjx.deploy.")]
for n in names:
  importlib.import_module(n)
mine = ["policy", "synthetic", "marker", "calibrate", "camera"]
assert all(f"regrasp_mjx.deploy.{m}" in names for m in mine), names
bad = [m for m in ("jax", "jaxlib", "flax", "optax", "brax") if m in sys.modules]
assert not bad, bad
# The numpy/OpenCV modules need no mujoco either (the simulated robot may).
print("ok", len(names))
"""
  mine = """
import sys
import regrasp_mjx.deploy.policy, regrasp_mjx.deploy.synthetic, regrasp_mjx.deploy.marker
import regrasp_mjx.deploy.calibrate, regrasp_mjx.deploy.camera
bad = [m for m in ("jax", "flax", "mujoco", "torch") if m in sys.modules]
assert not bad, bad
print("ok")
"""
  env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
  for src in (code, mine):
    r = subprocess.run(
      [sys.executable, "-c", src], env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok")
