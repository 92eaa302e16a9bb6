"""ResNet encoder behaviour that the importer test does not cover."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vipro_jax.models import get_model, list_models
from vipro_jax.models.preprocess import normalize, resize_center_crop


@pytest.mark.parametrize(
  "arch,features",
  [("resnet10", 64), ("resnet18", 64), ("resnet34", 64), ("resnet50", 256), ("resnet101", 256)],
)
def test_feature_sizes_at_small_width(arch, features):
  model = get_model(arch, width=8)
  shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((2, 32, 32, 3))))
  out = jax.eval_shape(lambda v: model.apply(v, jnp.zeros((2, 32, 32, 3))), shapes)
  assert out.shape == (2, features) == (2, model.num_features)
  assert get_model(arch).num_features == features * 8
  blocks = {
    k.split("_")[0] + "_" + k.split("_")[1] for k in shapes["params"] if k.startswith("layer")
  }
  want = {"resnet10": 4, "resnet18": 8, "resnet34": 16, "resnet50": 16, "resnet101": 33}[arch]
  assert len(blocks) == want


def test_zero_init_last_bn_makes_blocks_identity_at_init():
  x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 32, 32, 3)), jnp.float32)
  m0 = get_model("resnet18", width=8, zero_init_last_bn=True)
  v0 = m0.init(jax.random.PRNGKey(0), x)
  assert float(jnp.abs(v0["params"]["layer1_0"]["bn2"]["scale"]).max()) == 0.0
  assert float(jnp.abs(v0["params"]["bn1"]["scale"]).min()) == 1.0


def test_bfloat16_compute_keeps_float32_params_and_outputs():
  x = jnp.asarray(np.random.default_rng(0).standard_normal((2, 32, 32, 3)), jnp.float32)
  m32, m16 = get_model("resnet18", width=8), get_model("resnet18", width=8, dtype=jnp.bfloat16)
  v = m32.init(jax.random.PRNGKey(0), x)
  assert all(
    p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(m16.init(jax.random.PRNGKey(0), x))
  )
  a, b = m32.apply(v, x), m16.apply(v, x)
  assert b.dtype == jnp.float32
  assert float(jnp.abs(a - b).max() / jnp.abs(a).max()) < 0.05


def test_bad_inputs_are_named():
  with pytest.raises(ValueError, match="resnet18"):
    get_model("resnet19")
  model = get_model("resnet18", width=8)
  with pytest.raises(ValueError, match="NHWC"):
    model.init(jax.random.PRNGKey(0), jnp.zeros((2, 3, 32, 32)))
  assert "resnet50" in list_models()


def test_preprocess_normalize_and_center_crop():
  img = np.full((1, 300, 400, 3), 255, np.uint8)
  x = normalize(img)
  np.testing.assert_allclose(
    np.asarray(x[0, 0, 0]),
    (1 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]),
    rtol=1e-6,
  )
  y = resize_center_crop(
    np.arange(2 * 256 * 256 * 3, dtype=np.float32).reshape(2, 256, 256, 3), 256, 224
  )
  assert y.shape == (2, 224, 224, 3)
  np.testing.assert_array_equal(
    np.asarray(y[0, 0, 0]),
    np.arange(2 * 256 * 256 * 3, dtype=np.float32).reshape(2, 256, 256, 3)[0, 16, 16],
  )
