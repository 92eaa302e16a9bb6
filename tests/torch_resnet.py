"""The plain-PyTorch ResNet reference (it lives in experiments/benchmarks, which benchmarks may
import; tests import it from here)."""

from experiments.benchmarks.torch_resnet import (  # noqa: F401
  STAGES,
  BasicBlock,
  Bottleneck,
  TorchResNet,
  randomize_bn,
)
