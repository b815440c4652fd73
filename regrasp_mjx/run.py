"""The thin host loop around the compiled epochs: logging, evaluation, checkpoints, export.

A run folder holds ``config.json``, ``metrics.csv`` (one row per epoch and seed), TensorBoard
event files (``tb/``, where tensorboardX is installed), ``curves.png`` (success rate and return
against environment steps and wall-clock time, as the paper's Fig. 6 a-c), ``checkpoints/`` and
the final numpy policies ``policy.npz`` (seed 0) and ``policy_seed<i>.npz``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import pathlib
import re
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import numpy as np

from regrasp_mjx import checkpoint, cmdline, io, training
from regrasp_mjx.config import EVAL_SEED_OFFSET, TrainConfig

CSV_FIELDS = (
  "epoch",
  "seed",
  "env_steps",
  "episodes",
  "wall_s",
  "train_s",
  "train/success_rate",
  "train/drop_rate",
  "eval/success",
  "eval/drop",
  "eval/final_error_mm",
  "eval/nonfinite",
  "train/nonfinite",
  "disc/d_expert",
  "disc/d_policy",
  "disc/loss",
  "ppo/loss",
  "ppo/entropy",
  "ppo/approx_kl",
  "ppo/value_loss",
  "ppo/grad_norm",
  "reward/env",
  "reward/gail",
  "bc/loss",
)
# Quantities whose non-finite value stops the run (a diverged update).
GUARDED = ("ppo/loss", "ppo/grad_norm", "disc/loss", "disc/grad_norm", "bc/loss", "bc/grad_norm")


_COMPILED: dict = {}
"""Compiled (epoch, evaluate) programs of this process, by configuration and state layout."""


class TrainingError(RuntimeError):
  """Training cannot go on (non-finite loss or gradient); the message names step and quantity."""


@dataclasses.dataclass
class RunResult:
  run_dir: pathlib.Path
  eval_success: list[float]
  epochs: int
  env_steps: float
  compile_s: float
  """Seconds from the start of compiling until the epoch and the evaluation had both compiled
  (0 where this process had compiled them already)."""
  train_s: float
  """Seconds in the compiled epochs (results on the host), a resumed run's earlier ones too."""
  wall_s: float
  time_to_target_s: float | None
  steps_to_target: float | None
  eval_s: float = 0.0
  """Seconds in the evaluations, the epoch-0 one included (on a GPU it can overlap the end of
  ``compile_s``: it starts as soon as the evaluation's program has compiled)."""
  host_s: float = 0.0
  """Seconds of the host loop's own work: logging, checkpoints, the plot and the export."""
  setup_s: float = 0.0
  """Seconds from the call to the start of compiling: the backend's start, the model's build
  and transfer, the state's trace and the run folder (and a checkpoint's load on resume); and
  the time the fresh state, made while the programs compile, took beyond them."""
  backend_s: float = 0.0
  """The part of ``setup_s`` spent starting jax's backend (on a GPU: the CUDA context), or
  waiting for it: train.py starts it during its imports (``cmdline.start_jax``), so this is
  what they did not hide."""
  overlap_s: float = 0.0
  """The part of the epoch-0 evaluation that ran while the epoch was still compiling, so counted
  in both ``compile_s`` and ``eval_s``: the timed parts less this add up to ``wall_s`` (less the
  untimed gaps)."""
  resumed_train_s: float = 0.0
  """The part of ``train_s`` trained before a resume (by earlier processes)."""


def tree_bytes(tree) -> int:
  """Bytes of a pytree's arrays (or shape structs)."""
  return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def states_bytes(template, cfg: TrainConfig) -> int:
  """Bytes of a run's states alone, over all devices: the training state ``template`` and the
  evaluation's environment states (as many bytes an environment as training's)."""
  per_env = tree_bytes(template.env_state) / (cfg.seeds * cfg.num_envs)
  return int(tree_bytes(template) + per_env * cfg.seeds * cfg.eval_envs)


def free_device_bytes() -> int | None:
  """Bytes one device can still allocate: a GPU's allocator limit less what it holds; on the
  CPU the host's available memory shared by its devices. None where unknown."""
  dev = jax.local_devices()[0]
  if dev.platform == "cpu":
    free = cmdline.available_memory()
    return None if free is None else free // jax.local_device_count()
  stats = getattr(dev, "memory_stats", lambda: None)() or {}
  if "bytes_limit" not in stats:
    return None
  return stats["bytes_limit"] - stats.get("bytes_in_use", 0)


def program_bytes(compiled, resident: int) -> int | None:
  """What a compiled program needs on a device while it runs, by XLA's account: ``resident``
  bytes held anyway (the training state, which holds its arguments), its outputs less those
  written over a donated argument, and its temporaries. None where XLA does not say."""
  try:
    m = compiled.memory_analysis()
    return resident + m.output_size_in_bytes - m.alias_size_in_bytes + m.temp_size_in_bytes
  except (AttributeError, NotImplementedError, TypeError, jax.errors.JaxRuntimeError):
    return None


def check_fits(need: int | None, free: int | None, what: str, cfg: TrainConfig) -> None:
  """Refuses, naming the flags that size it, a run whose ``what`` needs more than ``free``
  bytes of a device's memory: it would end in XLA's out-of-memory error (a GPU) or the
  kernel's out-of-memory kill (the CPU) after compiling, with nothing said."""
  if need is None or free is None or need <= free:
    return
  per_device = " per device" if jax.local_device_count() > 1 else ""
  raise ValueError(
    f"{what}: {need / 2**30:.2f} GiB of {_memory()}{per_device} needed, {free / 2**30:.2f} GiB "
    f"free; {_fewer_environments(cfg)}"
  )


def _memory() -> str:
  return f"{jax.devices()[0].platform.upper()} memory"


def _fewer_environments(cfg: TrainConfig) -> str:
  """The advice of every out-of-memory error: the flags that size a run, with their values."""
  return (
    f"use fewer environments (--num-envs {cfg.num_envs}, --eval-envs {cfg.eval_envs}, "
    f"--seeds {cfg.seeds})"
  )


def out_of_memory(e: Exception, what: str, cfg: TrainConfig) -> ValueError | None:
  """XLA's RESOURCE_EXHAUSTED as a one-line ValueError naming the flags that size the run
  (None for any other error)."""
  text = str(e)
  if "RESOURCE_EXHAUSTED" not in text:
    return None
  found = re.search(r"Out of memory while trying to allocate [\d.]+ ?\w+", text)
  why = found.group(0) if found else text.splitlines()[0]
  return ValueError(f"{what}: out of {_memory()} ({why}); {_fewer_environments(cfg)}")


def compile_fns(trainer: training.Trainer, state, meanwhile=None, free=None):
  """AOT-compiles epoch (donating its state) and evaluate for ``state``'s shapes (arrays or
  shape structs), placed as ``training.shard_batch`` places a state.

  The two programs are lowered in turn, each compiled as soon as it is lowered: XLA compiles
  outside the GIL and each program holds a full physics step, so with cores to spare the
  evaluation's tracing and both compilations overlap. ``meanwhile(wait_evaluate)``, if given, is
  called once both are compiling, with a function that waits for the evaluation's program and
  returns it: ``train`` makes its fresh state then (a small program of its own) and evaluates the
  untrained policy as soon as the evaluation has compiled, while the epoch may still be compiling
  (on a GPU without autotuning the evaluation compiles first; on the 2-core CPU the epoch does,
  so there nothing changes).
  ``free``: a device's free bytes; each program is checked against it (``check_fits``) before
  it runs. Returns (epoch, evaluate, what ``meanwhile`` returned, seconds until both had
  compiled).
  """
  # Fields that only steer the host loop do not change the programs: runs that differ only in
  # them (a resumed run, a longer one) reuse what this process already compiled.
  host_only = dict(
    epochs=1, max_episodes=0, target_success=0.0, eval_every=1, checkpoint_every_s=0.0, seed=0
  )
  spec = jax.tree.map(
    lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh),
    state,
    training.batch_shardings(state),
  )
  key = (
    json.dumps(dataclasses.replace(trainer.cfg, **host_only).to_dict(), sort_keys=True),
    str(jax.tree.map(lambda x: (x.shape, str(x.dtype), str(x.sharding)), spec)),
  )
  t0 = time.perf_counter()
  extra = None
  if key in _COMPILED:
    epoch, evaluate = _COMPILED[key]
    return epoch, evaluate, meanwhile and meanwhile(lambda: evaluate), 0.0
  keys = jax.ShapeDtypeStruct((trainer.cfg.seeds, 2), np.uint32)
  cfg = trainer.cfg
  done = []  # when each program finished compiling (perf_counter)

  resident = tree_bytes(state) // jax.local_device_count()

  def compile_timed(lowered, what):
    try:
      out = lowered.compile()
    except jax.errors.JaxRuntimeError as e:  # XLA's autotuner runs kernels on the batch's buffers
      raise out_of_memory(e, f"compiling {what}", cfg) or e from None
    check_fits(program_bytes(out, resident), free, what, cfg)  # XLA's analysis: part of it
    done.append(time.perf_counter())
    return out

  with ThreadPoolExecutor(2) as pool:
    # The epoch compiles while the evaluation is traced (tracing holds the GIL, XLA does not).
    epoch_fn = training.over_seeds(trainer.epoch, cfg.seeds, cfg.num_envs)
    epoch = pool.submit(compile_timed, jax.jit(epoch_fn, donate_argnums=0).lower(spec), "an epoch")
    evaluate_fn = training.over_seeds(trainer.evaluate, cfg.seeds, cfg.eval_envs)
    evaluate = pool.submit(compile_timed, jax.jit(evaluate_fn).lower(spec, keys), "an evaluation")
    if meanwhile is not None:
      extra = meanwhile(evaluate.result)
    epoch, evaluate = epoch.result(), evaluate.result()
  _COMPILED[key] = (epoch, evaluate)
  return epoch, evaluate, extra, max(done) - t0


class RunState(NamedTuple):
  """A run's saved state, as ``load_run_state`` finds it."""

  cfg: TrainConfig
  state: Any
  """The training state, [seeds, ...]."""
  path: pathlib.Path
  """The checkpoint it came from."""
  record: dict
  """The checkpoint's record: epoch, train_s, rows, config (and trained_on and demos, since
  2026-12-22)."""
  demos: dict | None
  """The demonstrations the run learns from (``DemosSource.to_dict``), None for PPO."""


def load_run_state(source: str | pathlib.Path) -> RunState:
  """A run's state from a run folder (newest valid checkpoint) or a checkpoint file."""
  source = pathlib.Path(source).resolve()  # a bare ckpt_N.npz has its run two folders up
  if not source.exists():
    raise ValueError(f"{source}: no such run folder or checkpoint")
  run_dir = source if source.is_dir() else source.parent.parent
  cfg_path = run_dir / "config.json"
  if not cfg_path.is_file():
    if source.is_dir():
      raise ValueError(f"{run_dir}: no config.json; not a regrasp_mjx run folder")
    raise ValueError(
      f"{source}: not a checkpoint in a run folder (no {cfg_path}); expected a run folder or "
      "RUN/checkpoints/ckpt_N.npz (an exported policy .npz is already the end product)"
    )
  cfg = TrainConfig.load(cfg_path)
  trainer = training.make_trainer(cfg)
  template = training.jit_init(trainer).eval_shape(training.seed_keys(cfg))
  if source.is_dir():
    found = checkpoint.load_latest(run_dir / "checkpoints", template)
    if found is None:
      raise ValueError(f"{run_dir}: no valid checkpoint in {run_dir / 'checkpoints'}")
    ts, record, path = found
  else:
    ts, record = checkpoint.load(source, template)
    path = source
  demos = trainer.demos.to_dict() if trainer.demos is not None else None
  return RunState(cfg, ts, path, record, demos)


def _scalar_rows(epoch: int, metrics: dict[str, np.ndarray], seeds: int, extra: dict) -> list[dict]:
  rows = []
  for s in range(seeds):
    row = {"epoch": epoch, "seed": s, **extra}
    for k in CSV_FIELDS:
      if k in metrics:
        row[k] = float(np.asarray(metrics[k])[s])
    rows.append(row)
  return rows


def _check_resume(record: dict, cfg: TrainConfig, trainer, path: pathlib.Path) -> None:
  """ValueError when resuming from ``path`` would not continue the same run: fewer epochs asked
  for than it has trained, or other demonstrations than it trained on (checkpoints since
  2026-12-22 name theirs)."""
  if record["epoch"] > cfg.epochs:
    raise ValueError(f"--epochs {cfg.epochs}: {path} has trained {record['epoch']} epochs already")
  saved = record.get("demos")
  if saved and trainer.demos is not None and saved.get("sha256") != trainer.demos.sha256:
    raise ValueError(
      f"demonstrations {trainer.demos.path} (SHA-256 {trainer.demos.sha256[:12]}...) are not the "
      f"ones {path} trained on ({saved.get('path')}, {str(saved.get('sha256'))[:12]}...); a "
      "resume would not continue the same run"
    )


def policy_metadata(
  epochs: int, eval_success: float, trained_on: dict | None, demos: dict | None
) -> dict:
  """What an exported policy records of its run besides its config (``export_policy``'s
  ``extra``), whether the run exports it or ``python -m regrasp_mjx.export`` does from a
  checkpoint: epochs trained, the seed's last evaluation, the machine that trained it and the
  demonstrations it learnt from (when known)."""
  meta = {"epochs": epochs, "eval_success": eval_success}
  if trained_on is not None:
    meta["trained_on"] = trained_on
  if demos is not None:
    meta["demos"] = demos
  return meta


def _stopped(rows: list[dict], cfg: TrainConfig, epoch: int) -> str:
  """Why a run whose newest checkpoint is at ``epoch`` had stopped there before its last epoch
  (max_episodes or target_success reached), "" when it had not."""
  last = [r for r in rows if r["epoch"] == epoch]
  if not last:
    return ""
  if cfg.max_episodes and min(r.get("episodes", 0.0) for r in last) >= cfg.max_episodes:
    return f"max_episodes {cfg.max_episodes}"
  evals = [r.get("eval/success", math.nan) for r in last]
  if cfg.target_success and not any(map(math.isnan, evals)):
    if float(np.mean(evals)) >= cfg.target_success:
      return f"target_success {cfg.target_success}"
  return ""


def last_evals(rows: list[dict], seeds: int) -> list[float]:
  """Each seed's latest evaluation success in ``rows`` (NaN where it has none)."""
  last = [math.nan] * seeds
  for r in rows:  # oldest first
    if not math.isnan(r.get("eval/success", math.nan)):
      last[r["seed"]] = float(r["eval/success"])
  return last


def _plot(run_dir: pathlib.Path, rows: list[dict]) -> None:
  import io as _io

  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  seeds = sorted({r["seed"] for r in rows})
  # BC does not act while it learns (env_steps stay 0): its curves run over epochs.
  x_key, x_label = (
    ("env_steps", "environment steps") if any(r["env_steps"] for r in rows) else ("epoch", "epoch")
  )
  fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
  for s in seeds:
    rs = [r for r in rows if r["seed"] == s]
    steps = [r[x_key] for r in rs]
    wall = [r["train_s"] for r in rs]
    ev = [r.get("eval/success", math.nan) for r in rs]
    tr = [r.get("train/success_rate", math.nan) for r in rs]
    ret = [r.get("reward/env", math.nan) for r in rs]
    axes[0].plot(steps, ev, "o-", label=f"eval, seed {s}")
    axes[0].plot(steps, tr, "--", alpha=0.6, label=f"train, seed {s}")
    axes[1].plot(wall, ev, "o-", label=f"seed {s}")
    axes[2].plot(steps, ret, label=f"seed {s}")
  axes[0].set(xlabel=x_label, ylabel="success rate", ylim=(-0.02, 1.02))
  axes[1].set(
    xlabel="wall-clock s (training, after compilation)", ylabel="eval success", ylim=(-0.02, 1.02)
  )
  axes[2].set(xlabel=x_label, ylabel="mean env reward per step")
  axes[0].legend(fontsize=7)
  fig.suptitle(run_dir.name)
  fig.tight_layout()
  buf = _io.BytesIO()
  fig.savefig(buf, dpi=110, format="png")
  plt.close(fig)
  io.atomic_write_bytes(run_dir / "curves.png", buf.getvalue())


def _trained_on() -> dict:
  """The machine and versions a policy was trained with: its weights repeat bit for bit only on
  the same CPU model (or GPU) and versions (README, "The paper's preset")."""
  return {
    "backend": jax.default_backend(),
    "device": jax.devices()[0].device_kind,
    "devices": jax.device_count(),
    "cpu": cmdline.cpu_description(),
    **cmdline.package_versions(("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy")),
  }


def train(
  cfg: TrainConfig,
  out_dir: str | pathlib.Path,
  resume: bool = False,
  progress: bool = True,
  log=print,
  made_folder: bool = False,
) -> RunResult:
  """Trains ``cfg`` into ``out_dir`` (resuming its newest valid checkpoint when ``resume``).

  The run folder is locked (``io.lock_folder``) from before its checkpoints are read to the
  return: a second process in the same folder (two ``--resume``, one ``--out`` given twice)
  is refused, where it would have interleaved checkpoints and logs with the first's.
  ``made_folder``: the caller made ``out_dir`` empty for this run (train.py's default folder),
  so a run refused or stopped before it saved anything removes it, as one it made itself."""
  run_dir = pathlib.Path(out_dir)
  remove_folder = made_folder or not run_dir.exists()
  held, made = [], []  # the lock's file; what this process wrote before its first checkpoint
  try:
    return _train(cfg, run_dir, resume, progress, log, held, made)
  except BaseException as e:
    # A new run refused or stopped (Ctrl-C too) before it saved anything leaves nothing.
    if (held and made) or (made_folder and not held):
      _remove_unstarted(run_dir, made, remove_folder)
    if isinstance(e, jax.errors.JaxRuntimeError) and (oom := out_of_memory(e, "training", cfg)):
      raise oom from None  # while it ran (compile_fns names its programs' own)
    raise
  finally:
    for f in held:
      f.close()


def _remove_unstarted(run_dir: pathlib.Path, made: list[pathlib.Path], remove_folder: bool):
  """Removes what a new run wrote before it saved anything (its config.json), with its lock
  and the folder it made, where nothing else is there: a run refused after its folder was made
  (its program out of memory, say) leaves nothing behind, and the next one can take the name."""
  others = {p.name for p in run_dir.iterdir()} - {p.name for p in made} - {io.LOCK_NAME}
  if others:
    return
  for p in [*made, run_dir / io.LOCK_NAME]:
    p.unlink(missing_ok=True)
  if remove_folder:
    run_dir.rmdir()


def _train(cfg, run_dir, resume, progress, log, held, made) -> RunResult:
  wall0 = time.perf_counter()
  preload = cmdline.preload("tensorboardX", "matplotlib.pyplot", "tqdm")
  cmdline.wait_backend()  # the backend's start (or what train.py's imports left of it), timed apart
  backend_s = time.perf_counter() - wall0
  ckpt_dir = run_dir / "checkpoints"
  n_dev = jax.local_device_count()
  if n_dev > 1 and cfg.num_envs % n_dev:  # before the run folder: nothing is left behind
    raise ValueError(
      f"num_envs {cfg.num_envs} is not divisible by the {n_dev} local devices the environments "
      "are sharded over"
    )
  trainer = training.make_trainer(cfg)  # validates the demonstrations before any compilation
  if trainer.demos is not None and trainer.demos.env_differences:
    log(
      f"warning: demonstrations {trainer.demos.path} were recorded in another environment: "
      + ", ".join(trainer.demos.env_differences)
    )
  init = training.jit_init(trainer)
  template = init.eval_shape(training.seed_keys(cfg))  # traced once, for init's call too
  # Before anything is made: the states alone (training's and the evaluation's environments);
  # each compiled program is checked against the same figure by XLA's own account.
  free = free_device_bytes()
  check_fits(states_bytes(template, cfg) // n_dev, free, "the environments' states alone", cfg)
  run_dir.mkdir(parents=True, exist_ok=True)
  held.append(io.lock_folder(run_dir, "run folder"))
  if not resume and (run_dir / "config.json").exists():  # train.py checks earlier, a race later
    raise ValueError(f"run folder {run_dir} holds a run already; resume it or use another folder")
  start_epoch, rows, train_s = 0, [], 0.0
  found = (
    checkpoint.load_latest(ckpt_dir, template, warn=lambda m: log(f"warning: {m}"))
    if resume
    else None
  )
  if found is not None:
    ts, record, path = found
    _check_resume(record, cfg, trainer, path)  # before config.json changes
  io.atomic_write_json(run_dir / "config.json", cfg.to_dict())
  if not resume:
    made.append(run_dir / "config.json")  # removed again if the run fails before it saves
  end_epoch = cfg.epochs  # this process trains start_epoch..end_epoch - 1
  if found is not None:
    start_epoch, train_s = int(record["epoch"]), float(record.get("train_s", 0.0))
    rows = [r for r in record.get("rows", []) if r["epoch"] <= start_epoch]
    log(f"resumed from {path} at epoch {start_epoch}")
    stopped = _stopped(rows, cfg, start_epoch)
    if stopped:  # a finished run resumed: nothing to train, the policy is exported again
      end_epoch = start_epoch
      log(f"the run had stopped at epoch {start_epoch} ({stopped} reached); nothing to train")
  elif resume:
    # Set aside what did not load, or the new run's checkpoints (lower epochs) would be the ones
    # save() prunes, and the next --resume would start from scratch again.
    aside = checkpoint.set_aside(ckpt_dir)
    moved = (
      f"; its {len(aside)} unloadable checkpoint(s) moved to {aside[0].parent}" if aside else ""
    )
    log(f"no valid checkpoint in {ckpt_dir}{moved}; starting from scratch")
  resumed_train_s = train_s
  # A fresh state (a small program of its own: 3 s of compiling on an H200) is made while the
  # programs compile for the template's shapes, and the untrained policy is evaluated (epoch 0,
  # so every curve starts where learning started) as soon as the evaluation has compiled.
  eval_key = jax.random.PRNGKey(cfg.seed + EVAL_SEED_OFFSET)
  t0 = time.perf_counter()
  setup_s = t0 - wall0
  eval_s, evaluated_at, overlap_s = 0.0, None, 0.0
  if found is None:

    def fresh_and_evaluated(wait_evaluate):
      ts = jax.block_until_ready(training.shard_batch(init(training.seed_keys(cfg))))
      evaluate = wait_evaluate()
      t1 = time.perf_counter()
      em = jax.device_get(evaluate(ts, jax.random.split(eval_key, cfg.seeds)))
      return ts, em, time.perf_counter() - t1, time.perf_counter()

    epoch_fn, evaluate, (ts, em, eval_s, evaluated_at), compile_s = compile_fns(
      trainer, template, fresh_and_evaluated, free
    )
    # The evaluation ran from evaluated_at - eval_s; the compiling ended at t0 + compile_s.
    overlap_s = max(0.0, min(evaluated_at, t0 + compile_s) - (evaluated_at - eval_s))
    # The fresh state (made while the programs compile) ready only after them, on a loaded
    # machine: set-up time, which no other part counts.
    setup_s += max(0.0, (evaluated_at - eval_s) - (t0 + compile_s))
  else:  # a resumed run; one with nothing left to train compiles nothing
    nothing = (None, None, None, 0.0)
    todo = start_epoch < end_epoch
    epoch_fn, evaluate, _, compile_s = (
      compile_fns(trainer, template, free=free) if todo else nothing
    )
    ts = training.shard_batch(ts)
  if epoch_fn is not None:
    log(
      f"compiled in {compile_s:.1f} s ({jax.devices()[0].device_kind}, "
      f"{len(jax.devices())} device(s))"
    )
  if evaluated_at is not None:
    rows = _scalar_rows(
      0,
      {**em, "env_steps": np.zeros(cfg.seeds)},
      cfg.seeds,
      {"wall_s": round(evaluated_at - wall0, 3), "train_s": 0.0, "env_steps": 0.0, "episodes": 0.0},
    )

  host0 = time.perf_counter()
  preload.join()
  tb = None
  try:
    from tensorboardX import SummaryWriter

    tb = SummaryWriter(str(run_dir / "tb"))
  except ImportError:
    pass

  bar = None
  if progress:
    from tqdm import tqdm

    bar = tqdm(
      total=cfg.epochs,
      initial=start_epoch,
      desc=f"{cfg.algo} {cfg.env.object}",
      unit="epoch",
      file=sys.stderr,
      dynamic_ncols=True,
    )
  last_eval = last_evals(rows, cfg.seeds)  # a resumed run's, from its checkpoint's rows
  # In each checkpoint, for a policy exported from it later (policy_metadata).
  trained_on = _trained_on()
  demos = trainer.demos.to_dict() if trainer.demos is not None else None
  host_s = time.perf_counter() - host0
  last_save = time.perf_counter()
  time_to_target = steps_to_target = None
  done = start_epoch  # epochs trained, this process's and before
  try:
    for epoch in range(start_epoch, end_epoch):
      t0 = time.perf_counter()
      ts, m = epoch_fn(ts)
      m = jax.device_get(m)
      train_s += time.perf_counter() - t0
      for k in GUARDED:
        if k in m and not np.isfinite(m[k]).all():
          raise TrainingError(
            f"non-finite {k} at epoch {epoch} (update {int(np.asarray(ts.updates).max())}); "
            + _kept(ckpt_dir, cfg.checkpoint_every_s)
          )
      done = epoch + 1
      # A stop on max_episodes evaluates too: the result and the export name this policy's.
      out_of_episodes = bool(cfg.max_episodes and float(np.min(m["episodes"])) >= cfg.max_episodes)
      evaluated = out_of_episodes or done % cfg.eval_every == 0 or done == cfg.epochs
      if evaluated:
        t0 = time.perf_counter()
        em = jax.device_get(evaluate(ts, jax.random.split(eval_key, cfg.seeds)))
        eval_s += time.perf_counter() - t0
        m.update(em)
        last_eval = [float(x) for x in em["eval/success"]]
      t0 = time.perf_counter()
      new_rows = _scalar_rows(
        epoch + 1,
        m,
        cfg.seeds,
        {
          "wall_s": round(time.perf_counter() - wall0, 3),
          "train_s": round(train_s, 3),
          "env_steps": 0.0,
          "episodes": 0.0,
        },
      )
      for s, r in enumerate(new_rows):
        r["env_steps"] = float(np.asarray(m["env_steps"])[s])
        r["episodes"] = float(np.asarray(m["episodes"])[s])
      rows.extend(new_rows)
      if tb is not None:
        # BC does not act while it learns: its scalars go by epoch, not by its 0 env steps.
        step = done if cfg.algo == "bc" else int(np.asarray(m["env_steps"]).mean())
        for k, v in m.items():
          tb.add_scalar(k, float(np.mean(v)), step)
      mean_eval = float(np.mean(last_eval))
      reached = evaluated and bool(cfg.target_success) and mean_eval >= cfg.target_success
      if time_to_target is None and reached:
        time_to_target, steps_to_target = train_s, float(np.mean(m["env_steps"]))
      stop = reached or out_of_episodes
      if stop or done == cfg.epochs or time.perf_counter() - last_save >= cfg.checkpoint_every_s:
        try:
          record = {"train_s": train_s, "rows": rows, "config": cfg.to_dict()}
          record["trained_on"] = trained_on
          if demos is not None:
            record["demos"] = demos
          checkpoint.save(ckpt_dir, epoch + 1, ts, record)
        except OSError as e:  # disk full, I/O error: the previous checkpoint is intact
          raise TrainingError(
            f"cannot write checkpoint {e.filename or ckpt_dir}: {e.strerror or e}; "
            + _kept(ckpt_dir, cfg.checkpoint_every_s)
          ) from e
        last_save = time.perf_counter()
      _write_csv(run_dir / "metrics.csv", rows)
      if bar is not None:
        post = {"eval": f"{mean_eval:.2f}", "steps": f"{float(np.mean(m['env_steps'])):.3g}"}
        if "train/success_rate" in m:
          post["train"] = f"{float(np.mean(m['train/success_rate'])):.2f}"
        bar.set_postfix(post)
        bar.update(1)
      host_s += time.perf_counter() - t0
      if stop:
        break
  finally:
    if bar is not None:
      bar.close()
    if tb is not None:
      tb.close()
  t0 = time.perf_counter()
  _write_csv(run_dir / "metrics.csv", rows)
  if rows:
    _plot(run_dir, rows)
  from regrasp_mjx.export import export_policy

  host = jax.device_get(ts)
  for s in range(cfg.seeds):
    one = jax.tree.map(lambda x, s=s: x[s], host)
    extra = policy_metadata(done, last_eval[s], trained_on, demos)
    export_policy(run_dir / f"policy_seed{s}.npz", cfg, one.policy_params, one.normalizer, s, extra)
    if s == 0:
      export_policy(run_dir / "policy.npz", cfg, one.policy_params, one.normalizer, s, extra)
  return RunResult(
    run_dir=run_dir,
    eval_success=last_eval,
    epochs=done,
    env_steps=float(np.mean(np.asarray(host.env_steps))),
    compile_s=compile_s,
    train_s=train_s,
    wall_s=time.perf_counter() - wall0,
    time_to_target_s=time_to_target,
    steps_to_target=steps_to_target,
    eval_s=eval_s,
    host_s=host_s + time.perf_counter() - t0,
    setup_s=setup_s,
    backend_s=backend_s,
    overlap_s=overlap_s,
    resumed_train_s=resumed_train_s,
  )


def _kept(ckpt_dir: pathlib.Path, every_s: float) -> str:
  """What a run stopped by an error leaves to resume from (the message had named a checkpoint
  folder that a run stopped within its first ``checkpoint_every_s`` never made)."""
  if checkpoint.list_checkpoints(ckpt_dir):
    return f"the last good checkpoint is kept in {ckpt_dir}"
  return f"no checkpoint had been saved yet (one every {every_s:g} s: --checkpoint-every-s)"


def _write_csv(path: pathlib.Path, rows: list[dict[str, Any]]) -> None:
  import io as _io

  buf = _io.StringIO()
  w = csv.DictWriter(buf, fieldnames=list(CSV_FIELDS), extrasaction="ignore")
  w.writeheader()
  for r in rows:
    w.writerow({k: r.get(k, "") for k in CSV_FIELDS})
  io.atomic_write_bytes(path, buf.getvalue().encode())
