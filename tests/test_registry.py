"""One registry idiom: lazy ``module:attr`` entries with errors listing the valid names, tables that
match what their modules define, one source of task/camera lists, and no import cycles."""

import ast
import os
import pkgutil

import pytest

import vipro_jax
from vipro_jax import registry
from vipro_jax.envs import experts, suites
from vipro_jax.methods import METHODS
from vipro_jax.models import MODELS, get_model, list_models

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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
    assert METHODS.get(name).__name__ == f"vipro_jax.methods.{name}"
    cfg = registry.load(f"experiments.configs.{name}").get_config("tiny")
    assert cfg.method == name
  # (not experiments.pretrain in-process: its absl flags clash with other entry points' in one
  # pytest worker)
  with pytest.raises(ValueError, match="unknown method 'byol'; valid: .*mocov3"):
    METHODS.get("byol")


def test_every_suite_has_an_expert_and_its_lists_come_from_the_numpy_core():
  from experiments.configs import eval_bc
  from vipro_jax.envs import kitchen, metaworld

  assert set(experts.EXPERTS) == set(suites.SUITES)
  with pytest.raises(ValueError, match="unknown suite 'nope'"):
    experts.make_expert("nope", "x")
  c = eval_bc.get_config("paper")
  assert tuple(c.suites.metaworld.tasks) == metaworld.TASKS
  assert tuple(c.suites.metaworld.cameras) == metaworld.CAMERAS
  assert tuple(c.suites.kitchen.tasks) == kitchen.TASKS
  from data_prep import make_sim_videos

  assert tuple(make_sim_videos.EVAL_TASKS) == metaworld.TASKS


def _module_level_imports(path: str, module: str, is_pkg: bool, known: set[str]) -> set[str]:
  """vipro_jax modules imported when ``module`` is imported (imports inside functions excluded)."""
  tree = ast.parse(open(path).read())
  pkg = module if is_pkg else module.rpartition(".")[0]
  out = set()
  for node in tree.body:
    stmts = [node]
    if isinstance(node, ast.If | ast.Try):  # guarded imports still run at import time
      stmts = [n for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)]
    for n in stmts:
      if isinstance(n, ast.Import):
        out |= {a.name for a in n.names}
      elif isinstance(n, ast.ImportFrom):
        base = n.module or ""
        if n.level:
          parts = pkg.split(".")[: len(pkg.split(".")) - (n.level - 1)]
          base = ".".join(parts + ([base] if base else []))
        # `from pkg import submodule` imports the submodule; `from pkg import name` runs pkg.
        subs = {f"{base}.{a.name}" for a in n.names} & known
        out |= subs if len(subs) == len(n.names) else subs | {base}
  return {m for m in out if m.startswith("vipro_jax")}


def test_no_import_cycles_between_vipro_jax_modules():
  mods = {}
  for info in pkgutil.walk_packages(vipro_jax.__path__, "vipro_jax."):
    spec = info.module_finder.find_spec(info.name.rpartition(".")[2], None)
    mods[info.name] = (spec.origin, info.ispkg)
  mods["vipro_jax"] = (vipro_jax.__file__, True)
  known = set(mods)
  graph = {m: _module_level_imports(p, m, pkg, known) & known - {m} for m, (p, pkg) in mods.items()}
  # Tarjan's strongly connected components: a component of more than one module is a cycle.
  index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

  def visit(v):
    index[v] = low[v] = counter[0]
    counter[0] += 1
    stack.append(v)
    on.add(v)
    for w in graph[v]:
      if w not in index:
        visit(w)
        low[v] = min(low[v], low[w])
      elif w in on:
        low[v] = min(low[v], index[w])
    if low[v] == index[v]:
      comp = []
      while True:
        w = stack.pop()
        on.discard(w)
        comp.append(w)
        if w == v:
          break
      if len(comp) > 1:
        cycles.append(sorted(comp))

  for v in sorted(graph):
    if v not in index:
      visit(v)
  assert len(mods) > 60 and not cycles, cycles
