"""Image-folder builder + labelled frame loader + the default (MiniLM) narration embedder."""

import os

import cv2
import numpy as np
import pytest

from data_prep import build_imagefolder, verify
from vipro_jax.data import loaders as L
from vipro_jax.data import records as rec

HOST = dict(process_index=0, process_count=1)
CLASSES = ["n01440764", "n01443537", "n01484850"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
  root = tmp_path_factory.mktemp("imgs")
  for c, name in enumerate(CLASSES):
    (root / name).mkdir()
    for i in range(5):
      img = np.zeros((60 + 10 * i, 80, 3), np.uint8)
      img[..., c] = 200  # class c -> channel c bright (BGR order on disk)
      ext = ".png" if i % 2 else ".JPEG"
      cv2.imwrite(str(root / name / f"img_{i}{ext}"), img)
  (root / CLASSES[0] / "broken.jpg").write_bytes(b"not an image")
  (root / CLASSES[1] / "notes.txt").write_text("ignored")
  return str(root)


def test_build_labels_verify_and_resume(folder, tmp_path):
  out = str(tmp_path / "out")
  m = build_imagefolder.build(
    folder, out, short_side=32, shard_size=4, workers=1, progress=False, log=lambda *_: None
  )
  assert m["classes"] == CLASSES
  assert m["counts"]["records_written"] == 15
  assert m["skip_reasons"] == {"image_unreadable": 1}
  assert m["per_class"] == {c: 5 for c in CLASSES}
  assert verify.verify(out, progress=False) == []
  recs = list(rec.iter_records(rec.shard_paths(out)))
  import tensorflow_datasets as tfds

  b = tfds.builder_from_directory(out)
  assert b.info.features["label"].names == CLASSES
  src = b.as_data_source()["train"]
  assert len(src) == 15 and [int(src[i]["label"]) for i in range(15)] == [r["label"] for r in recs]
  for r in recs:
    assert r["label_name"] == r["record_id"].split("/")[0] == CLASSES[r["label"]]
    img = rec.decode_jpeg(r["frames"][0])
    assert min(img.shape[:2]) == 32
    assert (
      int(np.argmax(img.reshape(-1, 3).mean(0)[::-1])) == r["label"]
    )  # RGB -> BGR channel = class
  # interrupted + resumed build is byte-identical
  part = str(tmp_path / "part")
  assert (
    build_imagefolder.build(
      folder,
      part,
      short_side=32,
      shard_size=4,
      workers=1,
      max_shards=2,
      progress=False,
      log=lambda *_: None,
    )
    is None
  )
  build_imagefolder.build(
    folder, part, short_side=32, shard_size=4, workers=2, progress=False, log=lambda *_: None
  )
  for s in m["shards"]:
    assert (
      open(os.path.join(out, s["file"]), "rb").read()
      == open(os.path.join(part, s["file"]), "rb").read()
    )


def test_frame_loader_gives_labels(folder, tmp_path):
  out = str(tmp_path / "out")
  build_imagefolder.build(
    folder, out, short_side=32, shard_size=4, workers=1, progress=False, log=lambda *_: None
  )
  batches = list(L.frame_loader(out, 5, 24, seed=0, num_epochs=1, with_ids=True, **HOST))
  assert len(batches) == 3
  for b in batches:
    assert b["label"].dtype == np.int32 and b["image"].shape == (5, 24, 24, 3)
    for img, lab, rid in zip(b["image"], b["label"], b["record_id"]):
      assert CLASSES[int(lab)] == str(rid).split("/")[0]
      assert int(np.argmax(img.reshape(-1, 3).mean(0)[::-1])) == int(lab)


def test_bad_input_dir(tmp_path):
  with pytest.raises(FileNotFoundError):
    build_imagefolder.build(str(tmp_path / "nope"), str(tmp_path / "o"), log=lambda *_: None)
  with pytest.raises(ValueError, match="no class sub-folders"):
    build_imagefolder.build(str(tmp_path), str(tmp_path / "o"), log=lambda *_: None)


@pytest.mark.slow
def test_minilm_embeddings_offline():
  """~15-25 s (torch + sentence-transformers import): the bundled encoder, offline."""
  from vipro_jax.data import text

  f = text.minilm_embed_fn()
  e = f(
    [
      "#C C picks up a knife",
      "#C C picks up the knife from the table",
      "#C C opens the fridge door",
    ]
  )
  assert e.shape == (3, 384) and e.dtype == np.float32
  np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, rtol=1e-5)
  assert e[0] @ e[1] > e[0] @ e[2]


def test_ctrl_c_mid_build_keeps_the_finished_shards_and_a_rerun_finishes(tmp_path):
  """A real SIGINT to the CLI while it waits on its last shard's input (a FIFO posing as an
  image: the build blocks there until the signal), then the same command again."""
  import signal
  import subprocess
  import sys
  import time

  root = tmp_path / "in"
  for c in ("a", "b"):
    (root / c).mkdir(parents=True)
    for i in range(2):
      cv2.imwrite(str(root / c / f"{i}.png"), np.full((40, 50, 3), 60 * i, np.uint8))
  fifo = root / "b" / "z.png"  # sorted last: shards 0 and 1 finish, shard 2 waits on it
  os.mkfifo(fifo)
  out = tmp_path / "out"
  repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  args = [
    sys.executable,
    "-m",
    "data_prep.build_imagefolder",
    f"--input_dir={root}",
    f"--output_dir={out}",
    "--shard_size=2",
    "--workers=1",
    "--short_side=16",
  ]
  # Bytes, not text: universal newlines would turn the progress bar's "\r" into line breaks.
  p = subprocess.Popen(args, cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
  names = [rec.shard_name("images", i, 3, "train") for i in range(3)]
  deadline = time.time() + 120
  while not all((out / f"{n}.json").exists() for n in names[:2]):
    assert p.poll() is None and time.time() < deadline, p.communicate()
    time.sleep(0.05)
  before = {n: os.stat(out / n).st_mtime_ns for n in names[:2]}
  time.sleep(0.3)  # into the FIFO's open(), where it waits
  p.send_signal(signal.SIGINT)
  err = p.communicate(timeout=60)[1].decode()
  assert p.returncode == 130, err
  assert "Traceback" not in err, err
  lines = [ln for ln in err.split("\n") if ln.strip() and not ln.startswith("\r")]  # not tqdm's
  assert lines == [
    f"build_imagefolder: interrupted; 2 of 3 shards are finished and kept in {out}; "
    f"to resume: python -m data_prep.build_imagefolder {' '.join(args[3:])}"
  ], err
  assert not (out / names[2]).exists() and not (out / rec.MANIFEST).exists()
  # The input is fixed (the FIFO becomes an image) and the same command finishes the build.
  fifo.unlink()
  cv2.imwrite(str(fifo), np.full((40, 50, 3), 200, np.uint8))
  r = subprocess.run(args, cwd=repo, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr
  assert "3 shards (2 already done)" in r.stdout
  assert {n: os.stat(out / n).st_mtime_ns for n in names[:2]} == before  # kept, not rebuilt
  assert rec.load_manifest(str(out))["counts"]["records_written"] == 5
  assert verify.verify(str(out), progress=False) == []
