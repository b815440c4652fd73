"""The environment batch sharded over 4 (host CPU) devices trains like one device.

Each run is a subprocess because the device count is fixed when jax starts
(XLA_FLAGS=--xla_force_host_platform_device_count=4). Same config, same seed, same total batch:
metrics agree within float tolerance (the batch means are reduced across devices in another
order). The configuration is test_training's two-seed GAIL run (``configs.tiny``), and the
one-device process runs under the suite's own XLA_FLAGS and cache, so its programs are the ones
that test compiles: one compilation for both (cold, 2-core CPU: 105 s here plus 68 s in that
test's fixture with a configuration of its own, 122 s plus 24 s shared, 2026-12-17; 139 s plus
26 s on a slower machine the next day).
"""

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


def _start(tmp_path, n_devices):
  # conftest set the suite's XLA_FLAGS (cmdline.xla_flags); JAX's cache keys hash them.
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  if n_devices > 1:
    env["XLA_FLAGS"] = (
      f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n_devices}"
    )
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


def test_four_devices_match_one(tmp_path):
  # Both runs at once: each is mostly compilation, which a second core speeds up.
  procs = [_start(tmp_path, 1), _start(tmp_path, 4)]
  one, four = (_result(p) for p in procs)
  assert one["devices"] == 1 and four["devices"] == 4
  assert len(one["rows"]) == len(four["rows"]) == 4  # seeds 0 and 1, epochs 0 and 1
  for a, b in zip(one["rows"], four["rows"], strict=True):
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
