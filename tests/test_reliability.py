"""Reliability and security: kills during saves, garbage and pickles on disk, a full disk, fuzzed
files, NaN physics during training, and runs that repeat bit for bit (evaluation sweeps that
repeat: tests/test_eval.py).

The checkpoint tests save a real pytree (a TrainState-shaped tree of numpy arrays) through
``regrasp_mjx.checkpoint``, so they need no training. The training tests (marked ``slow``, still
run by CI) share one tiny fault-injecting GAIL configuration, compiled once for the module. The
UDP parser's fuzz tests live in ``tests/test_protocol.py``; the command-line tests in
``tests/test_cli_errors.py``.
"""

import csv
import dataclasses
import errno
import importlib.util
import json
import os
import pathlib
import pickle
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from typing import Any, NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from regrasp_mjx import checkpoint, demos, io
from regrasp_mjx.deploy import policy as np_policy

ROOT = pathlib.Path(__file__).resolve().parent.parent
POLICY = ROOT / "policies" / "gail_cuboid.npz"
DEMOS = ROOT / "demos" / "cuboid.npz"


# --------------------------------------------------------------------------------- a checkpoint
class Adam(NamedTuple):
  count: np.ndarray
  mu: dict
  nu: dict


def make_state(epoch: int) -> dict[str, Any]:
  """A TrainState-shaped pytree whose every value depends on ``epoch`` (about 1 MB, so that a
  write takes long enough for some kills to land inside it)."""
  rng = np.random.default_rng(epoch)
  params = {
    "Dense_0": {"kernel": rng.normal(size=(4, 128)).astype(np.float32), "bias": np.zeros(128)},
    "Dense_1": {"kernel": rng.normal(size=(128, 3)).astype(np.float32), "bias": np.ones(3)},
  }
  zeros = {k: {n: np.zeros_like(v) + epoch for n, v in d.items()} for k, d in params.items()}
  return {
    "policy_params": {"params": params},
    "opt_state": (Adam(np.array(epoch, np.int32), zeros, zeros), ()),
    "env_state": {"qpos": np.full((512, 512), epoch, np.float32), "obs": rng.random((64, 4))},
    "key": np.array([0, epoch], np.uint32),
    "env_steps": np.array(epoch * 4096.0, np.float32),
    "flags": rng.random(64) < 0.5,
  }


def assert_state_equal(a, b):
  import jax

  la, ta = jax.tree_util.tree_flatten(a)
  lb, tb = jax.tree_util.tree_flatten(b)
  assert ta == tb
  for x, y in zip(la, lb, strict=True):
    assert x.dtype == y.dtype and x.shape == y.shape
    np.testing.assert_array_equal(x, y)


# The zygote imports jax and checkpoint once, then forks one writer per round, which resumes from
# the newest checkpoint that loads and saves epoch after epoch until it is killed.
_ZYGOTE = textwrap.dedent(
  """
  import os, sys
  sys.path.insert(0, {tests!r})
  from test_reliability import make_state
  from regrasp_mjx import checkpoint
  directory = sys.argv[1]
  for line in sys.stdin:
    pid = os.fork()
    if pid == 0:
      found = checkpoint.load_latest(directory, make_state(0), warn=lambda m: None)
      epoch = 1 if found is None else found[1]["epoch"] + 1
      while True:
        checkpoint.save(directory, epoch, make_state(epoch), {{"writer": os.getpid()}}, keep=3)
        os.write(1, f"saved {{epoch}}\\n".encode())
        epoch += 1
    os.write(1, f"pid {{pid}}\\n".encode())
    os.waitpid(pid, 0)
    os.write(1, f"dead {{pid}}\\n".encode())
  """
)


def test_kill_during_save_leaves_only_complete_checkpoints(tmp_path):
  """30 SIGKILLs at random moments of a checkpointing loop: every final file is complete."""
  directory = tmp_path / "checkpoints"
  env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
  zygote = subprocess.Popen(
    [sys.executable, "-c", _ZYGOTE.format(tests=str(ROOT / "tests")), str(directory)],
    stdin=subprocess.PIPE,
    stdout=subprocess.PIPE,
    env=env,
    text=True,
    bufsize=1,
  )
  rng = random.Random(0)
  template = make_state(0)
  latest, interrupted, rounds_with_saves = 0, 0, 0
  try:
    for _ in range(30):
      zygote.stdin.write("go\n")
      zygote.stdin.flush()
      saved = []
      for line in zygote.stdout:  # the writer may report a save before the zygote its pid
        word, n = line.split()
        if word == "pid":
          break
        saved.append(int(n))
      time.sleep(rng.uniform(0.0, 0.15))
      os.kill(int(n), signal.SIGKILL)
      for line in zygote.stdout:
        word, n = line.split()
        if word == "dead":
          break
        saved.append(int(n))
      rounds_with_saves += bool(saved)
      if saved:  # the writer resumed right after the newest complete checkpoint
        assert saved[0] == latest + 1, (saved, latest)
      interrupted += bool(checkpoint.stale_temporaries(directory))
      # No partial file under a final name: every ckpt_*.npz loads and holds its epoch's state.
      for path in checkpoint.list_checkpoints(directory):
        state, record = checkpoint.load(path, template)
        assert path.name == f"ckpt_{record['epoch']:06d}.npz"
        assert_state_equal(state, make_state(record["epoch"]))
      found = checkpoint.load_latest(directory, template, warn=lambda m: None)
      if found is None:
        assert not saved and latest == 0
        continue
      state, record, path = found
      # The newest is the last reported save, or the next one when the kill fell between its
      # rename and the report.
      last = saved[-1] if saved else latest
      assert record["epoch"] in (last, last + 1), (record["epoch"], saved, latest)
      assert_state_equal(state, make_state(record["epoch"]))
      latest = record["epoch"]
  finally:
    zygote.stdin.close()
    zygote.wait(timeout=30)
  # Kills must have come after complete saves (so that writers resumed) and inside writes (a
  # temporary file left behind, which the next save removes), or the test proved nothing.
  assert rounds_with_saves >= 10, f"only {rounds_with_saves} of 30 rounds saved a checkpoint"
  assert interrupted >= 1, "no kill interrupted a write"


# ----------------------------------------------------------------------------- garbage on disk
def _save_checkpoint(directory: pathlib.Path, epoch: int) -> pathlib.Path:
  return checkpoint.save(directory, epoch, make_state(epoch), {"note": "test"}, keep=10)


def _truncated(data: bytes) -> bytes:
  return data[: len(data) // 2]


def _bit_flipped(data: bytes) -> bytes:
  b = bytearray(data)
  b[len(b) // 2] ^= 0x10  # inside the largest array's bytes: the zip CRC catches it
  return bytes(b)


GARBAGE = {
  "truncated": (_truncated, "not a readable .npz"),
  "zero-length": (lambda data: b"", "file is empty"),
  "bit-flipped": (_bit_flipped, "not a readable .npz"),
}


def _loaders():
  """{name: load(path)} for every loader of .npz files."""
  from regrasp_mjx import evaluation

  return {
    "checkpoint": lambda p: checkpoint.load(p, make_state(0)),
    "demos": demos.load,
    "policy": np_policy.load_policy,
    "eval policy": lambda p: evaluation.load_policy(str(p)),
  }


def _valid_file(kind: str, tmp_path: pathlib.Path) -> pathlib.Path:
  if kind == "checkpoint":
    return _save_checkpoint(tmp_path / "valid", 1)
  src = DEMOS if kind == "demos" else POLICY
  return pathlib.Path(shutil.copy(src, tmp_path / src.name))


@pytest.mark.parametrize("loader", ["checkpoint", "demos", "policy", "eval policy"])
@pytest.mark.parametrize("garbage", sorted(GARBAGE))
def test_garbage_files_are_rejected_naming_the_file(tmp_path, loader, garbage):
  good = _valid_file(loader, tmp_path)
  load = _loaders()[loader]
  load(good)  # the control: the intact file loads
  mangle, msg = GARBAGE[garbage]
  bad = tmp_path / f"bad_{good.name}"
  bad.write_bytes(mangle(good.read_bytes()))
  with pytest.raises(ValueError, match=msg) as e:  # FileFormatError is a ValueError
    load(bad)
  assert str(bad) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("loader", ["checkpoint", "demos", "policy", "eval policy"])
def test_temporary_files_are_never_loaded(tmp_path, loader):
  """A complete temporary file of a killed write is still not a finished file."""
  good = _valid_file(loader, tmp_path)
  tmp = tmp_path / f".{good.name}.k1ll3d{io.TMP_SUFFIX}"
  shutil.copy(good, tmp)
  with pytest.raises(ValueError, match="temporary file of an interrupted write") as e:
    _loaders()[loader](tmp)
  assert str(tmp) in str(e.value)


@pytest.mark.parametrize(
  "record, msg",
  [
    ({"rows": [0]}, "rows are not the run's metrics rows"),
    ({"rows": [{"epoch": "1", "seed": 0}]}, "rows are not the run's metrics rows"),
    ({"train_s": "soon"}, "train_s 'soon' is not a time in seconds"),
    ({"train_s": -1.0}, "train_s -1.0 is not a time in seconds"),
  ],
)
def test_a_record_resume_cannot_read_is_a_corrupt_checkpoint(tmp_path, record, msg):
  # Well-formed JSON a resume would fail on (TypeError deep in run.train): the checkpoint is
  # refused like a damaged one, and the newest valid one is used instead.
  directory = tmp_path / "checkpoints"
  _save_checkpoint(directory, 1)
  bad = checkpoint.save(directory, 2, make_state(2), record, keep=10)
  with pytest.raises(checkpoint.CheckpointError, match=msg):
    checkpoint.load(bad, make_state(0))
  warnings = []
  _, got, path = checkpoint.load_latest(directory, make_state(0), warnings.append)
  assert path.name == "ckpt_000001.npz" and got["epoch"] == 1 and len(warnings) == 1


@pytest.mark.parametrize("garbage", sorted(GARBAGE))
def test_resume_falls_back_to_the_newest_valid_checkpoint(tmp_path, garbage):
  directory = tmp_path / "checkpoints"
  for epoch in (1, 2, 3):
    _save_checkpoint(directory, epoch)
  newest = directory / "ckpt_000003.npz"
  mangle, msg = GARBAGE[garbage]
  newest.write_bytes(mangle(newest.read_bytes()))
  # A complete copy of epoch 4 under a temporary name, as a kill before the rename leaves it.
  stale = directory / f".ckpt_000004.npz.x{io.TMP_SUFFIX}"
  shutil.copy(_save_checkpoint(tmp_path / "other", 4), stale)
  warnings = []
  state, record, path = checkpoint.load_latest(directory, make_state(0), warnings.append)
  assert path.name == "ckpt_000002.npz" and record["epoch"] == 2
  assert_state_equal(state, make_state(2))
  assert len(warnings) == 2, warnings
  assert str(stale) in warnings[0] and "interrupted write" in warnings[0]
  assert str(newest) in warnings[1] and msg in warnings[1]
  _save_checkpoint(directory, 3)  # the next save removes the stale temporary file
  assert not stale.exists() and not checkpoint.stale_temporaries(directory)
  assert checkpoint.load_latest(directory, make_state(0), warnings.append)[1]["epoch"] == 3


def test_checkpoint_of_another_shape_is_rejected(tmp_path):
  path = _save_checkpoint(tmp_path, 1)
  other = make_state(0)
  other["env_state"]["qpos"] = other["env_state"]["qpos"][:128]
  with pytest.raises(checkpoint.CheckpointError, match=r"env_state.*float32\[512, 512\]"):
    checkpoint.load(path, other)


# ------------------------------------------------------------------------------------ no pickle
class _Touch:
  """Unpickling this runs ``touch MARKER`` through os.system: proof that a loader ran pickle."""

  def __init__(self, marker: pathlib.Path):
    self.marker = str(marker)

  def __reduce__(self):
    return (os.system, (f"touch {self.marker}",))


def _pickle_files(d: pathlib.Path, marker: pathlib.Path) -> dict[str, bytes]:
  """A crafted pickle (binary and text protocol) and an .npz holding a pickled object array."""
  npz = d / "object_array.npz"
  np.savez(npz, obs=np.array([_Touch(marker), 1], dtype=object))
  return {
    "pickle": pickle.dumps(_Touch(marker)),
    "pickle protocol 0": pickle.dumps(_Touch(marker), protocol=0),
    "object array": npz.read_bytes(),
  }


def _every_loader(d: pathlib.Path):
  """(name, suffix, load): every function of the project that reads a file."""
  from regrasp_mjx import evaluation
  from regrasp_mjx.deploy.calibrate import CameraCalibration
  from regrasp_mjx.deploy.run import MarkerSetup
  from regrasp_mjx.deploy.teleop import csv_source

  def latest(p):
    ckpts = d / "checkpoints"
    ckpts.mkdir(exist_ok=True)
    shutil.copy(p, ckpts / "ckpt_000001.npz")
    warnings = []
    found = checkpoint.load_latest(ckpts, make_state(0), warnings.append)
    if found is None:  # load_latest's refusal: a warning naming the file, then nothing
      raise ValueError(warnings[0])
    return found

  return [
    ("checkpoint", ".npz", lambda p: checkpoint.load(p, make_state(0))),
    ("newest checkpoint", ".npz", latest),
    ("demonstrations", ".npz", demos.load),
    ("exported policy", ".npz", np_policy.load_policy),
    ("eval.py policy", ".npz", lambda p: evaluation.load_policy(str(p))),
    ("eval results", ".json", evaluation.load_results),
    ("eval results", ".csv", evaluation.load_results),
    ("camera calibration", ".json", CameraCalibration.load),
    ("marker setup", ".json", MarkerSetup.load),
    ("glove csv", ".csv", csv_source),
  ]


def test_no_loader_runs_pickle(tmp_path):
  marker = tmp_path / "PWNED"
  payloads = _pickle_files(tmp_path, marker)
  refused = []
  for name, suffix, load in _every_loader(tmp_path):
    for kind, data in payloads.items():
      path = tmp_path / f"{name.replace(' ', '_')}_{kind.replace(' ', '_')}{suffix}"
      path.write_bytes(data)
      with pytest.raises(ValueError) as e:
        load(path)
      assert not marker.exists(), f"{name} ran the pickle in {kind}"
      refused.append((name, kind, str(e.value)))
  # Loaders of the project's own formats name the file they refused.
  for name, _, msg in refused:
    if name not in ("marker setup",):  # deploy/run.py's MarkerSetup.load: see the README
      assert str(tmp_path) in msg, (name, msg)
  # The control: each payload is armed, and runs when something does unpickle it.
  for kind, data in payloads.items():
    if kind == "object array":
      with np.load(tmp_path / "object_array.npz", allow_pickle=True) as z:
        z["obs"]
    else:
      pickle.loads(data)
    assert marker.exists(), kind
    marker.unlink()


# ------------------------------------------------------------------------------------ disk full
def test_disk_full_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
  directory = tmp_path / "checkpoints"
  first = _save_checkpoint(directory, 1)
  before = first.read_bytes()

  def no_space(fd):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

  monkeypatch.setattr(os, "fsync", no_space)
  with pytest.raises(OSError, match="No space left on device") as e:
    _save_checkpoint(directory, 2)
  monkeypatch.undo()
  assert e.value.errno == errno.ENOSPC and e.value.filename == str(directory / "ckpt_000002.npz")
  assert sorted(p.name for p in directory.iterdir()) == ["ckpt_000001.npz"]  # no temporary left
  assert first.read_bytes() == before
  assert checkpoint.load_latest(directory, make_state(0))[1]["epoch"] == 1


# --------------------------------------------------------------------------------------- fuzzing
_MAGICS = (b"\x93NUMPY", b"PK\x03\x04", b"PK\x01\x02", b"PK\x05\x06")


def _anchors(data: bytes) -> list[int]:
  """Offsets of the structures a reader parses: npy headers and the zip's records."""
  out = [0]
  for magic in _MAGICS:
    i = data.find(magic)
    while i >= 0:
      out.append(i)
      i = data.find(magic, i + 1)
  return out


def _mutate(data: bytes, ops: list[tuple[int, int, int, int]]) -> bytes:
  """Applies (kind, where, offset, value) edits: flip a bit, set a byte, truncate, insert.

  Most edits land within 160 bytes after a header (``where`` picks one), where a mutation
  reaches the parsers; the rest anywhere (``where`` past the anchors: ``offset`` scaled).
  """
  b = bytearray(data)
  anchors = _anchors(data)
  for kind, where, offset, val in ops:
    if not b:
      break
    if where < len(anchors):
      pos = (anchors[where] + offset % 160) % len(b)
    else:
      pos = offset * len(b) // 2**16 % len(b)
    if kind == 0:
      b[pos] ^= 1 << (val % 8)
    elif kind == 1:
      b[pos] = val
    elif kind == 2:
      del b[pos:]
    else:
      b[pos:pos] = bytes([val]) * (1 + val % 7)
  return bytes(b)


_OPS = st.lists(
  st.tuples(st.integers(0, 3), st.integers(0, 40), st.integers(0, 2**16 - 1), st.integers(0, 255)),
  min_size=1,
  max_size=4,
)
_FUZZ = settings(
  max_examples=200,
  deadline=None,
  suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def _same_policy(a: np_policy.NumpyPolicy, b: np_policy.NumpyPolicy) -> bool:
  obs = np.random.default_rng(0).normal(size=(64, a.obs_dim)) * 30
  return a.metadata == b.metadata and np.array_equal(a.logits(obs), b.logits(obs))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_policy_loader(tmp_path, ops):
  """Mutated policy files: a PolicyFileError, or (a byte no reader uses) the same policy."""
  path = tmp_path / "p.npz"
  path.write_bytes(_mutate(POLICY.read_bytes(), ops))
  try:
    got = np_policy.load_policy(path)
  except np_policy.PolicyFileError as e:
    assert str(path) in str(e)
    return
  assert _same_policy(got, np_policy.load_policy(POLICY))


@_FUZZ
@given(ops=_OPS)
def test_fuzz_demonstrations_loader(tmp_path, ops):
  path = tmp_path / "d.npz"
  path.write_bytes(_mutate(DEMOS.read_bytes(), ops))
  try:
    got = demos.load(path)
  except demos.DemoFileError as e:
    assert str(path) in str(e)
    return
  want = demos.load(DEMOS)
  for f in dataclasses.fields(want):
    a, b = getattr(got, f.name), getattr(want, f.name)
    assert a == b if f.name == "metadata" else np.array_equal(a, b), f.name


_DTYPES = st.sampled_from([np.float32, np.float64, np.int32, np.int64, np.bool_, np.uint8, "<U6"])
_ARRAYS = st.tuples(_DTYPES, st.lists(st.integers(0, 5), max_size=3)).map(
  lambda t: np.full(t[1], "cuboid" if t[0] == "<U6" else 1, dtype=t[0])
)


_DEMO_KEYS = sorted(demos.load(DEMOS).to_arrays())


def _scrambled(a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
  """Random values of ``a``'s dtype and shape (NaN and out-of-range numbers included)."""
  if a.dtype.kind == "U":
    return rng.choice(np.array(["cuboid", "anvil", ""]), size=a.shape)
  if a.dtype.kind == "f":
    return rng.choice(np.array([0.0, -1.0, 3.5, np.nan, np.inf]), size=a.shape).astype(a.dtype)
  return rng.integers(-2, 8, size=a.shape).astype(a.dtype)


@_FUZZ
@given(
  replace=st.dictionaries(st.sampled_from([*_DEMO_KEYS, "extra"]), _ARRAYS, max_size=3),
  drop=st.sets(st.sampled_from(_DEMO_KEYS), max_size=2),
  scramble=st.sets(st.sampled_from(_DEMO_KEYS), max_size=3),
  seed=st.integers(0, 2**32 - 1),
)
def test_fuzz_demonstrations_validator(replace, drop, scramble, seed):
  """Arrays dropped, replaced by random dtypes and shapes, or refilled with random values of
  their own dtype and shape: the validator raises DemoFileError or returns valid Demos."""
  rng = np.random.default_rng(seed)
  arrays = demos.load(DEMOS).to_arrays()
  arrays = {k: _scrambled(v, rng) if k in scramble else v for k, v in arrays.items()}
  arrays = {k: v for k, v in arrays.items() if k not in drop} | replace
  try:
    d = demos.validate(arrays, "fuzzed")
  except demos.DemoFileError as e:
    assert str(e).startswith("fuzzed")
    return
  assert np.isfinite(d.obs).all() and set(np.unique(d.actions)) <= {0, 1, 2}
  assert int(d.episode_lengths.sum()) == d.obs.shape[0]


def test_atheris_fuzz_file_loaders(tmp_path):
  """A bounded coverage-guided fuzz of the policy and demonstrations loaders."""
  pytest.importorskip("atheris")
  script = tmp_path / "fuzz.py"
  script.write_text(
    textwrap.dedent(
      f"""
      import pathlib, sys, zipfile
      import atheris, mujoco, numpy  # imported first: only the project's modules are instrumented
      with atheris.instrument_imports():
        from regrasp_mjx import demos, io
        from regrasp_mjx.deploy import policy
      seeds = [pathlib.Path(p).read_bytes() for p in ({str(POLICY)!r}, {str(DEMOS)!r})]
      path = pathlib.Path({str(tmp_path / "f.npz")!r})
      def one(data):
        # The first byte picks a seed file and whether the rest replaces or patches it.
        if len(data) < 3:
          return
        seed = seeds[data[0] % 2]
        if data[1] % 2:
          pos = int.from_bytes(data[2:6], "little") % len(seed)
          data = seed[:pos] + data[6:] + seed[pos + len(data) - 6:]
        path.write_bytes(data)
        for load in (policy.load_policy, demos.load):
          try:
            load(path)
          except io.FileFormatError:
            pass
      atheris.Setup(sys.argv, one)
      atheris.Fuzz()
      """
    )
  )
  env = {**os.environ, "PYTHONPATH": str(ROOT)}
  res = subprocess.run(
    [sys.executable, str(script), "-max_total_time=2", "-seed=1", "-rss_limit_mb=4096"],
    env=env,
    capture_output=True,
    timeout=120,
    cwd=tmp_path,
  )
  assert res.returncode == 0, res.stderr.decode()[-3000:]


# ------------------------------------------------------------------ run folders
def test_a_run_folder_lock_refuses_a_second_process_and_dies_with_its_holder(tmp_path):
  # The holder is another process (flock is per open file, so one process could test it too,
  # but not that a killed holder leaves no stale lock).
  code = "import sys, time; from regrasp_mjx import io; f = io.lock_folder(sys.argv[1]); "
  code += "print('held', flush=True); time.sleep(60)"
  env = {**os.environ, "PYTHONPATH": str(ROOT)}
  holder = subprocess.Popen(
    [sys.executable, "-c", code, str(tmp_path)], env=env, stdout=subprocess.PIPE, text=True
  )
  try:
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(
      io.FolderBusy, match=rf"run folder .*: in use by another process \(pid {holder.pid}\)"
    ):
      io.lock_folder(tmp_path, "run folder")
  finally:
    holder.kill()
    holder.wait(10)
  io.lock_folder(tmp_path).close()  # SIGKILL released it: no stale lock


def test_new_folder_gives_each_caller_a_folder_of_its_own(tmp_path):
  base = tmp_path / "runs" / "gail_cuboid_20261222-120000"  # two runs started in one second
  got = [io.new_folder(base) for _ in range(3)]
  assert [p.name for p in got] == [base.name, f"{base.name}-2", f"{base.name}-3"]
  assert all(p.is_dir() and not any(p.iterdir()) for p in got)


# ------------------------------------------------------------------ training with NaN physics
def test_fault_rate_is_validated_and_the_c_twin_ignores_it():
  from regrasp_mjx.config import EnvConfig
  from regrasp_mjx.sim import RegraspSim

  for bad in (-0.1, 1.5, float("nan")):
    with pytest.raises(ValueError, match="fault_nan_rate must be in"):
      EnvConfig(fault_nan_rate=bad)
  sim = RegraspSim(EnvConfig(fault_nan_rate=1.0), seed=0)
  for _ in range(5):
    r = sim.step(1)
    assert not r.nonfinite and np.isfinite(r.obs).all()


# Flags of a tiny GAIL run (the shapes of tests/test_training.py) in which 1% of the environments
# per control step get a NaN physics state. One program, compiled once for the module.
FAULT_FLAGS = [
  "--algo",
  "gail",
  "--env.episode-steps",
  "100",
  "--num-envs",
  "32",
  "--unroll-length",
  "8",
  "--updates-per-epoch",
  "16",
  "--checkpoint-every-s",
  "0",
  "--epochs",
  "2",
  "--eval-envs",
  "20",
  "--ppo.num-minibatches",
  "2",
  "--ppo.update-epochs",
  "2",
  "--env.fault-nan-rate",
  "0.01",
]
WALL_CLOCK = ("wall_s", "train_s")


def _train_cli():
  """train.py as a module (it lives at the repository root, outside the package)."""
  spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


def _rows(path: pathlib.Path) -> list[dict[str, str]]:
  with open(path, newline="") as f:
    return list(csv.DictReader(f))


def _template(cfg):
  """The TrainState shapes a checkpoint of ``cfg`` must have."""

  from regrasp_mjx import training

  trainer = training.make_trainer(cfg)
  return training.jit_init(trainer).eval_shape(training.seed_keys(cfg))


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
  """(cfg, run folder, printed output): ``python train.py FAULT_FLAGS`` through train.main."""
  import contextlib
  import io as _io

  import jax

  cli = _train_cli()
  out = tmp_path_factory.mktemp("fault") / "run"
  cache = jax.config.jax_compilation_cache_dir or str(out.parent / "cache")
  printed = _io.StringIO()
  with contextlib.redirect_stdout(printed):
    rc = cli.main([*FAULT_FLAGS, "--out", str(out), "--no-progress", "--cache", cache])
  assert rc == 0, printed.getvalue()
  cfg = cli.build_config(cli.parse(FAULT_FLAGS))
  assert cfg.env.fault_nan_rate == 0.01
  return cfg, out, printed.getvalue()


@pytest.mark.slow
def test_nan_faults_reset_their_environments_and_training_goes_on(fault_run):
  cfg, out, printed = fault_run
  rows = _rows(out / "metrics.csv")
  assert [r["epoch"] for r in rows] == ["0", "1", "2"]
  for r in rows:  # every metric written is finite
    for k, v in r.items():
      assert v == "" or np.isfinite(float(v)), (r["epoch"], k, v)
  # The evaluation's trials meet the faults too (20 trials of up to 100 steps at 1% a step): they
  # are counted, and left out of the final error, where each had added 0 mm.
  assert all(0 < float(r["eval/nonfinite"]) < 1 for r in rows), [r["eval/nonfinite"] for r in rows]
  faults = [float(r["train/nonfinite"]) for r in rows[1:]]
  # 4,096 environment steps per epoch at 1%: about 41 faults each (0 has probability e^-41).
  assert all(10 <= n <= 100 for n in faults), faults
  episodes = np.diff([float(r["episodes"]) for r in rows])  # each fault ended an episode
  assert (episodes >= faults).all(), (episodes, faults)
  assert f"non-finite physics states: {sum(faults):,.0f}" in printed
  assert "eval success" in printed and "run folder:" in printed
  # The run ends with every environment reset to a finite state, and a usable policy.
  ts, record, _ = checkpoint.load_latest(out / "checkpoints", _template(cfg))
  assert record["epoch"] == 2
  data = ts.env_state.pipeline_state.data
  assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
  assert np.isfinite(ts.env_state.obs).all()
  pol = np_policy.load_policy(out / "policy.npz")
  assert np.isfinite(pol.probs(np.zeros((8, pol.obs_dim)))).all()


@pytest.mark.slow
def test_same_seed_gives_bit_identical_metrics(fault_run, tmp_path):
  """A second run of the same configuration (through run.train, not the command line)."""
  from regrasp_mjx import run

  cfg, out, _ = fault_run
  run.train(cfg, tmp_path, progress=False, log=lambda *_: None)
  assert json.loads((tmp_path / "config.json").read_text()) == json.loads(
    (out / "config.json").read_text()
  )
  a, b = _rows(out / "metrics.csv"), _rows(tmp_path / "metrics.csv")
  assert [r["wall_s"] for r in a] != [r["wall_s"] for r in b]  # really two runs

  def strip(rows):
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in rows]

  assert strip(a) == strip(b)
  assert (out / "policy.npz").read_bytes() == (tmp_path / "policy.npz").read_bytes()


@pytest.mark.slow
def test_disk_full_during_a_checkpoint_stops_the_run(fault_run, tmp_path, monkeypatch):
  """A copy of the run resumes for a third epoch; ENOSPC from fsync while that epoch's
  checkpoint is written stops the run with one clear error, and epoch 2's stays intact."""
  from regrasp_mjx import run

  cfg, out, _ = fault_run
  folder = tmp_path / "run"
  shutil.copytree(out, folder)
  ckpt2 = folder / "checkpoints" / "ckpt_000002.npz"
  before = ckpt2.read_bytes()
  real_fsync = os.fsync
  reached = []

  def fsync(fd):
    if ".ckpt_000003.npz." in os.readlink(f"/proc/self/fd/{fd}"):
      reached.append(fd)  # epoch 3 was trained and evaluated: the resumed run went on
      raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return real_fsync(fd)

  monkeypatch.setattr(os, "fsync", fsync)
  logged = []
  with pytest.raises(run.TrainingError) as e:
    run.train(dataclasses.replace(cfg, epochs=3), folder, resume=True, log=logged.append)
  monkeypatch.undo()
  assert f"resumed from {ckpt2} at epoch 2" in logged and reached
  msg = str(e.value)
  assert "\n" not in msg and "No space left on device" in msg
  assert str(folder / "checkpoints" / "ckpt_000003.npz") in msg
  assert sorted(p.name for p in ckpt2.parent.iterdir()) == ["ckpt_000001.npz", "ckpt_000002.npz"]
  assert ckpt2.read_bytes() == before
  assert checkpoint.load(ckpt2, _template(cfg))[1]["epoch"] == 2


@pytest.mark.slow
def test_run_folder_loaders_refuse_pickles(fault_run, tmp_path):
  """A pickle planted as the newest checkpoint or as config.json of a real run folder."""
  from regrasp_mjx import evaluation, run

  _, out, _ = fault_run
  marker = tmp_path / "PWNED"
  folder = tmp_path / "run"
  shutil.copytree(out, folder)
  planted = folder / "checkpoints" / "ckpt_000009.npz"
  planted.write_bytes(pickle.dumps(_Touch(marker)))
  path = run.load_run_state(folder).path  # warns about ckpt_000009 and falls back
  assert path.name == "ckpt_000002.npz"
  with pytest.raises(ValueError, match="a pickle, refused"):
    evaluation.load_policy(str(planted))
  (folder / "config.json").write_bytes(pickle.dumps(_Touch(marker)))
  with pytest.raises(ValueError):
    run.load_run_state(folder)
  assert not marker.exists()
