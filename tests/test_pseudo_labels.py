"""vipro_jax.data.pseudo_labels and its entry point: every frame labelled in dataset order, top-1
equal to the PyTorch teacher's own argmax, k-means fallback, clear errors for a missing /
unreadable teacher."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from data_prep import build_egonet, egonet_lib
from tests.torch_resnet import TorchResNet, randomize_bn
from vipro_jax.data import fake_ego4d
from vipro_jax.data import loaders as L
from vipro_jax.data import pseudo_labels as PL
from vipro_jax.models import preprocess

CFG = egonet_lib.BuildConfig(short_side=48, jpeg_quality=95, shard_size=5)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("ego4d"))
  fake_ego4d.write_fake_ego4d(
    root, num_videos=3, seconds=4.0, bad_cases=False, narrations_per_video=3
  )
  out = str(tmp_path_factory.mktemp("egonet"))
  build_egonet.build(root, out, CFG, workers=1, progress=False, log=lambda *_: None)
  return out


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
  torch.manual_seed(0)
  net = randomize_bn(TorchResNet(18, num_classes=10, width=64)).eval()
  path = str(tmp_path_factory.mktemp("teacher") / "resnet18_fc10.pth")
  torch.save(net.state_dict(), path)
  return net, path


def test_classifier_teacher_labels_every_frame_like_pytorch(ds, teacher, tmp_path):
  net, path = teacher
  out = str(tmp_path / "labels")
  meta = PL.label_dataset(
    f"torchvision:resnet18:{path}", ds, out, topk=3, batch_size=8, image_size=32, progress=False
  )
  z = np.load(os.path.join(out, "labels.npz"))
  index = L.DatasetIndex(ds)
  want = [(str(r), f) for r in index.record_ids() for f in range(index.frames_per_record)]
  assert [(str(r), int(f)) for r, f in zip(z["record_ids"], z["frame_index"])] == want
  assert meta["num_classes"] == 10 and meta["num_rows"] == len(want)
  # Independent reference: the PyTorch teacher on the same frames.
  frames = np.concatenate(
    [b[2] for p in index.paths for b in PL.iter_shard_frames(p, meta["resize_size"], 32, 64)]
  )
  x = torch.tensor(np.asarray(preprocess.normalize(frames))).permute(0, 3, 1, 2)
  with torch.no_grad():
    probs = torch.softmax(net(x), dim=1).numpy()
  np.testing.assert_array_equal(z["top1"], probs.argmax(1))
  np.testing.assert_allclose(z["topk_prob"][:, 0], probs.max(1), rtol=1e-4, atol=1e-5)
  assert np.all(np.diff(z["topk_prob"], axis=1) <= 0)
  # The loaders join it by record id.
  joined = L.load_pseudo_labels(out, index)
  np.testing.assert_array_equal(joined["top1"], z["top1"])
  # Resumable: a re-run reuses the finished shard parts and writes the same labels.
  mtimes = {
    p: os.path.getmtime(os.path.join(out, "parts", p))
    for p in os.listdir(os.path.join(out, "parts"))
  }
  PL.label_dataset(
    f"torchvision:resnet18:{path}", ds, out, topk=3, batch_size=8, image_size=32, progress=False
  )
  assert mtimes == {p: os.path.getmtime(os.path.join(out, "parts", p)) for p in mtimes}
  np.testing.assert_array_equal(np.load(os.path.join(out, "labels.npz"))["top1"], z["top1"])


def test_spherical_kmeans_recovers_separated_clusters():
  rng = np.random.default_rng(0)
  centres = np.eye(4, 16) * 5
  x = np.concatenate([c + 0.3 * rng.standard_normal((30, 16)) for c in centres]).astype(np.float32)
  cent = PL.spherical_kmeans(jax.random.PRNGKey(0), x, 4, iters=10)
  assign = (PL.kmeans_logits(x, cent)).argmax(1).reshape(4, 30)
  assert all(len(set(row)) == 1 for row in assign) and len(set(assign[:, 0])) == 4


def test_kmeans_teacher_over_an_export(ds, tmp_path):
  from vipro_jax.models import get_model
  from vipro_jax.train.export import save_encoder

  model = get_model("resnet18", width=8)
  variables = jax.jit(model.init)(jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)))
  enc = str(tmp_path / "enc")
  save_encoder(enc, "resnet18", {"width": 8}, variables)
  out = str(tmp_path / "km")
  meta = PL.label_dataset(
    "kmeans:4",
    ds,
    out,
    kmeans_encoder=f"vipro:{enc}",
    topk=2,
    batch_size=8,
    image_size=32,
    progress=False,
  )
  z = np.load(os.path.join(out, "labels.npz"))
  assert meta["kind"] == "kmeans" and "deviation" in meta and meta["num_classes"] == 4
  assert z["topk_idx"].shape == (meta["num_rows"], 2) and z["top1"].max() < 4
  assert json.load(open(os.path.join(out, "labels.json")))["kmeans_encoder"] == f"vipro:{enc}"


def test_teacher_errors(ds, tmp_path):
  with pytest.raises(PL.TeacherError, match="not found.*resnet101"):
    PL.label_dataset(f"torchvision:resnet101:{tmp_path}/nope.pth", ds, str(tmp_path / "o"))
  junk = tmp_path / "junk.pth"
  junk.write_bytes(b"this is not a checkpoint")
  with pytest.raises(PL.TeacherError, match="unreadable"):
    PL.label_dataset(f"torchvision:resnet101:{junk}", ds, str(tmp_path / "o"))
  with pytest.raises(PL.TeacherError, match="kmeans_encoder"):
    PL.label_dataset("kmeans:8", ds, str(tmp_path / "o"))
  with pytest.raises(PL.TeacherError, match="not a classifier teacher"):
    PL.label_dataset("mocov3:/x.pth", ds, str(tmp_path / "o"))
  with pytest.raises(PL.TeacherError, match="integer"):
    PL.parse_teacher("kmeans:many")


def test_cli_missing_teacher_message(ds, tmp_path):
  r = subprocess.run(
    [
      sys.executable,
      "-m",
      "experiments.pseudo_labels",
      f"--teacher=torchvision:resnet101:{tmp_path}/missing.pth",
      f"--data={ds}",
      f"--output={tmp_path}/out",
    ],
    capture_output=True,
    text=True,
    cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    timeout=120,
  )
  assert r.returncode == 2
  assert "not found" in r.stderr and "torchvision:resnet101:FILE" in r.stderr
