"""The one JPEG codec (records.encode_jpeg / decode_jpeg), checked against PIL's decoder."""

import io

import numpy as np
import pytest
from PIL import Image

from vipro_jax.data import records as rec


def _smooth_rgb(h=48, w=64):
  """A smooth image with distinct channels (so a channel swap or a bad decode shows)."""
  y, x = np.mgrid[0:h, 0:w]
  return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 60)], -1).astype(
    np.uint8
  )


def test_round_trip_matches_pil_and_keeps_channel_order():
  img = _smooth_rgb()
  jpg = rec.encode_jpeg(img, 95)
  assert jpg[:2] == b"\xff\xd8"  # a JPEG SOI marker
  ours = rec.decode_jpeg(jpg)
  pil = np.asarray(Image.open(io.BytesIO(jpg)).convert("RGB"))
  assert ours.shape == img.shape and ours.dtype == np.uint8
  assert np.abs(ours.astype(int) - img).max() <= 8
  assert np.abs(ours.astype(int) - pil).max() <= 2  # libjpeg builds may differ by rounding


def test_bgr_order_gives_the_same_file_and_pixels():
  img = _smooth_rgb()
  assert rec.encode_jpeg(img[..., ::-1], 90, bgr=True) == rec.encode_jpeg(img, 90)
  jpg = rec.encode_jpeg(img, 90)
  np.testing.assert_array_equal(rec.decode_jpeg(jpg, bgr=True), rec.decode_jpeg(jpg)[..., ::-1])


def test_quality_trades_size_for_error():
  rng = np.random.default_rng(0)
  img = np.clip(_smooth_rgb().astype(int) + rng.integers(-30, 30, (48, 64, 3)), 0, 255)
  img = img.astype(np.uint8)
  lo, hi = rec.encode_jpeg(img, 20), rec.encode_jpeg(img, 95)
  assert len(lo) < len(hi)
  err = [np.abs(rec.decode_jpeg(b).astype(int) - img).mean() for b in (lo, hi)]
  assert err[1] < err[0]


def test_reduced_decode_and_bad_input():
  jpg = rec.encode_jpeg(_smooth_rgb(), 90)
  assert rec.decode_jpeg(jpg, 2).shape == (24, 32, 3)
  with pytest.raises(ValueError, match="decode"):
    rec.decode_jpeg(b"not a jpeg")
  with pytest.raises(ValueError, match="decode"):
    rec.decode_jpeg(b"")
  with pytest.raises(ValueError, match="uint8"):
    rec.encode_jpeg(np.zeros((4, 4, 3), np.float32), 90)
  with pytest.raises(ValueError, match="quality"):
    rec.encode_jpeg(_smooth_rgb(), 0)
