"""The protocol encodes through the deployed forward (`vipro_jax.deploy.frozen_embed_fn`): per
architecture the same features as the Flax forward within the deploy tests' bounds, and a
replayed cell the same success as with the model's own forward.
"""

import jax
import numpy as np
import pytest

from tests.test_deploy import SIZE, _config, _demos, _export_encoder
from vipro_jax import protocol
from vipro_jax.convert.spec import Preprocess
from vipro_jax.deploy import forward as forward_lib
from vipro_jax.evaluation import cells as cells_lib
from vipro_jax.evaluation import sweep


def _randomised(v, seed):
  """BatchNorm statistics and scales moved off their init values, so folding has work to do."""
  rng = np.random.default_rng(seed)
  return jax.tree_util.tree_map_with_path(
    lambda p, a: (
      a + 0.2 * rng.random(a.shape).astype(np.float32)
      if "batch_stats" in jax.tree_util.keystr(p) or "scale" in jax.tree_util.keystr(p)
      else a
    ),
    jax.device_get(v),
  )


def _models():
  from vipro_jax.models import get_model
  from vipro_jax.models.clip_resnet import CLIPModifiedResNet
  from vipro_jax.models.vit import VisionTransformer

  # (name, model, expected forward tag): the protocol's architectures at test widths.
  return [
    ("resnet18", get_model("resnet18", width=4), "folded+winograd/xla"),
    ("resnet34", get_model("resnet34", width=4), "folded+winograd/xla"),
    ("resnet50", get_model("resnet50", width=4), "folded+winograd/xla"),
    (
      "vit",
      VisionTransformer(img_size=SIZE, patch_size=8, embed_dim=16, depth=2, num_heads=2),
      "plain/xla",
    ),
    (
      "clip",
      CLIPModifiedResNet(layers=(1, 1, 1, 1), width=8, output_dim=16, heads=2, image_size=SIZE),
      "plain/xla",
    ),
  ]


# ResNet-34/50 and CLIP compile for 10-18 s each here: behind `slow` (`make test-slow`).
@pytest.mark.parametrize(
  "name",
  [
    "resnet18",
    pytest.param("resnet34", marks=pytest.mark.slow),
    pytest.param("resnet50", marks=pytest.mark.slow),
    "vit",
    pytest.param("clip", marks=pytest.mark.slow),
  ],
)
def test_deployed_forward_matches_the_flax_forward(name):
  model, tag = {n: (m, t) for n, m, t in _models()}[name]
  x0 = np.zeros((1, SIZE, SIZE, 3), np.float32)
  v = _randomised(model.init(jax.random.key(0), x0, train=False), seed=len(name))
  pre = Preprocess(image_size=SIZE, resize_size=SIZE)
  frames = np.random.default_rng(1).integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)
  want = np.asarray(jax.jit(lambda v, im: model.apply(v, pre(im), train=False))(v, frames))
  bundle = cells_lib.load_encoder_bundle(
    "scratch:test", name, image_size=SIZE, loader=lambda spec, **_: (model, v, pre)
  )
  plain = cells_lib.load_encoder_bundle(
    "scratch:test", name, image_size=SIZE, loader=lambda spec, **_: (model, v, pre), forward="plain"
  )
  assert bundle.forward == tag and plain.forward == "plain/default"
  assert bundle.cache_key != plain.cache_key and plain.cache_key == plain.fingerprint
  got = np.asarray(bundle.embed_fn(frames))
  assert got.dtype == np.float32 and got.shape == want.shape and np.abs(want).max() > 0
  # The deploy tests' bounds: Winograd within 1e-6 x the largest feature, otherwise 1e-5.
  atol = 1e-6 * np.abs(want).max() if "winograd" in tag else 1e-5
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=atol)
  np.testing.assert_allclose(np.asarray(plain.embed_fn(frames)), want, rtol=1e-6, atol=1e-6)


def test_choose_forward_rule():
  from vipro_jax.models import get_model
  from vipro_jax.models.vit import VisionTransformer

  r18 = get_model("resnet18", width=4)
  assert forward_lib.choose_forward(r18, backend="cpu").tag == "folded+winograd/xla"
  assert forward_lib.choose_forward(r18, backend="gpu").tag == "folded/default"
  assert forward_lib.choose_forward(r18, cpu_kernels="default", backend="cpu").tag == (
    "folded/default"
  )
  assert forward_lib.choose_forward(r18, winograd=False, backend="cpu").tag == "folded/xla"
  # bfloat16 and classifier ResNets keep their own forward; folding them is refused.
  import jax.numpy as jnp

  for m in (
    get_model("resnet18", width=4, dtype=jnp.bfloat16),
    get_model("resnet18", width=4, num_classes=3),
  ):
    assert not forward_lib.choose_forward(m, backend="cpu").folded
    with pytest.raises(ValueError, match="does not fold"):
      forward_lib.choose_forward(m, fold_batchnorm=True)
  vit = VisionTransformer(img_size=SIZE, patch_size=8, embed_dim=16, depth=1, num_heads=2)
  assert forward_lib.choose_forward(vit, backend="cpu").tag == "plain/xla"
  with pytest.raises(ValueError, match="encoder_forward='fast'"):
    cells_lib.load_encoder_bundle("state", "state", forward="fast")


def test_replayed_cell_gives_the_same_success(tmp_path):
  demo_dir = str(tmp_path / "demos")
  _demos(demo_dir)
  spec = _export_encoder(str(tmp_path / "encoder"))
  results = {}
  for fwd in ("deployed", "plain"):
    c = _config(demo_dir)
    c.encoder_forward = fwd
    work = str(tmp_path / fwd)
    counts = sweep.run_sweep(c, [("tiny", spec)], work, progress=False)
    assert counts["ran"] == 2
    results[fwd] = sorted(protocol.load_results(work), key=lambda r: r["cell"]["seed"])
  for a, b in zip(results["deployed"], results["plain"]):
    assert a["encoder_forward"] == "folded+winograd/xla" and b["encoder_forward"] == "plain/default"
    assert a["success_curve"] == b["success_curve"] and a["eval_successes"] == b["eval_successes"]
    np.testing.assert_allclose(a["loss_curve"], b["loss_curve"], rtol=1e-4)
  # The forward is not a cell setting (float rounding only): a plain run over the deployed
  # run's results skips them instead of refusing.
  c = _config(demo_dir)
  c.encoder_forward = "plain"
  assert sweep.run_sweep(c, [("tiny", spec)], str(tmp_path / "deployed"), progress=False) == {
    "total": 2,
    "skipped": 2,
    "ran": 0,
  }
