"""atomic_io: the content lands whole, no temporary file is left, a failed write keeps the old file."""

import json
import os
import stat

import numpy as np
import pytest

from vipro_jax import atomic_io


def test_writers_put_the_content_and_leave_no_temporary(tmp_path):
  d = tmp_path / "sub"  # created on demand
  atomic_io.write_bytes(str(d / "a.bin"), b"\x00\x01abc")
  atomic_io.write_text(str(d / "b.txt"), "héllo\n")
  atomic_io.write_json(str(d / "c.json"), {"b": 1, "a": [1, 2]}, sort_keys=True)
  atomic_io.write_with(str(d / "d.npy"), lambda t: np.save(t, np.arange(5)))
  assert (d / "a.bin").read_bytes() == b"\x00\x01abc"
  assert (d / "b.txt").read_text(encoding="utf-8") == "héllo\n"
  assert (d / "c.json").read_text() == '{"a": [1, 2], "b": 1}'
  np.testing.assert_array_equal(np.load(d / "d.npy"), np.arange(5))  # np.save kept the name
  assert sorted(os.listdir(d)) == ["a.bin", "b.txt", "c.json", "d.npy"]
  assert stat.S_IMODE(os.stat(d / "a.bin").st_mode) == 0o644


def test_replace_overwrites_an_existing_file(tmp_path):
  p = str(tmp_path / "x.json")
  atomic_io.write_json(p, {"v": 1})
  atomic_io.write_json(p, {"v": 2})
  assert json.load(open(p)) == {"v": 2}
  assert os.listdir(tmp_path) == ["x.json"]


def test_failure_mid_write_keeps_the_old_file(tmp_path):
  p = str(tmp_path / "state.json")
  atomic_io.write_json(p, {"v": "old"})

  def half_then_fail(tmp):
    with open(tmp, "w") as f:
      f.write('{"v": "ne')
    raise RuntimeError("killed mid-write")

  with pytest.raises(RuntimeError, match="mid-write"):
    atomic_io.write_with(p, half_then_fail)
  with pytest.raises(TypeError):  # not serialisable: json.dump fails after writing a prefix
    atomic_io.write_json(p, {"v": object()})
  assert json.load(open(p)) == {"v": "old"}
  assert os.listdir(tmp_path) == ["state.json"]


def test_failure_on_a_new_path_leaves_nothing(tmp_path):
  with pytest.raises(ValueError):
    with atomic_io.atomic_path(str(tmp_path / "never.bin")) as tmp:
      open(tmp, "wb").write(b"partial")
      raise ValueError("boom")
  assert os.listdir(tmp_path) == []
