"""Encoder specs: moco-v3, R3M and MDETR files in their projects' own formats against PyTorch
forwards, this project's exports, Scratch, the preprocessing, and every failure mode.

ResNet references come from ``tests/torch_resnet.py`` (torchvision layout, written from the paper);
each foreign file is assembled here the way its project saves it:
- moco-v3 ``main_moco.py``: ``{"epoch", "arch", "state_dict", "optimizer", "scaler"}`` with DDP keys
  ``module.base_encoder.*`` (projector MLP as ``fc.*``), ``module.momentum_encoder.*``,
  ``module.predictor.*``;
- R3M ``model.pt``: ``{"r3m": DataParallel state dict}`` with ``module.convnet.*`` (fc = Identity)
  and the language heads ``module.lang_enc.*`` / ``module.lang_rew.*``; R3M's forward takes
  [0, 255] pixels, divides by 255 and applies the ImageNet ``Normalize`` inside;
- MDETR: ``{"model", "model_ema", "optimizer", "epoch", "args": argparse.Namespace}``, the ResNet-101
  body under ``backbone.0.body.`` with FrozenBatchNorm2d (no ``num_batches_tracked``).
ResNets run at 64 px (32 px for ResNet-101) to keep compiles short; one jitted ResNet-50 forward
serves the moco-v3 and R3M checks.
"""

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from tests.torch_resnet import TorchResNet, randomize_bn
from vipro_jax.convert import (
  OFFICIAL_ENCODERS,
  SPEC_FORMS,
  CheckpointMismatchError,
  Preprocess,
  load_encoder,
  make_embed_fn,
  official_spec,
  parse_spec,
)
from vipro_jax.models.resnet import ResNet

MEAN, STD = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])


def rel_err(a, b):
  return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / (np.max(np.abs(b)) + 1e-12))


def nchw(x):
  return torch.from_numpy(np.ascontiguousarray(x, np.float32)).permute(0, 3, 1, 2).contiguous()


@pytest.fixture(scope="module")
def r50():
  return randomize_bn(TorchResNet(50, num_classes=None), seed=5).eval()


@pytest.fixture(scope="module")
def u8_64():
  return np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)


_R50_FWD = jax.jit(lambda v, x: ResNet(50).apply(v, x, train=False))  # compiled once for the module


def test_mocov3_file_matches_base_encoder(tmp_path, r50, u8_64):
  sd = {}
  for k, v in r50.state_dict().items():
    sd[f"module.base_encoder.{k}"] = v
    sd[f"module.momentum_encoder.{k}"] = torch.zeros_like(v)
  for enc in ("base_encoder", "momentum_encoder"):  # projector 2048-4096-256 in fc.*
    sd[f"module.{enc}.fc.0.weight"] = torch.zeros(4096, 2048)
    for j, n in ((1, 4096), (4, 256)):
      for s in ("weight", "bias", "running_mean", "running_var"):
        if not (j == 4 and s in ("weight", "bias")):  # last BN has no affine
          sd[f"module.{enc}.fc.{j}.{s}"] = torch.ones(n)
      sd[f"module.{enc}.fc.{j}.num_batches_tracked"] = torch.tensor(7)
    sd[f"module.{enc}.fc.3.weight"] = torch.zeros(256, 4096)
  sd["module.predictor.0.weight"] = torch.zeros(4096, 256)
  path = tmp_path / "r-50-100ep.pth.tar"
  torch.save(
    {
      "epoch": 100,
      "arch": "resnet50",
      "state_dict": sd,
      "optimizer": {"state": {}, "param_groups": [{"lr": 0.6, "params": [0, 1]}]},
      "scaler": {"scale": 65536.0},
    },
    path,
  )
  model, variables, pre = load_encoder(f"mocov3:{path}")
  assert isinstance(model, ResNet) and model.depth == 50 and model.num_classes is None
  assert pre == Preprocess()
  x = np.asarray(pre.normalize(u8_64))
  with torch.no_grad():
    ref = r50.features(nchw(x)).numpy()
  assert rel_err(_R50_FWD(variables, x), ref) < 1e-4


class TorchR3M(torch.nn.Module):
  """R3M's module layout: ``convnet`` (ResNet, fc = Identity) + language heads."""

  def __init__(self, convnet):
    super().__init__()
    self.convnet = convnet
    self.lang_enc = torch.nn.Linear(768, 768)
    self.lang_rew = torch.nn.Sequential(
      torch.nn.Linear(2 * 2048 + 768, 1024), torch.nn.ReLU(), torch.nn.Linear(1024, 1)
    )

  def forward(self, obs):  # obs: float [0, 255] NCHW at the input size (R3M's no-resize branch)
    obs = obs / 255.0
    obs = (obs - torch.tensor(MEAN, dtype=torch.float32)[:, None, None]) / torch.tensor(
      STD, dtype=torch.float32
    )[:, None, None]
    return self.convnet(obs)


def test_r3m_file_matches_r3m_forward_on_raw_pixels(tmp_path, r50, u8_64):
  r3m = TorchR3M(r50).eval()
  dp = {f"module.{k}": v for k, v in r3m.state_dict().items()}  # torch.nn.DataParallel keys
  path = tmp_path / "model.pt"
  torch.save({"r3m": dp, "optimizer": {"state": {}, "param_groups": []}}, path)
  model, variables, pre = load_encoder(f"r3m:{path}")
  assert model.depth == 50 and pre.value_range == 255.0
  with torch.no_grad():
    ref = r3m(nchw(u8_64.astype(np.float32))).numpy()  # raw [0, 255] pixels, as R3M takes them
  assert rel_err(_R50_FWD(variables, pre.normalize(u8_64)), ref) < 1e-4
  # the protocol's 256 px frames: R3M's Resize(256) is then the identity and CenterCrop(224) keeps [16:240]
  frames = np.random.default_rng(1).integers(0, 256, (1, 256, 256, 3), dtype=np.uint8)
  np.testing.assert_allclose(
    pre(frames), pre.normalize(frames[:, 16:240, 16:240]), rtol=0, atol=1e-6
  )


def test_mdetr_resnet101_backbone_under_its_prefix(tmp_path):
  r101 = randomize_bn(TorchResNet(101, num_classes=None), seed=6).eval()
  sd = {
    f"backbone.0.body.{k}": v
    for k, v in r101.state_dict().items()
    if not k.endswith("num_batches_tracked")
  }
  sd.update(
    {
      "transformer.encoder.layers.0.linear1.weight": torch.zeros(2048, 256),
      "input_proj.weight": torch.zeros(256, 2048, 1, 1),
      "class_embed.weight": torch.zeros(256, 256),
      "text_encoder.embeddings.word_embeddings.weight": torch.zeros(10, 768),
    }
  )
  path = tmp_path / "pretrained_resnet101_checkpoint.pth"
  torch.save(
    {
      "model": sd,
      "model_ema": dict(sd),
      "optimizer": {"state": {}},
      "epoch": 40,
      "args": argparse.Namespace(backbone="resnet101", lr=1e-4),
    },
    path,
  )
  model, variables, pre = load_encoder(official_spec("MDETR", str(path)))
  assert model.depth == 101 and pre == Preprocess()
  # torchvision's layout is forward-tested in test_convert_torchvision.py; here: every body tensor
  # arrives at its place (a ResNet-101 forward would cost a long compile)
  tsd = r101.state_dict()
  p, bs = variables["params"], variables["batch_stats"]
  np.testing.assert_array_equal(
    p["conv1"]["kernel"], tsd["conv1.weight"].numpy().transpose(2, 3, 1, 0)
  )
  np.testing.assert_array_equal(p["layer3_22"]["bn3"]["scale"], tsd["layer3.22.bn3.weight"].numpy())
  np.testing.assert_array_equal(
    bs["layer4_0"]["downsample_bn"]["var"], tsd["layer4.0.downsample.1.running_var"].numpy()
  )
  n_tensors = sum(1 for k in tsd if not k.endswith("num_batches_tracked"))
  assert len(jax.tree_util.tree_leaves(variables)) == n_tensors
  with pytest.raises(CheckpointMismatchError, match="missing keys"):
    load_encoder(f"torchvision:resnet50:{path}")  # wrong depth for this file


def test_torchvision_classifier_kept_for_a_teacher(tmp_path):
  r18 = TorchResNet(18, num_classes=10).eval()
  path = tmp_path / "resnet18-f37072fd.pth"
  torch.save(r18.state_dict(), path)
  model, variables, _ = load_encoder(f"torchvision:resnet18:{path}", num_classes=10)
  assert model.num_classes == 10
  np.testing.assert_array_equal(
    variables["params"]["fc"]["kernel"], r18.fc.weight.detach().numpy().T
  )
  _, feats_only, _ = load_encoder(
    f"torchvision:resnet18:{path}"
  )  # features: the classifier is dropped
  assert "fc" not in feats_only["params"]
  with pytest.raises(ValueError, match="num_classes"):
    load_encoder(f"r3m:{path}", num_classes=10)
  with pytest.raises(TypeError, match="unknown options"):
    load_encoder(f"torchvision:resnet18:{path}", img_size=32)


def test_vipro_export_and_scratch(tmp_path):
  from vipro_jax.train.export import save_encoder

  model = ResNet(18, width=8)
  shapes = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3))))
  rng = np.random.default_rng(3)  # random values without compiling an init
  variables = jax.tree_util.tree_map(
    lambda s: (0.5 + rng.random(s.shape)).astype(np.float32), shapes
  )
  save_encoder(str(tmp_path / "exp"), "resnet18", {"width": 8}, variables, {"method": "vipro"})
  m2, v2, pre = load_encoder(f"vipro:{tmp_path / 'exp'}")
  assert m2.width == 8 and pre == Preprocess()
  jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(dict(variables)), v2)
  # make_embed_fn: preprocess + frozen forward, the same numbers as doing it by hand
  pre_small = Preprocess(image_size=32, resize_size=36)
  frames = np.random.default_rng(4).integers(0, 256, (3, 40, 48, 3), dtype=np.uint8)
  emb = make_embed_fn(m2, v2, pre_small)(frames)
  assert emb.shape == (3, 64) and emb.dtype == jnp.float32
  np.testing.assert_allclose(emb, jax.jit(m2.apply)(v2, pre_small(frames)), rtol=1e-5, atol=1e-5)


def test_scratch_is_seeded():
  s0 = load_encoder("scratch:vit_tiny_patch16", seed=0, image_size=32)
  s0b = load_encoder("scratch:vit_tiny_patch16", seed=0, image_size=32)
  s1 = load_encoder("scratch:vit_tiny_patch16", seed=1, image_size=32)
  assert s0[2].image_size == 32
  k0, k0b, k1 = (s[1]["params"]["blocks_0"]["attn"]["qkv"]["kernel"] for s in (s0, s0b, s1))
  np.testing.assert_array_equal(k0, k0b)
  assert not np.allclose(k0, k1)


def test_preprocess_matches_torchvision_transform():
  """Resize(256) + CenterCrop(224) + Normalize as torchvision computes them on tensors
  (``F.interpolate(antialias=True)``, crop offset ``round((n - 224) / 2)``)."""
  frames = np.random.default_rng(5).integers(0, 256, (2, 300, 340, 3), dtype=np.uint8)
  pre = Preprocess()
  x = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
  nh, nw = 256, int(256 * 340 / 300)
  x = F.interpolate(x, size=(nh, nw), mode="bilinear", antialias=True, align_corners=False)
  top, left = int(round((nh - 224) / 2.0)), int(round((nw - 224) / 2.0))
  x = x[:, :, top : top + 224, left : left + 224] / 255.0
  ref = (
    (x - torch.tensor(MEAN, dtype=torch.float32)[:, None, None])
    / torch.tensor(STD, dtype=torch.float32)[:, None, None]
  ).permute(0, 2, 3, 1)
  out = pre(frames)
  assert out.shape == (2, 224, 224, 3)
  np.testing.assert_allclose(out, ref.numpy(), rtol=0, atol=1e-3)  # 1e-3 of a standardised pixel
  assert Preprocess.for_size(256).resize_size == 293 and Preprocess.for_size(224).resize_size == 256
  with pytest.raises(ValueError, match="NHWC"):
    pre(np.zeros((2, 3, 32, 32), np.uint8))


def test_bad_specs_and_files_fail_clearly(tmp_path, r50):
  for spec in ("resnet50", "imagenet:resnet50", "torchvision:resnet50", "mae:"):
    with pytest.raises(ValueError) as e:
      load_encoder(spec)
    assert all(form in str(e.value) for form in SPEC_FORMS), str(e.value)
  with pytest.raises(FileNotFoundError, match="nowhere.pth"):
    load_encoder("mocov3:/nowhere.pth")
  with pytest.raises(FileNotFoundError):
    load_encoder(f"vipro:{tmp_path / 'missing_dir'}")
  # an R3M file given as moco-v3: the error names the prefixes it looked for
  path = tmp_path / "model.pt"
  torch.save({"r3m": {f"module.convnet.{k}": v for k, v in r50.state_dict().items()}}, path)
  with pytest.raises(CheckpointMismatchError, match="module.base_encoder"):
    load_encoder(f"mocov3:{path}")
  # a torchvision file with a renamed tensor: missing and unexpected keys are both named
  sd = dict(r50.state_dict())
  sd["layer1.0.conv9.weight"] = sd.pop("layer1.0.conv2.weight")
  bad = tmp_path / "bad.pth"
  torch.save(sd, bad)
  with pytest.raises(CheckpointMismatchError) as e:
    load_encoder(f"torchvision:resnet50:{bad}")
  assert "layer1.0.conv2.weight" in str(e.value) and "layer1.0.conv9.weight" in str(e.value)


class _Payload:
  def __reduce__(self):
    return (os.system, ("echo pwned > /dev/null",))


def test_pickled_code_is_refused(tmp_path, r50):
  path = tmp_path / "evil.pth"
  torch.save(
    {
      "state_dict": {f"module.base_encoder.{k}": v for k, v in r50.state_dict().items()},
      "x": _Payload(),
    },
    path,
  )
  with pytest.raises(ValueError, match="weights_only") as e:
    load_encoder(f"mocov3:{path}")
  msg = str(e.value)
  # torch's own advice (re-run with weights_only=False, "will likely succeed") is not passed on.
  assert "will likely succeed" not in msg and "can still be loaded" not in msg
  assert (
    "never do that for a file you do not trust" in msg and "system" in msg
  )  # which global it names


def test_an_unknown_torchvision_arch_is_refused_before_the_file_is_read(tmp_path):
  with pytest.raises(ValueError, match=r"unknown torchvision arch 'resnet999'.*resnet50"):
    parse_spec(f"torchvision:resnet999:{tmp_path}/absent.pth")  # no file needed to say so


def test_official_rows_resolve_to_valid_specs():
  assert list(OFFICIAL_ENCODERS) == ["IN-sup", "MDETR", "CLIP", "MAE", "MVP", "MoCo-v3", "R3M"]
  kinds = {row: parse_spec(official_spec(row, "/ckpt/file.pth"))[0] for row in OFFICIAL_ENCODERS}
  assert kinds == {
    "IN-sup": "torchvision",
    "MDETR": "torchvision",
    "CLIP": "clip",
    "MAE": "mae",
    "MVP": "mvp",
    "MoCo-v3": "mocov3",
    "R3M": "r3m",
  }
  assert parse_spec(official_spec("MDETR", "/c.pth")) == ("torchvision", ("resnet101", "/c.pth"))
  assert official_spec("Vi-PRoM", "/runs/x") == "vipro:/runs/x"
  with pytest.raises(ValueError, match="IN-sup"):
    official_spec("DINO", "/x")
