"""Moved names keep working from their old import path for one release, with a DeprecationWarning.

A module that lost names (or a whole module left behind as an alias) ends with::

    __getattr__ = deprecation.moved(__name__, new_module, ["Name", ...])  # or names=None: all

Python calls a module's ``__getattr__`` only for names the module does not define (PEP 562), so
the warning fires on each use of an old path and never on the module's own names.
"""

from __future__ import annotations

import types
import warnings
from typing import Any, Callable, Iterable


def moved(
  old: str, new: types.ModuleType, names: Iterable[str] | None = None
) -> Callable[[str], Any]:
  """A module ``__getattr__`` forwarding moved names to their new module.

  Args:
    old: the old module's name (``__name__``).
    new: the module the names now live in.
    names: the moved names; None: every public name of ``new`` (a whole module moved).

  Returns:
    ``__getattr__(name)``: ``getattr(new, name)`` with a DeprecationWarning naming the new path;
    AttributeError for any other name.
  """
  moved_names = None if names is None else frozenset(names)

  def __getattr__(name: str) -> Any:
    public = moved_names is None and not name.startswith("_") and hasattr(new, name)
    if not public and (moved_names is None or name not in moved_names):
      raise AttributeError(f"module {old!r} has no attribute {name!r}")
    warnings.warn(
      f"{old}.{name} moved to {new.__name__}.{name}; the old path goes in the next release",
      DeprecationWarning,
      stacklevel=2,
    )
    return getattr(new, name)

  return __getattr__
