"""grain loaders over a small EgoNet build: shapes, determinism, sharding, order labels, joins."""

import os

import cv2
import numpy as np
import pytest

from data_prep import build_egonet, egonet_lib
from vipro_jax.data import fake_ego4d, text
from vipro_jax.data import loaders as L
from vipro_jax.data import records as rec

# Both narration passes: 4 videos x (4 + 1) = 20 clips, as the counts below assume.
CFG = egonet_lib.BuildConfig(short_side=48, jpeg_quality=95, shard_size=5, narration_pass="both")
HOST = dict(process_index=0, process_count=1)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("ego4d"))
  fake_ego4d.write_fake_ego4d(
    root, num_videos=4, seconds=4.0, bad_cases=False, narrations_per_video=4
  )
  out = str(tmp_path_factory.mktemp("egonet"))
  build_egonet.build(root, out, CFG, workers=1, progress=False, log=lambda *_: None)
  return out


def _records(out):
  return {r["clip_id"]: r for r in rec.iter_records(rec.shard_paths(out))}


def _take(it, n):
  return [next(it) for _ in range(n)]


def test_frame_loader_epoch_covers_every_frame_once(ds):
  recs = _records(ds)
  n = 3 * len(recs)  # 20 clips x 3 frames
  it = L.frame_loader(ds, 4, 32, seed=0, num_epochs=1, with_ids=True, **HOST)
  batches = list(it)
  assert len(batches) == n // 4
  b = batches[0]
  assert b["image"].shape == (4, 32, 32, 3) and b["image"].dtype == np.uint8
  seen = [(i, int(f)) for b in batches for i, f in zip(b["record_id"], b["frame_index"])]
  assert sorted(seen) == sorted((c, f) for c in recs for f in range(3))


def test_frame_loader_center_crop_matches_reference(ds):
  recs = _records(ds)
  # stored short side 48: a pure crop, exactly the stored pixels
  b = next(L.frame_loader(ds, 2, 40, seed=1, resize_size=48, crop="center", with_ids=True, **HOST))
  for img, rid, f in zip(b["image"], b["record_id"], b["frame_index"]):
    ref = rec.decode_jpeg(recs[str(rid)]["frames"][int(f)])  # 48x64
    np.testing.assert_array_equal(img, ref[4:44, 12:52])
  # with a resize: close to OpenCV's area resize of the stored frame
  b = next(L.frame_loader(ds, 2, 40, seed=1, crop="center", with_ids=True, **HOST))
  for img, rid, f in zip(b["image"], b["record_id"], b["frame_index"]):
    ref = rec.decode_jpeg(recs[str(rid)]["frames"][int(f)])
    ref = cv2.resize(ref, (53, 40), interpolation=cv2.INTER_AREA)
    assert np.abs(img.astype(int) - ref[:, 6:46]).mean() < 3.0


def test_determinism_seed_and_epochs(ds):
  a = _take(
    L.frame_loader(ds, 4, 32, seed=3, with_ids=True, **HOST), 20
  )  # 20 batches = 80 > 60 frames
  b = _take(L.frame_loader(ds, 4, 32, seed=3, with_ids=True, **HOST), 20)
  c = _take(L.frame_loader(ds, 4, 32, seed=4, with_ids=True, **HOST), 20)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x["image"], y["image"])
  assert any((x["record_id"] != y["record_id"]).any() for x, y in zip(a, c))
  ids = [(r, int(f)) for x in a for r, f in zip(x["record_id"], x["frame_index"])]
  epoch1, epoch2 = ids[:60], ids[60:]
  assert len(set(epoch1)) == 60 and epoch2 != epoch1[:20]  # repeats forever, reshuffled each epoch


def test_per_host_shards_are_disjoint_and_complete(ds):
  got = []
  for pi in range(2):
    it = L.frame_loader(
      ds, 2, 32, seed=0, num_epochs=1, with_ids=True, process_index=pi, process_count=2
    )
    got.append({(r, int(f)) for b in it for r, f in zip(b["record_id"], b["frame_index"])})
  assert not got[0] & got[1]
  assert len(got[0] | got[1]) == 60


def test_clip_loader_order_labels_undo_the_shuffle(ds):
  recs = _records(ds)
  b = next(L.clip_loader(ds, 6, 32, 3, seed=0, crop="center", with_ids=True, **HOST))
  assert b["frames"].shape == (6, 3, 32, 32, 3) and b["order"].dtype == np.int32
  assert any((o != np.arange(3)).any() for o in b["order"])
  for frames, order, rid in zip(b["frames"], b["order"], b["record_id"]):
    assert sorted(order) == [0, 1, 2]
    codes = [fake_ego4d.decode_frame_code(f) for f in frames]
    want = [round(t * 30) % 27 for t in recs[str(rid)]["frame_times"]]  # temporal order
    assert [codes[i] for i in np.argsort(order)] == want
    assert [want[o] for o in order] == codes


def test_clip_loader_two_of_three_frames_in_order(ds):
  b = next(L.clip_loader(ds, 4, 32, 2, seed=5, crop="center", **HOST))
  assert b["frames"].shape == (4, 2, 32, 32, 3)
  for frames, order in zip(b["frames"], b["order"]):
    codes = np.array([fake_ego4d.decode_frame_code(f) for f in frames])[np.argsort(order)]
    assert codes[0] < codes[1] or codes[1] < 5  # increasing (mod 27 wrap for late frames)


def _write_labels(ds, tmp_path, k=3, classes=10):
  ids = L.DatasetIndex(ds).record_ids()
  rids, fidx, top1 = [], [], []
  for r in ids:
    for f in range(3):
      rids.append(r)
      fidx.append(f)
      top1.append((sum(map(ord, r)) + 7 * f) % classes)
  top1 = np.asarray(top1, np.int32)
  topk = np.stack([top1, (top1 + 1) % classes, (top1 + 2) % classes], 1).astype(np.int32)
  prob = np.tile(np.asarray([[0.6, 0.3, 0.1]], np.float32), (len(top1), 1))
  perm = np.random.default_rng(0).permutation(len(top1))  # file order independent of dataset order
  d = tmp_path / "pl"
  d.mkdir()
  np.savez(
    d / "labels.npz",
    record_ids=np.asarray(rids)[perm],
    frame_index=np.asarray(fidx)[perm],
    top1=top1[perm],
    topk_idx=topk[perm],
    topk_prob=prob[perm],
  )
  (d / "labels.json").write_text('{"num_classes": %d}' % classes)
  return str(d), lambda r, f: (sum(map(ord, r)) + 7 * f) % classes


def test_pseudo_labels_join_by_record_id(ds, tmp_path):
  d, truth = _write_labels(ds, tmp_path)
  b = next(L.frame_loader(ds, 8, 32, seed=0, pseudo_labels=d, with_ids=True, **HOST))
  assert [int(x) for x in b["pseudo_label"]] == [
    truth(str(r), int(f)) for r, f in zip(b["record_id"], b["frame_index"])
  ]
  b = next(
    L.frame_loader(ds, 8, 32, seed=0, pseudo_labels=d, pseudo_mode="soft", with_ids=True, **HOST)
  )
  assert b["pseudo_probs"].shape == (8, 10)
  np.testing.assert_allclose(b["pseudo_probs"].sum(1), 1.0, rtol=1e-6)
  assert [int(x) for x in b["pseudo_probs"].argmax(1)] == [
    truth(str(r), int(f)) for r, f in zip(b["record_id"], b["frame_index"])
  ]
  c = next(L.clip_loader(ds, 4, 32, 3, seed=0, pseudo_labels=d, with_ids=True, **HOST))
  for lab, fl, order, r in zip(
    c["pseudo_label"], c["frame_pseudo_label"], c["order"], c["record_id"]
  ):
    assert int(lab) == truth(str(r), 1)
    assert [int(x) for x in fl] == [truth(str(r), int(o)) for o in order]
  c = next(
    L.clip_loader(ds, 4, 32, 3, seed=0, pseudo_labels=d, pseudo_mode="soft", with_ids=True, **HOST)
  )
  assert c["pseudo_probs"].shape == (4, 10)
  assert [int(x) for x in c["pseudo_probs"].argmax(1)] == [truth(str(r), 1) for r in c["record_id"]]


def test_pseudo_labels_unknown_id_is_an_error(ds, tmp_path):
  np.savez(
    tmp_path / "labels.npz",
    record_ids=np.asarray(["nope"]),
    frame_index=np.asarray([0]),
    top1=np.asarray([1], np.int32),
  )
  with pytest.raises(ValueError, match="not in"):
    L.frame_loader(ds, 2, 32, seed=0, pseudo_labels=str(tmp_path), **HOST)


def _fake_embed(texts):
  return np.stack(
    [np.frombuffer(t.ljust(16)[:16].encode(), np.uint8).astype(np.float32) for t in texts]
  )


def test_r3m_loader_language_and_times(ds):
  recs = _records(ds)
  it = L.r3m_loader(ds, 4, 32, seed=0, embed_fn=_fake_embed, with_ids=True, **HOST)
  assert os.path.isfile(os.path.join(ds, text.CACHE))
  b = next(it)
  assert b["frames"].shape == (4, 5, 32, 32, 3) and b["lang"].shape == (4, 16)
  for times, idx, lang, rid, vi in zip(
    b["times"], b["frame_index"], b["lang"], b["record_id"], b["video_index"]
  ):
    r = recs[str(rid)]
    # R3M's draws on a 3-frame clip: start 0, s0 = 0 < s1 = 1 <= s2, end never the last frame
    assert idx[0] == 0 and idx[1] < idx[2] <= idx[3] and idx[4] < 2
    np.testing.assert_allclose(times, np.asarray(r["frame_times"])[idx], rtol=1e-6)
    np.testing.assert_array_equal(lang, _fake_embed([r["narration"]])[0])
    assert int(vi) == int(r["video_uid"].split("_")[1])  # good_000..good_003 -> 0..3


def test_iterator_state_is_checkpointable(ds):
  it = L.frame_loader(ds, 4, 32, seed=2, with_ids=True, **HOST)
  _take(it, 7)
  state = it.get_state()
  want = _take(it, 3)
  it2 = L.frame_loader(ds, 4, 32, seed=2, with_ids=True, **HOST)
  it2.set_state(state)
  for x, y in zip(want, _take(it2, 3)):
    np.testing.assert_array_equal(x["image"], y["image"])
    np.testing.assert_array_equal(x["record_id"], y["record_id"])


def test_worker_processes_give_the_same_batches(ds):
  a = _take(L.frame_loader(ds, 4, 32, seed=9, with_ids=True, **HOST), 4)
  it = L.frame_loader(ds, 4, 32, seed=9, with_ids=True, num_workers=1, **HOST)
  b = _take(it, 4)
  it.close()
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x["image"], y["image"])


def test_bad_arguments(ds, tmp_path):
  with pytest.raises(FileNotFoundError, match="manifest.json"):
    L.frame_loader(str(tmp_path), 2, 32, seed=0, **HOST)
  with pytest.raises(ValueError, match="num_frames"):
    L.clip_loader(ds, 2, 32, 4, seed=0, **HOST)
  with pytest.raises(ValueError, match="fewer than batch_size"):
    L.frame_loader(ds, 1000, 32, seed=0, **HOST)


def test_labelling_pass_sees_every_frame_in_dataset_order(ds):
  batches = list(
    L.frame_loader(
      ds,
      7,
      32,
      seed=0,
      num_epochs=1,
      shuffle=False,
      drop_remainder=False,
      crop="center",
      with_ids=True,
      **HOST,
    )
  )
  assert [len(b["image"]) for b in batches] == [7] * 8 + [4]
  seen = [(str(r), int(f)) for b in batches for r, f in zip(b["record_id"], b["frame_index"])]
  ids = L.DatasetIndex(ds).record_ids()
  assert seen == [(str(r), f) for r in ids for f in range(3)]


# ----------------------------------------------------------------- whole frames, masks, R3M draws


def test_full_frames_come_padded_with_their_true_size(ds):
  recs = _records(ds)
  b = next(L.frame_loader(ds, 4, 32, seed=0, resize_size=48, crop="none", with_ids=True, **HOST))
  assert b["image"].shape == (4, 48, 86, 3) and b["image_hw"].dtype == np.int32  # (48, 48 x 16/9)
  for img, hw, rid, f in zip(b["image"], b["image_hw"], b["record_id"], b["frame_index"]):
    ref = rec.decode_jpeg(recs[str(rid)]["frames"][int(f)])  # the stored 48 x 64 frame
    assert list(hw) == [48, 64]
    np.testing.assert_array_equal(img[:, :64], ref)
    np.testing.assert_array_equal(img[:, 64:], np.repeat(ref[:, 63:64], 22, axis=1))  # edge pad
  # A frame larger than frame_shape is shrunk to fit, aspect kept.
  b = next(
    L.frame_loader(
      ds, 2, 32, seed=0, resize_size=48, crop="none", frame_shape=(40, 40), with_ids=True, **HOST
    )
  )
  assert b["image"].shape == (2, 40, 40, 3)
  for img, hw, rid, f in zip(b["image"], b["image_hw"], b["record_id"], b["frame_index"]):
    assert list(hw) == [30, 40]
    ref = cv2.resize(
      rec.decode_jpeg(recs[str(rid)]["frames"][int(f)]), (40, 30), interpolation=cv2.INTER_AREA
    )
    np.testing.assert_array_equal(img[:30], ref)
  c = next(L.clip_loader(ds, 3, 32, 3, seed=0, resize_size=48, crop="none", **HOST))
  assert c["frames"].shape == (3, 3, 48, 86, 3) and c["image_hw"].tolist() == [[48, 64]] * 3
  with pytest.raises(ValueError, match="crop="):
    L.frame_loader(ds, 2, 32, seed=0, crop="middle", **HOST)


def test_clip_pseudo_labels_missing_frames_are_masked_not_minus_one(ds, tmp_path):
  d, truth = _write_labels(ds, tmp_path)
  z = dict(np.load(os.path.join(d, "labels.npz")))
  keep = z["frame_index"] != 2  # the last frame of every clip has no label
  np.savez(os.path.join(d, "labels.npz"), **{k: v[keep] for k, v in z.items()})
  c = next(L.clip_loader(ds, 6, 32, 3, seed=0, pseudo_labels=d, with_ids=True, **HOST))
  for lab, m, order, r, pl, pm in zip(
    c["frame_pseudo_label"],
    c["frame_pseudo_mask"],
    c["order"],
    c["record_id"],
    c["pseudo_label"],
    c["pseudo_mask"],
  ):
    assert [bool(x) for x in m] == [int(o) != 2 for o in order]
    assert [int(x) for x in lab] == [truth(str(r), int(o)) if o != 2 else 0 for o in order]
    assert bool(pm) and int(pl) == truth(str(r), 1)  # the middle frame is labelled
  assert c["frame_pseudo_label"].min() >= 0
  s = next(L.clip_loader(ds, 4, 32, 3, seed=0, pseudo_labels=d, pseudo_mode="soft", **HOST))
  assert s["frame_pseudo_probs"].shape == (4, 3, 10)
  np.testing.assert_allclose(s["frame_pseudo_probs"].sum(-1), s["frame_pseudo_mask"], atol=1e-6)


def _r3m_reference(n, rng, alpha=0.2):
  """R3M's `R3MBuffer._sample` frame draws (1-based file indices there) -> 0-based indices."""
  start_ind = rng.integers(1, 2 + int(alpha * n))
  end_ind = rng.integers(int((1 - alpha) * n) - 1, n)
  s1_ind = rng.integers(2, n)
  s0_ind = rng.integers(1, s1_ind)
  s2_ind = rng.integers(s1_ind, n + 1)
  return [start_ind - 1, s0_ind - 1, s1_ind - 1, s2_ind - 1, end_ind - 1]


def test_r3m_frame_draws_follow_r3m():
  for n in (3, 10, 30):
    a, b = np.random.default_rng(n), np.random.default_rng(n)
    draws = np.array([L.r3m_frame_indices(n, a) for _ in range(2000)])
    assert draws.tolist() == [_r3m_reference(n, b) for _ in range(2000)]
    start, s0, s1, s2, end = draws.T
    assert np.all((s0 < s1) & (s1 <= s2) & (s2 <= n - 1) & (s0 >= 0))
    assert start.max() == int(0.2 * n) and end.min() == int(0.8 * n) - 2 and end.max() == n - 2
    if n >= 10:
      assert (s1 == s2).any() and len(set(map(tuple, draws[:, 1:4]))) > 20
  with pytest.raises(ValueError, match=">= 3 frames"):
    L.r3m_frame_indices(2, np.random.default_rng(0))


@pytest.fixture(scope="module")
def ds10(tmp_path_factory):
  root = str(tmp_path_factory.mktemp("ego4d10"))
  fake_ego4d.write_fake_ego4d(
    root, num_videos=2, seconds=3.0, bad_cases=False, narrations_per_video=3
  )
  out = str(tmp_path_factory.mktemp("egonet10"))
  cfg = egonet_lib.BuildConfig(short_side=32, jpeg_quality=95, temporal_stride=3)
  build_egonet.build(root, out, cfg, workers=1, progress=False, log=lambda *_: None)
  return out


def test_r3m_loader_on_a_dense_build(ds10, ds):
  recs = _records(ds10)
  it = L.r3m_loader(
    ds10,
    4,
    32,
    seed=1,
    embed_fn=_fake_embed,
    crop="none",
    min_clip_frames=10,
    with_ids=True,
    **HOST,
  )
  for b in (next(it), next(it)):
    assert b["frames"].shape == (4, 5, 32, 57, 3) and b["image_hw"].tolist() == [[32, 43]] * 4
    for frames, idx, times, rid in zip(b["frames"], b["frame_index"], b["times"], b["record_id"]):
      r = recs[str(rid)]
      assert 0 <= idx[0] <= 2 and 6 <= idx[4] <= 8 and idx[1] < idx[2] <= idx[3] <= 9
      np.testing.assert_allclose(times, np.asarray(r["frame_times"])[idx], rtol=1e-6)
      for f, i in zip(frames, idx):  # the frame drawn is the stored frame of that index
        np.testing.assert_array_equal(f[:, :43], rec.decode_jpeg(r["frames"][int(i)]))
  with pytest.raises(ValueError, match="denser --stride"):
    L.r3m_loader(ds, 4, 32, seed=0, embed_fn=_fake_embed, min_clip_frames=10, **HOST)
