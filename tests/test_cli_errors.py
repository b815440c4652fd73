"""Every command given bad input fails fast: exit status 2, one ``error: ...`` line, no traceback.

Each command of the project (``train.py``, ``eval.py``, ``python -m regrasp_mjx.export``,
``regrasp_mjx.demos``, ``regrasp_mjx.deploy.calibrate|run|simrobot|teleop``; the bench scripts
are exempt) gets a missing file, a directory where a file belongs (or a file where a folder
belongs), out-of-range numbers and unknown names. All are real subprocesses, run concurrently,
and must fail before anything is compiled: the whole table takes seconds, not minutes.
"""

import json
import os
import pathlib
import pickle
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

from regrasp_mjx import io

ROOT = pathlib.Path(__file__).resolve().parent.parent
POLICY = ROOT / "policies" / "gail_cuboid.npz"


def _first_line_only(err: str) -> list[str]:
  return [line for line in err.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
  """A folder with one of each kind of bad input, and the valid files the commands also need."""
  from regrasp_mjx.deploy.calibrate import CameraCalibration
  from regrasp_mjx.deploy.run import MarkerSetup
  from regrasp_mjx.deploy.synthetic import HandScene

  d = tmp_path_factory.mktemp("cli")
  (d / "folder").mkdir()
  (d / "text.txt").write_text("not what any command reads\n")
  (d / "pickle.npz").write_bytes(pickle.dumps({"a": 1}))
  (d / "truncated.npz").write_bytes(POLICY.read_bytes()[:300])
  K = [[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]
  CameraCalibration(np.array(K), np.zeros(5), (640, 480)).save(d / "camera.json")
  MarkerSetup.from_scene(HandScene()).save(d / "marker.json")
  marker = json.loads((d / "marker.json").read_text())
  for name, field, value in [
    ("marker_str_size", "marker_size_mm", "50"),
    ("marker_null_size", "marker_size_mm", None),
    ("marker_null_id", "marker_id", None),
    ("marker_id_60", "marker_id", 60),
  ]:
    (d / f"{name}.json").write_text(json.dumps({**marker, field: value}))
  (d / "frames").mkdir()  # 320x240 frames: the calibration is for 640x480
  cv2.imwrite(str(d / "frames" / "0.png"), np.zeros((240, 320), np.uint8))
  (d / "run").mkdir()
  (d / "run" / "config.json").write_bytes(pickle.dumps({"algo": "gail"}))
  # Valid policy files the controller cannot run: an observation it does not measure, actions
  # in another order.
  arrays = io.load_npz(POLICY)
  meta = json.loads(arrays["metadata"].tobytes())
  for name, change in [
    ("odd_obs", {"obs_names": ["object_height_mm", *meta["obs_names"][1:]]}),
    ("swapped_actions", {"actions": [meta["actions"][i] for i in (0, 2, 1)]}),
  ]:
    text = json.dumps({**meta, **change}).encode()
    io.atomic_save_npz(d / f"{name}.npz", {**arrays, "metadata": np.frombuffer(text, np.uint8)})
  # Metadata Python's json refuses with other errors than JSONDecodeError.
  for name, extra in [("deep", "[" * 100_000 + "]" * 100_000), ("bigint", "1" * 5000)]:
    text = (json.dumps(meta)[:-1] + f', "extra": {extra}}}').encode()
    io.atomic_save_npz(d / f"{name}.npz", {**arrays, "metadata": np.frombuffer(text, np.uint8)})
  return d


def _cases(d: pathlib.Path) -> list[tuple[list[str], str | tuple[str, ...]]]:
  """(command line, the text or texts the one error line must contain)."""
  missing = str(d / "missing.npz")
  folder, text = str(d / "folder"), str(d / "text.txt")
  under = f"{text}/sub"  # a path below a file: no command can create it
  below = (under, "text.txt is a file, so nothing can be made under it")
  train = [sys.executable, str(ROOT / "train.py")]
  ev = [sys.executable, str(ROOT / "eval.py")]
  export = [sys.executable, "-m", "regrasp_mjx.export"]
  demos = [sys.executable, "-m", "regrasp_mjx.demos"]
  calib = [sys.executable, "-m", "regrasp_mjx.deploy.calibrate"]
  deploy = [sys.executable, "-m", "regrasp_mjx.deploy.run"]
  ok_deploy = [
    "--policy",
    str(POLICY),
    "--robot",
    "127.0.0.1:9",
    "--camera",
    "udp:127.0.0.1:9",
    "--calibration",
    str(d / "camera.json"),
    "--marker",
    str(d / "marker.json"),
  ]

  def deploy_with(**kw):
    argv = list(ok_deploy)
    for k, v in kw.items():
      flag = "--" + k.replace("_", "-")
      if flag in argv:
        argv[argv.index(flag) + 1] = v
      else:
        argv += [flag, v]
    return deploy + argv

  no_marker = ok_deploy[: ok_deploy.index("--marker")] + ["--camera", folder]
  sim = [sys.executable, "-m", "regrasp_mjx.deploy.simrobot", "--duration-s", "0.5"]
  fit_slide = [sys.executable, "-m", "regrasp_mjx.deploy.slide"]
  teleop = [sys.executable, "-m", "regrasp_mjx.deploy.teleop"]
  glove = teleop + ["glove", "--robot", "127.0.0.1:9", "--duration-s", "0.5"]
  keyboard = teleop + ["keyboard", "--robot", "127.0.0.1:9", "--duration-s", "0.5"]
  record = teleop + ["record", "--out", str(d / "t.npz"), "--timeout-s", "0.5"]
  # Fail without a network: .invalid never resolves (RFC 2606), and 10.255.255.1 is no address
  # of this host, so binding it fails at once (EADDRNOTAVAIL).
  nohost, unbindable = "nosuchhost.invalid", "10.255.255.1"
  cannot_bind = "cannot bind (Cannot assign requested address)"
  marker_size = ("marker_size_mm must be a finite number > 0 (mm)",)
  return [
    # train.py (test_training covers --num-envs -4, --object anvil, --demos missing.npz, ...)
    (train + ["--demos", folder], (folder, "is a directory")),
    (train + ["--out", text], (text, "is a file, not a folder")),
    (train + ["--out", under], below),
    (train + ["--cache", under], below),
    (train + ["--resume", str(d / "run")], "run/config.json: not a valid run config"),
    (train + ["--env.fault-nan-rate", "2"], "fault_nan_rate must be in [0, 1], got 2.0"),
    (train + ["--friction", "0.5", "0.1"], "--friction 0.5 0.1: friction_range must satisfy"),
    (train + ["--mass", "0", "9"], "--mass 0 9: mass_range_g must satisfy 0 < lo <= hi"),
    (train + ["--env.friction-range", "0", "1"], "--env.friction-range: friction_range must"),
    (
      train + ["--friction", "0.1", "0.2", "--env.friction-range", "0.1", "0.3"],
      "--friction and --env.friction-range set the same field; give one",
    ),
    (
      train + ["--eval-envs", "100000000", "--out", str(d / "big")],  # 4 kB each: 370 GiB
      ("the environments' states alone: 3", "GiB free; use fewer environments (--num-envs 64"),
    ),
    (train + ["--algo", "dqn"], "invalid choice: 'dqn'"),
    (train + ["--xla-autotune", "always"], "invalid choice: 'always'"),
    (train + ["--frobnicate"], "unrecognized arguments: --frobnicate"),
    # eval.py (test_eval covers unknown objects, bad masses and missing paths; each process
    # imports jax before it checks a policy, so the list is short)
    (ev + [str(d / "truncated.npz")], "truncated.npz: not a readable .npz"),
    (ev + [str(d / "pickle.npz")], "pickle.npz: a pickle, refused"),
    (ev + [str(POLICY), "--out", text], (text, "is a file, not a folder")),
    (ev + [str(d / "odd_obs.npz")], "observes ['object_height_mm', 'object_pos_mm'"),
    (ev + [str(d / "swapped_actions.npz")], "chooses among ['hold', '-0.01 rad', '+0.01 rad']"),
    (ev + [str(POLICY), "--cache", under], below),
    (ev + ["--frobnicate"], "unrecognized arguments: --frobnicate"),
    # python -m regrasp_mjx.export
    (export + [missing, "--out", str(d / "p.npz")], "no such run folder or checkpoint"),
    (export + [folder, "--out", str(d / "p.npz")], "no config.json"),
    (export + [folder, "--out", str(d / "p.npz"), "--seed-index", "-1"], "--seed-index -1"),
    (export + [folder, "--out", folder], (folder, "is a directory")),
    (export + [folder, "--out", f"{under}.npz"], below),
    (export + [str(d / "run"), "--out", str(d / "p.npz")], "run/config.json: not a valid run"),
    (export + [str(POLICY), "--out", str(d / "p.npz")], "not a checkpoint in a run folder"),
    (export + [folder], "the following arguments are required: --out"),
    # python -m regrasp_mjx.demos record|validate
    (demos + ["validate", folder], (folder, "is a directory")),
    (demos + ["record", "--friction", "-1", "--out", str(d / "x.npz")], "--friction -1.0: fric"),
    (demos + ["record", "--mass-g", "0", "--out", str(d / "x.npz")], "--mass-g 0.0: mass_range"),
    (demos + ["record", "--object", "anvil", "--out", str(d / "x.npz")], "unknown object"),
    (demos + ["record", "--out", folder], (folder, "is a directory")),
    (demos + ["record", "--out", f"{under}.npz"], below),
    (demos + ["replay"], "invalid choice: 'replay'"),
    # python -m regrasp_mjx.deploy.calibrate (test_calibrate covers missing files, bad boards)
    (calib + [folder], (folder, "holds no images")),  # a folder is fine, an empty one not
    (calib + [text, "--square-mm", "-3"], "square size must be a positive number"),
    (calib + [text, "--frobnicate"], "unrecognized arguments: --frobnicate"),
    (calib + [text, "--out", folder], (folder, "is a directory, expected a calibration .json")),
    (calib + [text, "--out", f"{under}.json"], below),
    # python -m regrasp_mjx.deploy.run
    (deploy_with(policy=missing), (missing, "no such file")),
    (deploy_with(policy=folder), (folder, "is a directory")),
    (deploy_with(calibration=folder), (folder, "Is a directory")),
    (deploy_with(marker=missing), (missing, "No such file")),
    (deploy_with(marker=str(d / "pickle.npz")), ("pickle.npz", "not a text JSON file")),
    (deploy_with(log=folder), (folder, "is a directory")),
    (deploy_with(summary=folder), (folder, "is a directory")),
    (deploy_with(log=f"{under}.csv"), below),
    (deploy_with(camera=missing), (missing, "no such file")),
    (
      deploy_with(camera=str(d / "frames")),
      ("(0.png): 320x240 frames, but the calibration is for 640x480", "frames"),
    ),
    (
      deploy_with(policy=str(d / "odd_obs.npz")),
      "odd_obs.npz: the policy observes ['object_height_mm'], which the controller cannot provide",
    ),
    (
      deploy_with(policy=str(d / "swapped_actions.npz")),
      "swapped_actions.npz: the policy's actions are ['hold', '-0.01 rad', '+0.01 rad'], the "
      "controller's ['hold', '+0.01 rad', '-0.01 rad']",
    ),
    (deploy_with(policy=str(d / "deep.npz")), "deep.npz: metadata: not valid JSON (maximum"),
    (deploy_with(policy=str(d / "bigint.npz")), "bigint.npz: metadata: not valid JSON (Exceeds"),
    (deploy_with(goals="5000"), "--goals must be finite"),
    (deploy_with(goals="a,b"), ("--goals expects comma-separated numbers in mm", "got 'a,b'")),
    (deploy_with(trials="-1"), "--trials must be in [1, 1,000,000], got -1"),
    (deploy_with(trials="1000000000000"), "--trials must be in [1, 1,000,000], got 1000000000000"),
    (
      deploy_with(bind=unbindable),
      f"--bind {unbindable}: cannot bind (Cannot assign requested address)",
    ),
    (deploy_with(seed="-1"), "--seed must be an integer in [0, "),
    (deploy_with(realtime_factor="0"), "realtime factor"),
    (deploy_with(camera_fps="nan"), "--camera-fps must be finite and > 0, got nan"),
    (deploy + no_marker, "needs --marker: without it the marker setup is the simulated robot's"),
    (deploy_with(marker=str(d / "marker_str_size.json")), marker_size + ("got '50'",)),
    (deploy_with(marker=str(d / "marker_null_size.json")), marker_size + ("got None",)),
    (
      deploy_with(marker=str(d / "marker_null_id.json")),
      "marker_null_id.json: marker_id must be an integer >= 0, got None",
    ),
    (
      deploy_with(marker=str(d / "marker_id_60.json")),
      "marker_id_60.json: marker_id must be in [0, 49] (the ArUco dictionary's ids), got 60",
    ),
    *[
      (
        deploy_with(clock_offset_s=v),
        f"--clock-offset-s: expected a finite number of seconds or 'auto', got '{v}'",
      )
      for v in ("inf", "nan", "foo")
    ],
    (
      deploy_with(return_timeout_s="nan"),
      "--return-timeout-s: return_timeout_s must be finite and >= 0, got nan",
    ),
    (deploy_with(grip_lead_s="nan"), "--grip-lead-s: grip_lead_s must be finite and >= 0, got nan"),
    (deploy_with(readout_s="inf"), "--readout-s: readout_s must be finite and >= 0, got inf"),
    (
      deploy_with(grip_lead_gain="0.5"),
      "--grip-lead-gain: grip_lead_gain needs a first lead, grip_lead_s > 0",
    ),
    (
      deploy_with(grip_lead_s="2", grip_lead_gain="0.5"),
      "--grip-lead-s: grip_lead_s must be in 0.02-1.5 s to be learnt",
    ),
    (
      deploy_with(slide_friction="2"),
      "--slide-friction: slide_friction must be in [0, 1.2] or None, got 2.0",
    ),
    (
      deploy_with(slide_noise_mm="0"),
      "--slide-noise-mm: slide_noise_mm must be finite and > 0, got 0.0",
    ),
    (
      deploy_with(slide_ratio_max="0.5"),
      "--slide-ratio-max: slide_ratio_max must be a finite number in [1, 3], got 0.5",
    ),
    (
      deploy_with(slide_ratio="1.5"),
      "--slide-ratio: slide_ratio must be a finite number in [1, slide_ratio_max 1], got 1.5",
    ),
    (deploy_with(i_limit="-1"), "--i-limit: i_limit_rad must be finite and >= 0, got -1.0"),
    (deploy_with(robot=nohost + ":5"), f"--robot {nohost}:5: cannot resolve host '{nohost}'"),
    (deploy_with(robot="nocolon"), "--robot: expected HOST:PORT, got 'nocolon'"),
    (deploy_with(camera=f"udp:{nohost}:9"), f"--camera {nohost}:9: cannot resolve host"),
    (deploy_with(frobnicate="1"), "unrecognized arguments: --frobnicate"),
    # python -m regrasp_mjx.deploy.slide
    (fit_slide + ["/nonexistent.csv"], "/nonexistent.csv: cannot read it as a CSV log"),
    (fit_slide + [__file__], "not a controller's --log CSV (no column"),
    (fit_slide + ["--noise-mm", "0", __file__], "--noise-mm must be finite and > 0, got 0.0"),
    (fit_slide + ["--ratio-max", "5", __file__], "--ratio-max must be in [1, 3], got 5.0"),
    # python -m regrasp_mjx.deploy.simrobot
    (sim + ["--object", "anvil"], "unknown object 'anvil'"),
    (sim + ["--port", "99999"], "--port must be in [0, 65535], got 99999"),
    (sim + ["--frame-loss", "2"], "--frame-loss must be a probability in [0, 1], got 2.0"),
    (sim + ["--seed", "-1"], "--seed must be an integer in [0, 2**63), got -1"),
    (sim + ["--friction", "x,y"], "--friction expects LO,HI or one number, got 'x,y'"),
    (sim + ["--trial-log", folder], (folder, "is a directory")),
    (sim + ["--write-setup", text], (text, "is a file")),
    (sim + ["--trial-log", f"{under}.csv"], below),
    (sim + ["--friction", "2,1"], "--friction 2,1: friction_range must satisfy 0 < lo <= hi <= 2"),
    (sim + ["--friction", "nan"], "--friction nan: friction_range must satisfy"),
    (sim + ["--mass-g", "-5"], "--mass-g -5: mass_range_g must satisfy 0 < lo <= hi <= 5000 g"),
    (sim + ["--grip-latency-s", "-1"], "--grip-latency-s -1.0: grip_latency_s must be a finite"),
    (
      sim + ["--static-friction-ratio", "0.5"],
      "--static-friction-ratio must be in [1, 3] (static over sliding), got 0.5",
    ),
    (sim + ["--wrist-offset-rad", "1"], "--wrist-offset-rad must be in [-0.2, 0.2], got 1.0"),
    (sim + ["--reference-marker", "7"], "--reference-marker must be an ArUco id in [0, 49] other"),
    (sim + ["--reference-marker", "50"], "other than the object's 7, got 50"),
    # tan(0.88 rad) = 1.21: the object would not slide at the wrist's limit
    (sim + ["--friction", "1.3"], "--friction 1.3: the highest static friction, 1.3 (friction"),
    (
      sim + ["--friction", "0.5", "--static-friction-ratio", "3"],
      "--friction 0.5 --static-friction-ratio 3: the highest static friction, 1.5 (friction_",
    ),
    (sim + ["--noise-sigma", "nan"], "--noise-sigma must be a finite number >= 0, got nan"),
    (sim + ["--camera-fps", "inf"], "--camera-fps must be a finite number > 0, got inf"),
    (sim + ["--exposure-ms", "nan"], "--exposure-ms must be a finite number >= 0, got nan"),
    (
      sim + ["--exposure-ms", "40"],
      "--exposure-ms must be shorter than the frame period 33.3 ms (--camera-fps 30.0), got 40.0",
    ),
    (sim + ["--readout-ms", "-1"], "--readout-ms must be a finite number >= 0, got -1.0"),
    (
      sim + ["--readout-ms", "50"],
      "--readout-ms must be shorter than the frame period 33.3 ms (--camera-fps 30.0), got 50.0",
    ),
    (sim + ["--duration-s", "nan"], "--duration-s must be a finite number >= 0"),
    (sim + ["--host", unbindable], (f"--host {unbindable} --port 0", cannot_bind)),
    (sim + ["--host", nohost], f"--host {nohost}: cannot resolve host '{nohost}'"),
    (sim + ["--trial-log", str(d / "t.csv"), "--host", unbindable], cannot_bind),
    (sim + ["--frobnicate"], "unrecognized arguments: --frobnicate"),
    # python -m regrasp_mjx.deploy.teleop glove|keyboard|record
    (glove + ["--source", f"csv:{missing}"], (missing, "No such file")),
    (glove + ["--source", f"csv:{folder}"], (folder, "Is a directory")),
    (glove + ["--source", f"csv:{d / 'pickle.npz'}"], "pickle.npz: not a text CSV file"),
    (glove + ["--amplitude-rad", "5"], "amplitude <= 0.88"),
    (teleop + ["record", "--out", folder, "--timeout-s", "0.5"], (folder, "is a directory")),
    (teleop + ["record", "--out", f"{under}.npz", "--timeout-s", "0.5"], below),
    (teleop + ["record", "--out", str(d / "t.npz"), "--object", "anvil"], "unknown object"),
    (record + ["--port", "99999"], "--port must be in [0, 65535], got 99999"),
    (record + ["--host", unbindable], (f"--host {unbindable} --port 0", cannot_bind)),
    (record + ["--host", nohost], f"--host {nohost}: cannot resolve host '{nohost}'"),
    (record + ["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (glove + ["--robot", f"{nohost}:5"], f"--robot {nohost}:5: cannot resolve host '{nohost}'"),
    (glove + ["--rate-hz", "inf"], "--rate-hz must be finite and > 0, got inf"),
    (glove + ["--duration-s", "nan"], "--duration-s must be finite and >= 0"),
    (keyboard + ["--step-rad", "nan"], "--step-rad must be finite and in (0, 0.88] rad, got nan"),
    (teleop + ["mouse"], "invalid choice: 'mouse'"),
  ]


def _run(argv: list[str]) -> subprocess.CompletedProcess:
  env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
  try:
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=90)
  except subprocess.TimeoutExpired as e:
    return subprocess.CompletedProcess(argv, -9, e.stdout or "", f"timed out: {e.stderr}")


def test_every_command_rejects_bad_input_in_one_line(files):
  cases = _cases(files)
  with ThreadPoolExecutor(3) as pool:
    results = list(pool.map(_run, [argv for argv, _ in cases]))
  failures = []
  for (argv, want), r in zip(cases, results, strict=True):
    lines = _first_line_only(r.stderr)
    ok = (
      r.returncode == 2
      and "Traceback" not in r.stderr
      and len(lines) == 1
      and lines[0].startswith("error: ")
      and all(w in lines[0] for w in ((want,) if isinstance(want, str) else want))
    )
    if not ok:
      cmd = " ".join(a.replace(str(files), "D") for a in argv[1:])
      failures.append(f"{cmd}\n  -> rc {r.returncode}, want {want!r}, stderr: {r.stderr[-800:]}")
  assert not failures, f"{len(failures)} of {len(cases)} failed:\n" + "\n".join(failures)
  # A refused command leaves nothing behind: simrobot's --trial-log t.csv (refused at the bind),
  # teleop record's --out t.npz and train.py's --out big (refused for memory) are never made.
  assert not any((files / name).exists() for name in ("t.csv", "t.npz", "big"))


def test_a_mistyped_mujoco_gl_is_one_line_not_mujocos_traceback():
  # MuJoCo refuses an unknown MUJOCO_GL from its import, before any command's own checks.
  env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT), "MUJOCO_GL": "bogus"}
  commands = [
    [sys.executable, str(ROOT / "train.py"), "--epochs", "1"],
    [sys.executable, str(ROOT / "eval.py")],
    [sys.executable, "-m", "regrasp_mjx.deploy.simrobot", "--duration-s", "0.1"],
  ]
  want = "error: MUJOCO_GL='bogus' is no rendering backend MuJoCo knows; expected egl, osmesa"
  for argv in commands:
    r = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith(want), (argv, r.stderr)
    assert len(r.stderr.splitlines()) == 1, r.stderr
  # The robot side's controller never imports MuJoCo: its MUJOCO_GL is not judged.
  r = subprocess.run(
    [sys.executable, "-m", "regrasp_mjx.deploy.run", "--help"],
    env=env,
    capture_output=True,
    text=True,
    timeout=60,
  )
  assert r.returncode == 0 and "--policy" in r.stdout, r.stderr
  # A program that imports the package is not stopped (MuJoCo, imported later, says it itself).
  r = subprocess.run(
    [sys.executable, "-c", "import regrasp_mjx; print(regrasp_mjx.mujoco_gl_error() is None)"],
    env=env,
    capture_output=True,
    text=True,
    timeout=60,
  )
  assert r.returncode == 0 and r.stdout == "False\n", r.stderr


def test_importing_the_trainers_prints_nothing():
  # mujoco-mjx prints two lines on stdout about its optional Warp backend when imported without
  # it; regrasp_mjx.mjx_import, imported first by every module that imports MJX or Brax, drops
  # them, so a command's output starts with its own lines.
  code = "import regrasp_mjx.run, regrasp_mjx.brax_adapter, regrasp_mjx.evaluation, brax.envs"
  env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
  r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
  assert r.returncode == 0, r.stderr
  assert r.stdout == ""


def test_xla_flags_keep_the_users_flags():
  from regrasp_mjx import cmdline

  env = {}
  assert cmdline.xla_flags(env) == " ".join(cmdline.CPU_FLAGS + cmdline.FAST_COMPILE_FLAGS)
  assert cmdline.cpu_flags_set(env)
  env = {}
  assert cmdline.xla_flags(env, gpu_compile=False) == " ".join(cmdline.CPU_FLAGS)
  # A flag the user set keeps the user's value; the others are added; nothing is repeated.
  env = {
    "XLA_FLAGS": "--xla_gpu_autotune_level=4 --xla_cpu_experimental_ynn_fusion_type=+reduce "
    "--xla_force_host_platform_device_count=2"
  }
  cmdline.xla_flags(env)
  cmdline.xla_flags(env)
  assert env["XLA_FLAGS"].split() == [
    "--xla_gpu_autotune_level=4",
    "--xla_cpu_experimental_ynn_fusion_type=+reduce",
    "--xla_force_host_platform_device_count=2",
    "--xla_gpu_enable_triton_gemm=false",
  ]
  assert not cmdline.cpu_flags_set(env)


def test_xla_autotune_auto_turns_on_for_large_long_runs():
  """``--xla-autotune`` defaults to auto: XLA's autotuning from ``AUTOTUNE_MIN_BATCH``
  environments (seeds x num_envs) in runs of ``AUTOTUNE_MIN_ENV_STEPS`` (per algorithm; BC never);
  a bare flag is on."""
  import train
  from regrasp_mjx import cmdline

  n = cmdline.AUTOTUNE_MIN_BATCH
  for algo, steps in cmdline.AUTOTUNE_MIN_ENV_STEPS.items():
    assert cmdline.autotune("auto", n, steps, algo)
    assert not cmdline.autotune("auto", n - 1, 10 * steps, algo)
    assert not cmdline.autotune("auto", 10 * n, steps - 1, algo)
  assert not cmdline.autotune("auto", 10 * n, 10**12, "bc")
  assert not cmdline.autotune("auto", 10 * n, 10**12, "ppo", target=True)
  assert cmdline.autotune("on", n, 10**12, "ppo", target=True)
  assert cmdline.autotune("on", 1, 0, "bc") and not cmdline.autotune("off", 10 * n, 10**12, "ppo")
  with pytest.raises(ValueError, match="expected one of auto, on, off"):
    cmdline.autotune("yes", n, 10**12, "ppo")
  assert train.parse([]).xla_autotune == "auto"
  assert train.parse(["--xla-autotune"]).xla_autotune == "on"
  assert train.parse(["--xla-autotune", "off", "--algo", "ppo"]).xla_autotune == "off"

  def tuned(*argv):
    args = train.parse(["--preset", "gpu", *argv])
    return train.xla_autotune(args.xla_autotune, train.build_config(args))

  # The gpu preset: 4,096 environments x 60 epochs of 262,144 env steps.
  assert not tuned() and not tuned("--num-envs", "65536", "--epochs", "4")
  assert tuned("--seeds", "4") and tuned("--num-envs", "16384", "--algo", "ppo")
  assert not tuned("--num-envs", "16384", "--epochs", "30")  # GAIL: 31M env steps
  assert tuned("--num-envs", "16384", "--epochs", "30", "--algo", "ppo")
  assert not tuned("--num-envs", "16384", "--target-success", "0.95")


def test_xla_flags_leave_a_running_backend_alone(monkeypatch):
  # Here jax already computed: the flags could not apply, and would only change cache keys.
  import jax

  from regrasp_mjx import cmdline

  jax.numpy.zeros(1).block_until_ready()
  monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=4")
  assert cmdline.xla_flags() == "--xla_gpu_autotune_level=4"
  assert os.environ["XLA_FLAGS"] == "--xla_gpu_autotune_level=4"


def test_xla_flags_are_known_to_this_xla_and_the_cpu_flag_acts():
  # XLA aborts a process whose XLA_FLAGS name a flag it does not know (a renamed one, say).
  # The CPU flag must also still do what it is there for: the compiled program of a small
  # per-environment reduction holds a YNNPACK fusion under XLA's defaults and none with it.
  from regrasp_mjx import cmdline

  code = (
    "import jax, jax.numpy as jnp\n"
    "f = jax.jit(lambda a, b: (a * b[..., None]).sum(1))\n"
    "x = f.lower(jnp.ones((256, 14, 3)), jnp.ones((256, 14))).compile()\n"
    "print(jnp.arange(3).sum(), x.as_text().count('__ynn_fusion'))\n"
  )

  def ynn_fusions(flags):
    env = {**os.environ, "XLA_FLAGS": " ".join(flags), "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-500:]
    total, fusions = r.stdout.split()
    assert total == "3"
    return int(fusions)

  assert ynn_fusions(cmdline.CPU_FLAGS + cmdline.FAST_COMPILE_FLAGS) == 0
  assert ynn_fusions(()) > 0


def test_wait_backend_returns_the_devices_or_raises_the_threads_error():
  # cmdline.start_backend starts jax's backends in a thread while the commands import;
  # wait_backend must hand back a failed start's error, not the backends jax kept before it.
  code = (
    "import jax\n"
    "from regrasp_mjx import cmdline\n"
    "cmdline.start_backend()\n"
    "cmdline._BACKEND_START['thread'].join()\n"
    "kept = cmdline._BACKEND_START.get('error')\n"
    "try:\n"
    "  print('devices', cmdline.wait_backend())\n"
    "except RuntimeError as e:\n"
    "  print('raised the kept error' if e is kept else 'raised another', str(e).split()[4])\n"
    "print('thread left', cmdline._BACKEND_START)\n"
  )

  def run(platforms):
    env = {**os.environ, "JAX_PLATFORMS": platforms}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-800:]
    return r.stdout.splitlines()

  with ThreadPoolExecutor(2) as pool:
    good, bad = pool.map(run, ["cpu", "nonexistent_platform"])
  assert good[0].startswith("devices [CpuDevice(id=0)"), good
  assert bad[0].startswith("raised the kept error") and "nonexistent_platform" in bad[0], bad
  assert good[1] == bad[1] == "thread left {}"


def test_help_gives_each_presets_value():
  """A flag's help ends with what each preset sets it to (per algorithm where that differs),
  read from the presets themselves, and argparse's "(default: None)" of an unset flag is gone."""
  import contextlib
  import io

  import train
  from regrasp_mjx import cli
  from regrasp_mjx.config import TrainConfig

  assert cli.preset_values("top", "num_envs") == (
    f"(cpu: {TrainConfig.cpu().num_envs}, gpu: {TrainConfig.gpu().num_envs}, "
    f"paper: {TrainConfig.paper().num_envs})"
  )
  gpu_ppo = TrainConfig.gpu(algo="ppo").ppo.learning_rate
  assert f"gpu: 0.0003 (ppo: {gpu_ppo:g})" in cli.preset_values("ppo", "learning_rate")
  assert cli.preset_values("env", "object") == "(every preset: cuboid)"
  assert cli.preset_values("env", "friction_range").startswith("(cpu: None, gpu: 0.1 0.5,")
  out = io.StringIO()
  with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
    train.parse(["--help"])
  text = " ".join(out.getvalue().split())
  assert "(default: None)" not in text and "(default: False)" not in text
  assert "(default: cpu)" in text and "(every preset: 150)" in text


def test_check_output_names_what_blocks_a_path(tmp_path):
  """Outputs are checked before any work, and the check creates nothing."""
  from regrasp_mjx import cmdline

  (tmp_path / "f.txt").write_text("x")
  cmdline.check_output(tmp_path / "new" / "deeper", "--out")  # missing folders are made later
  cmdline.check_output(tmp_path / "new" / "p.npz", "--out", "a policy .npz")
  cmdline.check_output(tmp_path, "--out")  # an existing folder
  assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]
  for path, expected, want in [
    (tmp_path / "f.txt", "", "f.txt: is a file, not a folder"),
    (tmp_path, "a policy .npz", "is a directory, expected a policy .npz path"),
    (tmp_path / "f.txt" / "a" / "p.npz", "a policy .npz", "f.txt is a file, so nothing can"),
  ]:
    with pytest.raises(ValueError, match=want):
      cmdline.check_output(path, "--out", expected)
  if os.geteuid() != 0:  # root may write anywhere
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    with pytest.raises(ValueError, match="locked is not writable"):
      cmdline.check_output(locked / "run", "--out")
