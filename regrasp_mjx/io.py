"""Crash-safe file writing and pickle-free loading, shared by checkpoints, demos and policies.

Needs numpy only, so the deployment package uses it too. Every final file is written as a
temporary sibling, fsynced, and renamed over the final name; a reader therefore sees either the
previous complete file or the new complete file, never a partial one.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import tempfile
import typing
from collections.abc import Mapping

import numpy as np

TMP_SUFFIX = ".tmp"


class FileFormatError(ValueError):
  """A file that is missing, unreadable, or not what it claims to be. The message names it."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> pathlib.Path:
  """Writes ``data`` to ``path`` through a fsynced temporary file and an atomic rename."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
  try:
    with os.fdopen(fd, "wb") as f:
      os.fchmod(f.fileno(), 0o644)
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException as e:
    try:
      os.unlink(tmp)
    except FileNotFoundError:
      pass
    if isinstance(e, OSError) and e.filename is None:
      # os.write and os.fsync errors (ENOSPC, EIO) carry no file name; name the final file.
      raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    raise
  fsync_dir(path.parent)
  return path


LOCK_NAME = ".lock"


class FolderBusy(ValueError):
  """Another process holds a folder's lock (``lock_folder``); the message names both."""


def lock_folder(folder: str | os.PathLike, what: str = "folder") -> typing.IO:
  """Takes ``folder``'s exclusive lock (``flock`` on its ``.lock`` file, which records the
  holder's pid) and returns the open file that holds it: closing it, or this process ending in
  any way, releases it, so no stale lock outlives a crash. Raises FolderBusy, naming the
  holder's pid, when another process holds it."""
  import fcntl

  f = open(pathlib.Path(folder) / LOCK_NAME, "a+")  # noqa: SIM115 (returned open)
  try:
    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    f.seek(0)
    holder = f.read().strip() or "unknown"
    f.close()
    raise FolderBusy(f"{what} {folder}: in use by another process (pid {holder})") from None
  f.seek(0)
  f.truncate()
  f.write(f"{os.getpid()}\n")
  f.flush()
  return f


def new_folder(base: str | os.PathLike) -> pathlib.Path:
  """Makes and returns ``base``, or ``base-2``, ``base-3``, ... where it exists: the first name
  this process made itself (``mkdir`` is atomic), so processes that pick one name at once (a
  time stamp to the second) each get a folder of their own."""
  base = pathlib.Path(base)
  base.parent.mkdir(parents=True, exist_ok=True)
  for i in range(1, 10_000):
    path = base if i == 1 else base.with_name(f"{base.name}-{i}")
    try:
      path.mkdir()
      return path
    except FileExistsError:
      continue
  raise FileExistsError(f"{base}: 10,000 folders of this name exist already")


def fsync_dir(directory: str | os.PathLike) -> None:
  """Flushes ``directory``'s entries (a rename into it) to disk."""
  dir_fd = os.open(directory, os.O_RDONLY)
  try:
    os.fsync(dir_fd)
  finally:
    os.close(dir_fd)


def atomic_save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> pathlib.Path:
  """Saves ``arrays`` as an uncompressed ``.npz`` atomically; object arrays are refused."""
  for k, v in arrays.items():
    if np.asarray(v).dtype == object:
      raise TypeError(f"array {k!r} has dtype object; only numeric and string arrays are saved")
  buf = io.BytesIO()
  np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
  return atomic_write_bytes(path, buf.getvalue())


def atomic_write_json(path: str | os.PathLike, obj) -> pathlib.Path:
  """Writes ``obj`` as indented JSON atomically."""
  return atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def open_log(path: str | os.PathLike):
  """Opens a text log that grows while a command runs, making the folders above it (as
  ``cmdline.check_output`` promises). Not atomic: a log's rows are meant to be read as they come,
  and one cut short by a crash is still the record of what happened until then."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  return open(path, "w", newline="")  # noqa: SIM115 - the caller closes it


def is_temporary(path: str | os.PathLike) -> bool:
  """Whether ``path`` is named like atomic_write_bytes's temporary files (``.NAME.*.tmp``)."""
  name = pathlib.Path(path).name
  return name.startswith(".") and name.endswith(TMP_SUFFIX)


def load_npz(path: str | os.PathLike, what: str = "file") -> dict[str, np.ndarray]:
  """Loads every array of an ``.npz`` with ``allow_pickle=False``.

  Raises FileFormatError naming the file for a missing path, a directory, a temporary file of an
  interrupted write, an empty, truncated, damaged or non-zip file (a pickle included: only zip
  archives reach numpy), and any object (pickled) array, which numpy refuses without pickle.
  """
  path = pathlib.Path(path)
  if not path.exists():
    raise FileFormatError(f"{what} {path}: no such file")
  if path.is_dir():
    raise FileFormatError(f"{what} {path}: is a directory, expected a .npz file")
  if is_temporary(path):
    raise FileFormatError(
      f"{what} {path}: a temporary file of an interrupted write, not a finished file"
    )
  try:
    with open(path, "rb") as f:
      head = f.read(4)
  except OSError as e:
    raise FileFormatError(f"{what} {path}: unreadable ({type(e).__name__}: {e})") from e
  if not head:
    raise FileFormatError(f"{what} {path}: file is empty")
  if head[:1] == b"\x80":
    raise FileFormatError(f"{what} {path}: a pickle, refused; files are loaded without pickle")
  if head != b"PK\x03\x04":
    raise FileFormatError(f"{what} {path}: not a readable .npz (not a zip archive: {head!r})")
  try:
    with np.load(path, allow_pickle=False) as z:
      return {k: z[k] for k in z.files}
  except ValueError as e:
    if "allow_pickle" not in str(e):  # a damaged array header
      raise FileFormatError(f"{what} {path}: not a readable .npz (ValueError: {e})") from e
    # numpy: "Object arrays cannot be loaded when allow_pickle=False"
    raise FileFormatError(f"{what} {path}: refused ({e}); files are loaded without pickle") from e
  except Exception as e:  # noqa: BLE001 - zipfile and numpy raise many kinds on damaged bytes
    raise FileFormatError(f"{what} {path}: not a readable .npz ({type(e).__name__}: {e})") from e


def json_to_array(obj) -> np.ndarray:
  """Encodes a JSON-serialisable object as a uint8 array (metadata inside an .npz)."""
  return np.frombuffer(json.dumps(obj, sort_keys=True).encode(), dtype=np.uint8).copy()


def parse_json(text: str | bytes, what: str, error: type[FileFormatError] = FileFormatError):
  """``json.loads(text)``; ``error`` naming ``what`` for anything Python's json refuses: bad
  syntax, bytes that are not UTF-8, an integer of over 4,300 digits (ValueError), nesting too
  deep to parse (RecursionError)."""
  try:
    return json.loads(text.decode() if isinstance(text, bytes) else text)  # bytes: UTF-8 only
  except (ValueError, RecursionError) as e:  # UnicodeDecodeError and JSONDecodeError included
    raise error(f"{what}: not valid JSON ({e})") from e


def array_to_json(arr: np.ndarray, what: str = "metadata"):
  """Decodes ``json_to_array``; raises FileFormatError on anything else."""
  if arr.dtype != np.uint8 or arr.ndim != 1:
    raise FileFormatError(f"{what}: expected a 1-D uint8 JSON array, got {arr.dtype} {arr.shape}")
  return parse_json(arr.tobytes(), what)
