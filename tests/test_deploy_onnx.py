"""The ONNX Runtime backend of ``experiments.benchmarks.deploy_latency``: the exported PyTorch step
acts as PyTorch eager and as the project's `Policy` on the same weights."""

import numpy as np
import pytest

pytest.importorskip("onnxruntime")


@pytest.mark.slow  # an ONNX export and a Policy compile: ~20 s quiet, over a minute under load
def test_onnxruntime_step_acts_like_torch_and_the_policy():
  import torch

  from experiments.benchmarks import deploy_latency as dl
  from experiments.benchmarks.torch_resnet import TorchResNet, randomize_bn
  from vipro_jax.convert.spec import Preprocess
  from vipro_jax.convert.torchvision import load_resnet
  from vipro_jax.deploy import Policy

  frame, crop, hidden = 40, 32, (16, 16)
  tm = randomize_bn(TorchResNet(18, num_classes=None, width=8)).eval()
  model, variables = load_resnet(tm.state_dict(), arch="resnet18", num_classes=None, width=8)
  head_vars = dl._head_variables(tm.num_features + 3, hidden, 2)
  pre = Preprocess(image_size=crop, resize_size=frame)
  mean = torch.tensor(pre.mean).view(1, 3, 1, 1)
  std = torch.tensor(pre.std).view(1, 3, 1, 1)
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 256, (3, frame, frame, 3), dtype=np.uint8)
  proprio = rng.standard_normal((3, 3)).astype(np.float32)
  step = dl._torch_module(tm, dl._torch_head(head_vars, [*hidden, 2]), mean, std, crop, frame)
  with torch.inference_mode():
    want = step(torch.from_numpy(frames), torch.from_numpy(proprio)).numpy()
  run = dl._onnx_session(step, frames, proprio, threads=1)
  got = run(frames, proprio)
  assert got.shape == (3, 2) and np.abs(want).max() > 0
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(run(frames[:1], proprio[:1]), want[:1], rtol=1e-5, atol=1e-6)
  policy = Policy(
    model,
    variables,
    pre,
    head_vars,
    cameras=["cam"],
    proprio_dim=3,
    action_low=-1.0,
    action_high=1.0,
    head_hidden=hidden,
    image_size=frame,
  )
  np.testing.assert_allclose(policy.act_batch({"cam": frames}, proprio), want, atol=2e-5)
