"""Moved names keep working from their old import path for one release, with a DeprecationWarning.

A module that lost names (or a whole module left behind as an alias) ends with::

    __getattr__ = deprecation.moved(__name__, new_module, ["Name", ...])  # or names=None: all

``new_module`` may be the module or its dotted name (imported on the first use of an old path,
so an alias costs nothing until it is used); names that went to several modules::

    __getattr__ = deprecation.moved_each(__name__, {"Name": "pkg.new_module", ...})

Python calls a module's ``__getattr__`` only for names the module does not define (PEP 562), so
the warning fires on each use of an old path and never on the module's own names.
"""

from __future__ import annotations

import importlib
import types
import warnings
from typing import Any, Callable, Iterable, Mapping


def _module(new: types.ModuleType | str) -> types.ModuleType:
  return importlib.import_module(new) if isinstance(new, str) else new


def _warn(old: str, module: types.ModuleType, name: str) -> None:
  warnings.warn(
    f"{old}.{name} moved to {module.__name__}.{name}; the old path goes in the next release",
    DeprecationWarning,
    stacklevel=3,
  )


def moved(
  old: str, new: types.ModuleType | str, names: Iterable[str] | None = None
) -> Callable[[str], Any]:
  """A module ``__getattr__`` forwarding moved names to their new module.

  Args:
    old: the old module's name (``__name__``).
    new: the module the names now live in, or its dotted name (imported on first use).
    names: the moved names; None: every public name of ``new`` (a whole module moved).

  Returns:
    ``__getattr__(name)``: ``getattr(new, name)`` with a DeprecationWarning naming the new path;
    AttributeError for any other name.
  """
  moved_names = None if names is None else frozenset(names)

  def __getattr__(name: str) -> Any:
    listed = moved_names is not None and name in moved_names
    if not listed and (moved_names is not None or name.startswith("_")):
      raise AttributeError(f"module {old!r} has no attribute {name!r}")
    module = _module(new)
    if not listed and not hasattr(module, name):
      raise AttributeError(f"module {old!r} has no attribute {name!r}")
    _warn(old, module, name)
    return getattr(module, name)

  return __getattr__


def moved_each(old: str, table: Mapping[str, types.ModuleType | str]) -> Callable[[str], Any]:
  """A module ``__getattr__`` forwarding names that moved to several modules.

  Args:
    old: the old module's name (``__name__``).
    table: moved name -> the module it now lives in, or its dotted name (imported on first use).

  Returns:
    ``__getattr__(name)``: the name from its new module with a DeprecationWarning naming the new
    path; AttributeError for any other name.
  """
  table = dict(table)

  def __getattr__(name: str) -> Any:
    if name not in table:
      raise AttributeError(f"module {old!r} has no attribute {name!r}")
    module = _module(table[name])
    _warn(old, module, name)
    return getattr(module, name)

  return __getattr__
