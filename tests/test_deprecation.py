"""`vipro_jax.deprecation`: old paths forward to a module object or to a module named by a string
(imported on first use), one name or several modules at once, each use warning."""

import sys
import types
import warnings

import pytest

from vipro_jax import deprecation


def test_a_module_named_by_string_is_imported_on_first_use(monkeypatch):
  monkeypatch.delitem(sys.modules, "colorsys", raising=False)
  getattr_ = deprecation.moved("pkg.old", "colorsys", ["rgb_to_hsv"])
  assert "colorsys" not in sys.modules  # building the alias imports nothing
  with pytest.warns(DeprecationWarning, match="pkg.old.rgb_to_hsv moved to colorsys.rgb_to_hsv"):
    f = getattr_("rgb_to_hsv")
  assert f is sys.modules["colorsys"].rgb_to_hsv
  with pytest.raises(AttributeError, match="has no attribute 'hsv_to_rgb'"):
    getattr_("hsv_to_rgb")  # not listed


def test_a_whole_module_forwards_its_public_names_only():
  new = types.ModuleType("pkg.new")
  new.f, new._private = (lambda: 1), 2
  getattr_ = deprecation.moved("pkg.old", new)
  with pytest.warns(DeprecationWarning, match="pkg.old.f moved to pkg.new.f"):
    assert getattr_("f") is new.f
  for name in ("_private", "__path__", "missing"):
    with pytest.raises(AttributeError):
      getattr_(name)


def test_names_that_went_to_several_modules():
  a, b = types.ModuleType("pkg.a"), types.ModuleType("pkg.b")
  a.x, b.y = 1, 2
  getattr_ = deprecation.moved_each("pkg.old", {"x": a, "y": "pkg.b"})
  sys.modules["pkg.b"] = b
  try:
    with pytest.warns(DeprecationWarning, match="pkg.old.y moved to pkg.b.y"):
      assert getattr_("y") == 2
  finally:
    del sys.modules["pkg.b"]
  with pytest.warns(DeprecationWarning, match="pkg.old.x moved to pkg.a.x"):
    assert getattr_("x") == 1
  with pytest.raises(AttributeError), warnings.catch_warnings():
    warnings.simplefilter("error")
    getattr_("z")
