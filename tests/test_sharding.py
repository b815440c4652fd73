"""The environment batch sharded over 4 (host CPU) devices trains like one device.

The 4-device run is a subprocess because the device count is fixed when jax starts
(XLA_FLAGS=--xla_force_host_platform_device_count=4). Same config, same seed, same total batch:
metrics agree within float tolerance (the batch means are reduced across devices in another
order). The one-device run is the suite's shared two-seed GAIL run (conftest.gail_two_seeds,
``configs.tiny``), computed in this process while the subprocess compiles, so the comparison
costs one compilation beyond what test_training needs anyway (cold, 2-core CPU: 124-161 s for
this test when it ran both sides as subprocesses, 2026-12-22, and test_training's own run
27-70 s more, its programs then loaded from the cache; 135 and 147 s for both in one, clean
clones the same day).
"""

import csv
import json
import os
import pathlib
import subprocess
import sys

import pytest
from conftest import CACHE

SCRIPT = """
import json, pathlib, sys, jax
sys.path.insert(0, sys.argv[3])  # tests/: configs.tiny
from configs import tiny
from regrasp_mjx import cmdline, run
cmdline.use_compilation_cache(pathlib.Path(sys.argv[2]))  # conftest.CACHE
cfg = tiny("gail", seeds=2, epochs=1)
run.train(cfg, sys.argv[1], progress=False, log=lambda *_: None)
import csv
rows = list(csv.DictReader(open(sys.argv[1] + "/metrics.csv")))
print(json.dumps({"devices": len(jax.devices()), "rows": rows}))
"""


def _start(tmp_path, n_devices=4):
  # conftest set the suite's XLA_FLAGS (cmdline.xla_flags); JAX's cache keys hash them.
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  force = f"--xla_force_host_platform_device_count={n_devices}"
  env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {force}"
  out = tmp_path / f"run{n_devices}"
  tests = pathlib.Path(__file__).parent
  return subprocess.Popen(
    [sys.executable, "-c", SCRIPT, str(out), str(CACHE), str(tests)],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env=env,
  )


def _result(proc):
  out, err = proc.communicate(timeout=900)
  assert proc.returncode == 0, err[-2000:]
  return json.loads(out.strip().splitlines()[-1])


def test_four_devices_match_one(tmp_path, request):
  # The subprocess compiles the sharded programs while this process makes the one-device run
  # (each is mostly compilation, which a second core speeds up).
  proc = _start(tmp_path)
  try:
    out, _, _ = request.getfixturevalue("gail_two_seeds")
  except BaseException:
    proc.kill()
    proc.communicate()
    raise
  four = _result(proc)
  assert four["devices"] == 4
  with open(out / "metrics.csv", newline="") as f:  # 3 epochs there, 1 here: the same programs
    one = [r for r in csv.DictReader(f) if int(r["epoch"]) <= 1]
  assert len(one) == len(four["rows"]) == 4  # seeds 0 and 1, epochs 0 and 1
  for a, b in zip(one, four["rows"], strict=True):
    assert (a["seed"], a["epoch"]) == (b["seed"], b["epoch"])
    for k in ("env_steps", "episodes", "train/success_rate", "eval/success"):
      if a[k] or b[k]:
        assert float(a[k]) == pytest.approx(float(b[k]), abs=1e-6), (a["seed"], a["epoch"], k)
    for k in ("disc/d_policy", "ppo/loss", "reward/env"):
      if a[k] or b[k]:
        assert float(a[k]) == pytest.approx(float(b[k]), rel=1e-3, abs=1e-4), (
          a["seed"],
          a["epoch"],
          k,
        )


def test_an_environment_count_the_devices_cannot_split_is_refused(tmp_path):
  # 6 environments over 4 devices: jax's sharding error had named neither --num-envs nor what
  # it needs, after config.json was written (so the same --out was then refused as not empty).
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
  out = tmp_path / "run"
  train = pathlib.Path(__file__).resolve().parent.parent / "train.py"
  argv = [sys.executable, str(train), "--num-envs", "6", "--ppo.num-minibatches", "2"]
  r = subprocess.run(
    [*argv, "--out", str(out), "--no-progress"], env=env, capture_output=True, text=True
  )
  assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
  assert r.stderr.strip() == (
    "error: num_envs 6 is not divisible by the 4 local devices the environments are sharded over"
  )
  assert not out.exists() or not any(out.iterdir())
