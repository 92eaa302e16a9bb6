"""The import layers hold. `lint-imports` (the contracts in pyproject.toml, run by `make lint`)
passes on the tree, and on a scratch copy it reports an import that runs up the layers, across
the two stacks, into a framework's module or round a cycle, inside a function as much as at the
top of a module; a top-level module the contracts do not place is an error. Names that moved down
keep working from their old path, with a DeprecationWarning."""

import os
import shutil
import subprocess
import sys
import warnings

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("vipro_jax", "experiments", "data_prep")
# lint-imports puts the working directory first on sys.path: run in a copy, it reads the copy.
LINT = (
  "import sys; from importlinter.cli import lint_imports; "
  "sys.exit(lint_imports(no_cache=True, no_logo=True))"
)


def _lint(cwd) -> subprocess.CompletedProcess:
  return subprocess.run(
    [sys.executable, "-c", LINT], cwd=cwd, capture_output=True, text=True, timeout=300
  )


def _not_python(directory, names):
  keep = lambda n: n.endswith(".py") or os.path.isdir(os.path.join(directory, n))
  return [n for n in names if n == "__pycache__" or not keep(n)]


@pytest.fixture
def scratch(tmp_path):
  """The three packages' Python files and pyproject.toml, copied."""
  for p in PACKAGES:
    shutil.copytree(os.path.join(ROOT, p), tmp_path / p, ignore=_not_python)
  shutil.copy(os.path.join(ROOT, "pyproject.toml"), tmp_path)
  return tmp_path


def _add_function_import(tree, path: str, statement: str) -> None:
  with open(tree / path, "a") as f:
    f.write(f"\n\ndef _added_by_test():\n  {statement}  # noqa\n")


def test_the_tree_keeps_every_contract():
  r = _lint(ROOT)
  assert r.returncode == 0, r.stdout + r.stderr
  assert "0 broken" in r.stdout


@pytest.mark.parametrize(
  "path,statement,report",
  [
    # up the evaluation stack
    (
      "vipro_jax/envs/suites.py",
      "from vipro_jax.evaluation import sweep",
      "vipro_jax.envs is not allowed to import vipro_jax.evaluation",
    ),
    (
      "vipro_jax/policies/bc.py",
      "from vipro_jax.evaluation import cells",
      "vipro_jax.policies is not allowed to import vipro_jax.evaluation",
    ),
    # the loop is handed its method: it imports none
    (
      "vipro_jax/train/loop.py",
      "from vipro_jax.methods import common",
      "vipro_jax.train.loop is not allowed to import vipro_jax.methods",
    ),
    # the loop's building blocks sit under the methods
    (
      "vipro_jax/train/state.py",
      "from vipro_jax.methods import common",
      "vipro_jax.train.state is not allowed to import vipro_jax.methods",
    ),
    # across the stacks (a chain of layers alone would allow this one)
    (
      "vipro_jax/policies/bc.py",
      "from vipro_jax.methods import common",
      "vipro_jax.policies is not allowed to import vipro_jax.methods",
    ),
    # a utility module under everything
    (
      "vipro_jax/config_guard.py",
      "from vipro_jax import protocol",
      "vipro_jax.config_guard is not allowed to import vipro_jax.protocol",
    ),
    # the library under the entry points
    (
      "vipro_jax/data/demos.py",
      "from data_prep import make_demos",
      "vipro_jax is not allowed to import data_prep",
    ),
    # frameworks stay where they belong
    (
      "vipro_jax/models/resnet.py",
      "import torch",
      "vipro_jax.models is not allowed to import torch",
    ),
    (
      "vipro_jax/deploy/loop.py",
      "import mujoco",
      "vipro_jax.deploy is not allowed to import mujoco",
    ),
    # a cycle inside one layer
    (
      "vipro_jax/evaluation/intervals.py",
      "from vipro_jax.evaluation import sweep",
      "No cycles are allowed in vipro_jax.evaluation",
    ),
  ],
)
def test_a_function_level_import_against_the_layers_is_reported(scratch, path, statement, report):
  _add_function_import(scratch, path, statement)
  r = _lint(scratch)
  assert r.returncode == 1, r.stdout + r.stderr
  out = " ".join(r.stdout.split())  # the report wraps long lines
  assert report in out, r.stdout


def test_a_top_level_module_must_be_placed(scratch):
  (scratch / "vipro_jax" / "helpers.py").write_text('"""A new utility module."""\n')
  r = _lint(scratch)
  assert r.returncode == 1 and "- vipro_jax.helpers" in r.stdout, r.stdout


def test_moved_names_work_from_their_old_paths_with_a_warning():
  from vipro_jax import config_guard, protocol
  from vipro_jax.evaluation import protocol as old_protocol
  from vipro_jax.methods import common
  from vipro_jax.train import config_guard as old_guard
  from vipro_jax.train import state

  for old, new, name in [
    (old_guard, config_guard, "ConfigError"),
    (old_guard, config_guard, "check_resume"),
    (old_protocol, protocol, "Cell"),
    (old_protocol, protocol, "result_path"),
    (common, state, "ApplyFn"),
    (common, state, "backbone_export"),
  ]:
    with pytest.warns(DeprecationWarning, match=f"{old.__name__}.{name} moved to {new.__name__}"):
      assert getattr(old, name) is getattr(new, name)
  with pytest.raises(AttributeError, match="has no attribute 'nope'"):
    _ = old_protocol.nope
  with pytest.raises(AttributeError, match="has no attribute 'nope'"):
    _ = common.nope
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    assert callable(common.base_config)  # a name that stayed does not warn
