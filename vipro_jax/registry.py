"""Named entries resolved lazily by module name: ``Registry(kind, {name: "pkg.module:attr"})``.

The one idiom for models, methods, suites and experts: a table maps each name to where it lives,
nothing is imported until a name is used, and an unknown name is a ValueError listing the valid
ones. Entries never import their registry back.
"""

from __future__ import annotations

import importlib
from typing import Any, Iterator, Mapping


def load(target: str) -> Any:
  """Imports ``"pkg.module:attr"`` (the attribute) or ``"pkg.module"`` (the module itself).

  Args:
    target: where the entry lives.

  Returns:
    The attribute or module.

  Raises:
    ModuleNotFoundError: the module itself is missing (``name`` is the module).
    ImportError: the module has no such attribute, or one of its imports fails.
  """
  module, _, attr = target.partition(":")
  try:
    mod = importlib.import_module(module)
  except ModuleNotFoundError as e:
    if e.name and not (module == e.name or module.startswith(e.name + ".")):
      raise  # a dependency of the module is missing: its own error says which
    raise ModuleNotFoundError(f"cannot import {module} ({e})", name=module) from e
  if not attr:
    return mod
  obj = mod
  for part in attr.split("."):
    try:
      obj = getattr(obj, part)
    except AttributeError as e:
      raise ImportError(f"{module} defines no {attr}") from e
  return obj


class Registry(Mapping[str, str]):
  """A read-only table name -> target, resolved by :func:`load` on :meth:`get`."""

  def __init__(self, kind: str, entries: Mapping[str, str]):
    """Args: kind: what the names name (used in errors); entries: name -> target."""
    self.kind = kind
    self._entries = dict(entries)

  def __getitem__(self, name: str) -> str:
    return self._entries[name]

  def __iter__(self) -> Iterator[str]:
    return iter(self._entries)

  def __len__(self) -> int:
    return len(self._entries)

  def names(self) -> list[str]:
    """The valid names, sorted.

    Returns:
      A list of names.
    """
    return sorted(self._entries)

  def check(self, name: str) -> str:
    """Checks a name without importing its target.

    Args:
      name: a registered name.

    Returns:
      ``name``'s target (``"pkg.module:attr"`` or ``"pkg.module"``); ValueError listing the
      valid names when unknown.
    """
    if name not in self._entries:
      raise ValueError(f"unknown {self.kind} {name!r}; valid: {self.names()}")
    return self._entries[name]

  def get(self, name: str) -> Any:  # type: ignore[override]
    """The object ``name`` stands for, imported on first use.

    Args:
      name: a registered name.

    Returns:
      What its target names (a module, class or function).

    Raises:
      ValueError: an unknown name (the message lists the valid ones).
      ImportError: the entry's module is not in this checkout.
    """
    target = self.check(name)
    try:
      return load(target)
    except ImportError as e:
      raise ImportError(f"{self.kind} {name!r}: {e}") from e
