"""One registry idiom: lazy ``module:attr`` entries with errors listing the valid names, tables that
match what their modules define, and one source of task/camera lists. (Import cycles and layers:
the import-linter contracts, tests/test_layers.py.)"""

import pkgutil

import pytest

from vipro_jax import registry
from vipro_jax.envs import experts, suites
from vipro_jax.methods import METHODS
from vipro_jax.models import MODELS, get_model, list_models


def test_load_resolves_modules_and_attributes_and_names_what_is_missing():
  assert registry.load("vipro_jax.envs.suites") is suites
  assert registry.load("vipro_jax.envs.suites:SuiteInfo.load_module") is (
    suites.SuiteInfo.load_module
  )
  with pytest.raises(ModuleNotFoundError, match="vipro_jax.nope") as e:
    registry.load("vipro_jax.nope:x")
  assert e.value.name == "vipro_jax.nope"
  with pytest.raises(ImportError, match="defines no missing_thing"):
    registry.load("vipro_jax.envs.suites:missing_thing")


def test_a_missing_dependency_is_not_reported_as_the_entry_missing(tmp_path, monkeypatch):
  (tmp_path / "needs_dep.py").write_text("import surely_not_installed_dep\n")
  monkeypatch.syspath_prepend(str(tmp_path))
  with pytest.raises(ModuleNotFoundError) as e:
    registry.load("needs_dep:x")
  assert e.value.name == "surely_not_installed_dep"


def test_unknown_names_list_the_valid_ones_and_nothing_is_imported_before_use():
  r = registry.Registry("widget", {"b": "vipro_jax.nope_b:f", "a": "vipro_jax.envs.suites:SUITES"})
  assert r.names() == ["a", "b"] and len(r) == 2 and "a" in r and r["b"] == "vipro_jax.nope_b:f"
  assert r.get("a") is suites.SUITES
  with pytest.raises(ValueError, match=r"unknown widget 'c'; valid: \['a', 'b'\]"):
    r.get("c")
  with pytest.raises(ImportError, match="widget 'b'.*vipro_jax.nope_b"):
    r.get("b")  # a broken entry fails only when used


def test_models_table_is_what_the_model_modules_define():
  from vipro_jax.models.clip_resnet import CLIP_RESNETS
  from vipro_jax.models.resnet import RESNET_ARCHS
  from vipro_jax.models.vit import VIT_VARIANTS

  defined = set(RESNET_ARCHS) | set(VIT_VARIANTS) | set(CLIP_RESNETS)
  assert set(MODELS) == defined and list_models() == sorted(defined)
  assert type(get_model("vit_tiny_patch16", img_size=32)).__name__ == "VisionTransformer"
  assert get_model("clip_rn50").layers == (3, 4, 6, 3)
  assert get_model("resnet18", width=8).depth == 18
  with pytest.raises(ValueError, match="unknown encoder arch 'resnet19'; valid: .*resnet18"):
    get_model("resnet19")


def test_methods_table_is_every_method_module_and_every_config_names_one():
  import vipro_jax.methods as m

  modules = {i.name for i in pkgutil.iter_modules(m.__path__) if i.name != "common"}
  assert set(METHODS) == modules
  for name in METHODS:  # each method's config file names it
    assert METHODS.get(name).__module__ == f"vipro_jax.methods.{name}"
    cfg = registry.load(f"experiments.configs.{name}").get_config("tiny")
    assert cfg.method == name
  # (not experiments.pretrain in-process: its absl flags clash with other entry points' in one
  # pytest worker)
  with pytest.raises(ValueError, match="unknown method 'byol'; valid: .*mocov3"):
    METHODS.get("byol")


def test_every_suite_has_an_expert_and_its_lists_come_from_the_numpy_core():
  from experiments.configs import eval_bc
  from vipro_jax.envs.kitchen import core as kitchen
  from vipro_jax.envs.metaworld import core as metaworld

  assert set(experts.EXPERTS) == set(suites.SUITES)
  with pytest.raises(ValueError, match="unknown suite 'nope'"):
    experts.make_expert("nope", "x")
  c = eval_bc.get_config("paper")
  assert tuple(c.suites.metaworld.tasks) == metaworld.TASKS
  assert tuple(c.suites.metaworld.cameras) == metaworld.CAMERAS
  assert tuple(c.suites.kitchen.tasks) == kitchen.TASKS
  from data_prep import make_sim_videos

  assert tuple(make_sim_videos.EVAL_TASKS) == metaworld.TASKS
