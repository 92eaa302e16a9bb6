"""Atomic file writes: a file at ``path`` is either the old one or the whole new one, never part.

Each writer fills a temporary file in the same directory, fsyncs it and ``os.replace``s it onto
``path``; on any error the temporary file is removed and ``path`` is left as it was.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Any, Callable, Iterator


@contextlib.contextmanager
def atomic_path(path: str, mode: int = 0o644) -> Iterator[str]:
  """Yields a temporary path to write; on a clean exit it replaces ``path`` atomically.

  Args:
    path: the destination file. Its directory is created if missing.
    mode: permission bits of the finished file (``mkstemp`` alone would give 0o600).

  Yields:
    A fresh path in ``path``'s directory that ends with ``path``'s extension (so writers that
    append one, such as ``np.save`` or ``cv2.VideoWriter``, keep the name). The caller writes it
    completely; it is fsynced and renamed onto ``path`` when the ``with`` block ends, or removed
    when the block raises.
  """
  d = os.path.dirname(path) or "."
  os.makedirs(d, exist_ok=True)
  base = os.path.basename(path)
  ext = os.path.splitext(base)[1]
  fd, tmp = tempfile.mkstemp(dir=d, prefix=f".{base}.", suffix=f".tmp{ext}")
  os.close(fd)
  try:
    yield tmp
    with open(tmp, "rb+") as f:
      os.fsync(f.fileno())
    os.chmod(tmp, mode)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def write_with(path: str, write_fn: Callable[[str], Any]) -> None:
  """Atomically create ``path`` by calling ``write_fn(temporary_path)``.

  Args:
    path: the destination file.
    write_fn: writes the whole file at the path it is given.
  """
  with atomic_path(path) as tmp:
    write_fn(tmp)


def write_bytes(path: str, data: bytes) -> None:
  """Atomically replace ``path`` with ``data``.

  Args:
    path: the destination file.
    data: its whole content.
  """
  with atomic_path(path) as tmp, open(tmp, "wb") as f:
    f.write(data)


def write_text(path: str, text: str) -> None:
  """Atomically replace ``path`` with ``text`` (UTF-8).

  Args:
    path: the destination file.
    text: its whole content.
  """
  with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
    f.write(text)


def write_json(path: str, obj: Any, **dump_kwargs) -> None:
  """Atomically replace ``path`` with ``json.dump(obj, **dump_kwargs)``.

  Args:
    path: the destination file.
    obj: a JSON-serialisable object (see ``default`` in ``dump_kwargs`` for others).
    **dump_kwargs: passed to ``json.dump`` (``indent``, ``sort_keys``, ``default``, ...).
  """
  with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
    json.dump(obj, f, **dump_kwargs)
