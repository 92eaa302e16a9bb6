"""`vipro_jax.envs` laid out as its ideas: one folder per suite, the MJX backend in its own, the
registry at the top; import-linter keeps the suites apart and the backends off them. Every module path of the flat layout still imports, its names forwarding to
their new home with a DeprecationWarning; the suite table names the new modules."""

import importlib
import os
import shutil
import warnings

import pytest

import vipro_jax
from tests import test_layers
from vipro_jax.envs import experts, suites

# old module[:name] -> (the name's new module, the name)
MOVED = {
  "vipro_jax.envs.metaworld": ("vipro_jax.envs.metaworld.core", "MetaWorldTask"),
  "vipro_jax.envs.metaworld:MJX_RECIPES": ("vipro_jax.envs.metaworld.scene", "MJX_RECIPES"),
  "vipro_jax.envs.metaworld_jax": ("vipro_jax.envs.metaworld.jax_core", "MetaWorldJaxTask"),
  "vipro_jax.envs.mujoco_compat": ("vipro_jax.envs.metaworld.mujoco_compat", "patch_metaworld"),
  "vipro_jax.envs.kitchen": ("vipro_jax.envs.kitchen.core", "KitchenTask"),
  "vipro_jax.envs.kitchen:adapt_geometry_for_mjx": (
    "vipro_jax.envs.kitchen.scene",
    "adapt_geometry_for_mjx",
  ),
  "vipro_jax.envs.experts:KitchenBatchExpert": (
    "vipro_jax.envs.kitchen.expert",
    "KitchenBatchExpert",
  ),
  "vipro_jax.envs.kitchen_jax": ("vipro_jax.envs.kitchen.jax_core", "KitchenJaxTask"),
  "vipro_jax.envs.kitchen_expert": ("vipro_jax.envs.kitchen.expert", "make_kitchen_expert"),
  "vipro_jax.envs.experts": ("vipro_jax.envs.metaworld.expert", "MetaWorldExpert"),
  "vipro_jax.envs.mjx_backend": ("vipro_jax.envs.mjx.backend", "MjxBatchedEnv"),
  "vipro_jax.envs.mjx_env": ("vipro_jax.envs.mjx.env", "make_brax_env"),
  "vipro_jax.envs.mjx_compile": ("vipro_jax.envs.mjx.compile", "source_fingerprint"),
  "vipro_jax.envs.mjx_scene": ("vipro_jax.envs.mjx.scene", "SceneRecipe"),
  "vipro_jax.envs.mjx_geometry": ("vipro_jax.envs.mjx.geometry", "adapt_for_mjx"),
  "vipro_jax.envs.brax_compat": ("vipro_jax.envs.mjx.brax_compat", "install"),
}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_old_module_paths_forward_with_a_warning(old):
  new, name = MOVED[old]
  old = old.partition(":")[0]
  old_mod, new_mod = importlib.import_module(old), importlib.import_module(new)
  with pytest.warns(DeprecationWarning, match=f"{old}.{name} moved to {new}.{name}"):
    assert getattr(old_mod, name) is getattr(new_mod, name)
  with pytest.raises(AttributeError, match="has no attribute 'nope'"):
    _ = old_mod.nope


def test_the_suite_table_and_experts_name_the_new_modules():
  for name, info in suites.SUITES.items():
    assert info.module == f"vipro_jax.envs.{name}.core"
    assert info.jax_module == f"vipro_jax.envs.{name}.jax_core"
    with warnings.catch_warnings():
      warnings.simplefilter("error", DeprecationWarning)
      assert info.load_factory().__module__ == info.module
      assert experts.EXPERTS.get(name).__module__ == f"vipro_jax.envs.{name}.expert"


def test_a_suite_folder_holds_its_cores_scene_and_expert():
  root = os.path.join(os.path.dirname(os.path.abspath(vipro_jax.__file__)), "envs")
  for name in suites.SUITES:
    files = set(os.listdir(os.path.join(root, name)))
    assert {"core.py", "jax_core.py", "scene.py", "expert.py"} <= files, (name, files)


def test_the_source_fingerprint_still_covers_the_whole_package():
  from vipro_jax.envs.mjx import compile as mjx_compile

  root = os.path.dirname(os.path.abspath(vipro_jax.__file__))
  assert mjx_compile.source_fingerprint() == mjx_compile.source_fingerprint(root)


@pytest.fixture
def tree(tmp_path):
  """The three packages' Python files and pyproject.toml, copied (as tests/test_layers.py)."""
  for p in test_layers.PACKAGES:
    shutil.copytree(os.path.join(test_layers.ROOT, p), tmp_path / p, ignore=test_layers._not_python)
  shutil.copy(os.path.join(test_layers.ROOT, "pyproject.toml"), tmp_path)
  return tmp_path


@pytest.mark.parametrize(
  "path,statement,report",
  [
    (
      "vipro_jax/envs/kitchen/core.py",
      "from vipro_jax.envs.metaworld import core",
      "vipro_jax.envs.kitchen is not allowed to import vipro_jax.envs.metaworld",
    ),
    (
      "vipro_jax/envs/mjx/env.py",
      "from vipro_jax.envs.kitchen import core",
      "vipro_jax.envs.mjx is not allowed to import vipro_jax.envs.kitchen",
    ),
  ],
)
def test_a_suite_importing_another_or_a_backend_importing_a_suite_is_reported(
  tree, path, statement, report
):
  test_layers._add_function_import(tree, path, statement)
  r = test_layers._lint(tree)
  assert r.returncode == 1, r.stdout + r.stderr
  assert report in " ".join(r.stdout.split()), r.stdout
