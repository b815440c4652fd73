"""Checkpoints that resume exactly, without pickle: a TrainState flattened into one ``.npz``.

Every leaf of the state (parameters, optimizer states, normalizer statistics, the batched
environment state, the PRNG key, step counters) is stored under its pytree path, next to a JSON
record (format version, epoch, config). Files are written atomically (temporary file, fsync,
rename), so a kill leaves the previous checkpoint intact; loading checks every name, shape and
dtype against the state the configuration builds, and a corrupt file is reported and skipped in
favour of the newest valid one.
"""

from __future__ import annotations

import math
import pathlib
import re
import sys
from typing import Any

import jax
import numpy as np

from regrasp_mjx import io

FORMAT_VERSION = 1
_NAME = re.compile(r"^ckpt_(\d{6})\.npz$")


class CheckpointError(io.FileFormatError):
  """A checkpoint that cannot be used; the message names the file and the problem."""


def _flatten(state) -> dict[str, np.ndarray]:
  leaves, _ = jax.tree_util.tree_flatten_with_path(state)
  return {"state" + jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}


def save(
  directory: str | pathlib.Path, epoch: int, state, record: dict[str, Any], keep: int = 3
) -> pathlib.Path:
  """Writes ``ckpt_<epoch>.npz`` atomically and removes all but the newest ``keep``."""
  directory = pathlib.Path(directory)
  arrays = _flatten(jax.device_get(state))
  arrays["__record__"] = io.json_to_array(
    {**record, "epoch": epoch, "format_version": FORMAT_VERSION}
  )
  path = io.atomic_save_npz(directory / f"ckpt_{epoch:06d}.npz", arrays)
  for old in list_checkpoints(directory)[:-keep] + stale_temporaries(directory):
    old.unlink(missing_ok=True)
  return path


def list_checkpoints(directory: str | pathlib.Path) -> list[pathlib.Path]:
  """Final checkpoint files, oldest first (temporary files are not checkpoints)."""
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    return []
  return sorted(p for p in directory.iterdir() if _NAME.match(p.name))


def set_aside(directory: str | pathlib.Path) -> list[pathlib.Path]:
  """Moves every checkpoint in ``directory`` into a new ``unloadable_<n>/`` folder inside it (not
  a checkpoint folder to list_checkpoints) and returns their new paths: for a run that starts
  again from scratch beside checkpoints that do not load, which would otherwise outrank (and
  make save() prune) the new run's. Nothing is deleted."""
  directory = pathlib.Path(directory)
  found = list_checkpoints(directory)
  if not found:
    return []
  n = 0
  while (directory / f"unloadable_{n}").exists():
    n += 1
  aside = directory / f"unloadable_{n}"
  aside.mkdir()
  moved = [aside / p.name for p in found]
  for p, q in zip(found, moved, strict=True):
    p.rename(q)
  return moved


def stale_temporaries(directory: str | pathlib.Path) -> list[pathlib.Path]:
  """Temporary checkpoint files left by a write that was killed before its rename."""
  directory = pathlib.Path(directory)
  if not directory.is_dir():
    return []
  return sorted(
    p for p in directory.iterdir() if p.name.startswith(".ckpt_") and io.is_temporary(p)
  )


def load(path: str | pathlib.Path, template) -> tuple[Any, dict[str, Any]]:
  """Restores ``template``'s structure from ``path``; returns (state, record)."""
  path = pathlib.Path(path)
  try:
    arrays = io.load_npz(path, "checkpoint")
  except io.FileFormatError as e:
    raise CheckpointError(str(e)) from e
  if "__record__" not in arrays:
    raise CheckpointError(f"checkpoint {path}: no __record__ entry; not a regrasp_mjx checkpoint")
  try:
    record = io.array_to_json(arrays.pop("__record__"), f"checkpoint {path}: record")
  except io.FileFormatError as e:
    raise CheckpointError(str(e)) from e
  if not isinstance(record, dict):
    raise CheckpointError(f"checkpoint {path}: record is {type(record).__name__}, not an object")
  if record.get("format_version") != FORMAT_VERSION:
    raise CheckpointError(
      f"checkpoint {path}: format_version {record.get('format_version')!r}, expected {FORMAT_VERSION}"
    )
  if type(record.get("epoch")) is not int or record["epoch"] < 0:
    raise CheckpointError(f"checkpoint {path}: epoch {record.get('epoch')!r} is not an integer")
  train_s = record.get("train_s", 0.0)
  if type(train_s) not in (int, float) or not math.isfinite(train_s) or train_s < 0:
    raise CheckpointError(f"checkpoint {path}: train_s {train_s!r} is not a time in seconds")
  rows = record.get("rows", [])
  # What a resume reads of each row (run.train): its epoch and seed as integers.
  ok = isinstance(rows, list) and all(
    isinstance(r, dict) and type(r.get("epoch")) is int and type(r.get("seed")) is int for r in rows
  )
  if not ok:
    raise CheckpointError(f"checkpoint {path}: rows are not the run's metrics rows")
  leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
  out = []
  for p, t in leaves:
    name = "state" + jax.tree_util.keystr(p)
    if name not in arrays:
      raise CheckpointError(f"checkpoint {path}: missing {name}; saved by another configuration?")
    a = arrays.pop(name)
    if a.shape != tuple(t.shape) or a.dtype != t.dtype:
      raise CheckpointError(
        f"checkpoint {path}: {name} is {a.dtype}{list(a.shape)}, expected {t.dtype}{list(t.shape)}"
      )
    out.append(a)
  if arrays:
    raise CheckpointError(f"checkpoint {path}: unexpected entries {sorted(arrays)[:3]}")
  return jax.tree_util.tree_unflatten(treedef, out), record


def load_latest(directory: str | pathlib.Path, template, warn=None):
  """The newest checkpoint that loads, skipping corrupt ones with a warning; None if none.

  Temporary files of interrupted writes are never loaded; each is named in a warning (the next
  save removes them).
  """
  warn = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
  for tmp in stale_temporaries(directory):
    warn(f"checkpoint {tmp}: a temporary file of an interrupted write; ignored")
  for path in reversed(list_checkpoints(directory)):
    try:
      return (*load(path, template), path)
    except CheckpointError as e:
      warn(f"{e}; trying an older checkpoint")
  return None
