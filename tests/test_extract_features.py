"""vipro_jax.evaluation.features.extract_features: one ordered pass over a tiny EgoNet build,
checked against a direct `make_embed_fn` call on independently decoded frames; clear errors on bad
inputs."""

import json

import numpy as np
import pytest

from data_prep import build_egonet, egonet_lib
from vipro_jax.convert import load_encoder, make_embed_fn
from vipro_jax.data import fake_ego4d
from vipro_jax.data import records as rec
from vipro_jax.evaluation.features import extract_features

CFG = egonet_lib.BuildConfig(short_side=48, jpeg_quality=95, shard_size=3)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("ego4d"))
  fake_ego4d.write_fake_ego4d(
    root, num_videos=2, seconds=3.0, bad_cases=False, narrations_per_video=3
  )
  out = str(tmp_path_factory.mktemp("egonet"))
  build_egonet.build(root, out, CFG, workers=1, progress=False, log=lambda *_: None)
  return out


def _reference_frames(data_dir, size):
  """Every stored frame in dataset order, decoded with OpenCV, short side -> size, centre square."""
  ids, fidx, imgs = [], [], []
  for r in rec.iter_records(rec.shard_paths(data_dir)):
    for f, jpg in enumerate(r["frames"]):
      img = rec.resize_short_side(rec.decode_jpeg(jpg), size)
      h, w = img.shape[:2]
      y, x = (h - size) // 2, (w - size) // 2
      imgs.append(img[y : y + size, x : x + size])
      ids.append(rec.record_id(r))
      fidx.append(f)
  return np.asarray(ids), np.asarray(fidx), np.stack(imgs)


def test_features_match_direct_embedding(ds, tmp_path):
  out = str(tmp_path / "sub" / "feats.npz")
  # batch 5 over 3k frames: a padded last batch
  res = extract_features("scratch:resnet18", ds, out, batch_size=5, progress=False)
  z = np.load(out)
  assert set(z.files) == {"record_ids", "frame_index", "features", "meta"}
  ids, fidx, imgs = _reference_frames(ds, 256)
  assert len(ids) % 5 != 0 and len(ids) >= 6
  np.testing.assert_array_equal(z["record_ids"], ids)
  np.testing.assert_array_equal(z["frame_index"], fidx)
  assert z["features"].shape == (len(ids), 512) and z["features"].dtype == np.float32
  model, variables, pre = load_encoder("scratch:resnet18")
  ref = np.asarray(make_embed_fn(model, variables, pre)(imgs))
  np.testing.assert_allclose(z["features"], ref, rtol=2e-4, atol=2e-4 * np.abs(ref).max())
  # frames differ, so features differ (not a constant output)
  assert np.abs(ref[0] - ref[1]).max() > 1e-3 * np.abs(ref).max()
  meta = json.loads(str(z["meta"]))
  assert meta["encoder"] == "scratch:resnet18" and meta["num_frames"] == len(ids)
  assert meta["preprocess"]["image_size"] == 224 and meta["num_features"] == 512
  np.testing.assert_array_equal(res["features"], z["features"])


def test_bad_spec_and_paths(ds, tmp_path):
  out = str(tmp_path / "f.npz")
  with pytest.raises(ValueError, match="Valid forms"):
    extract_features("nonsense:resnet18", ds, out)
  with pytest.raises(ValueError, match="Valid forms"):
    extract_features("resnet18", ds, out)
  with pytest.raises(FileNotFoundError, match="no such directory"):
    extract_features("scratch:resnet18", str(tmp_path / "missing"), out)
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match="not a record build"):
    extract_features("scratch:resnet18", str(tmp_path / "empty"), out)
  with pytest.raises(ValueError, match=".npz"):
    extract_features("scratch:resnet18", ds, str(tmp_path / "f.txt"))
  with pytest.raises(FileNotFoundError):
    extract_features("mocov3:" + str(tmp_path / "nope.pth.tar"), ds, out)
