"""A torchvision-layout ResNet in plain PyTorch: the independent reference for the importer tests
and the PyTorch side of the benchmarks.

torchvision itself does not install beside this machine's torch, so the reference is written here
from the published architecture (He et al. 2016; torchvision's v1.5 variant with the stride in the
3x3 conv of the bottleneck). Its ``state_dict()`` keys are torchvision's.
"""

import torch
from torch import nn

STAGES = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}


class BasicBlock(nn.Module):
  expansion = 1

  def __init__(self, inp, planes, stride):
    super().__init__()
    self.conv1 = nn.Conv2d(inp, planes, 3, stride, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(planes)
    self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(planes)
    self.relu = nn.ReLU(inplace=True)
    self.downsample = None
    if stride != 1 or inp != planes:
      self.downsample = nn.Sequential(
        nn.Conv2d(inp, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
      )

  def forward(self, x):
    """Args: x: f32[B, C, H, W]. Returns: the block's output, f32[B, C', H', W']."""
    idt = x if self.downsample is None else self.downsample(x)
    y = self.relu(self.bn1(self.conv1(x)))
    return self.relu(self.bn2(self.conv2(y)) + idt)


class Bottleneck(nn.Module):
  expansion = 4

  def __init__(self, inp, planes, stride):
    super().__init__()
    self.conv1 = nn.Conv2d(inp, planes, 1, bias=False)
    self.bn1 = nn.BatchNorm2d(planes)
    self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
    self.bn2 = nn.BatchNorm2d(planes)
    self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
    self.bn3 = nn.BatchNorm2d(planes * 4)
    self.relu = nn.ReLU(inplace=True)
    self.downsample = None
    if stride != 1 or inp != planes * 4:
      self.downsample = nn.Sequential(
        nn.Conv2d(inp, planes * 4, 1, stride, bias=False), nn.BatchNorm2d(planes * 4)
      )

  def forward(self, x):
    """Args: x: f32[B, C, H, W]. Returns: the block's output, f32[B, C', H', W']."""
    idt = x if self.downsample is None else self.downsample(x)
    y = self.relu(self.bn1(self.conv1(x)))
    y = self.relu(self.bn2(self.conv2(y)))
    return self.relu(self.bn3(self.conv3(y)) + idt)


class TorchResNet(nn.Module):
  def __init__(self, depth=50, num_classes=1000, width=64):
    super().__init__()
    block = Bottleneck if depth >= 50 else BasicBlock
    self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
    self.bn1 = nn.BatchNorm2d(width)
    self.relu = nn.ReLU(inplace=True)
    self.maxpool = nn.MaxPool2d(3, 2, 1)
    inp = width
    for i, n in enumerate(STAGES[depth]):
      layers = []
      for b in range(n):
        layers.append(block(inp, width * 2**i, 2 if (i > 0 and b == 0) else 1))
        inp = width * 2**i * block.expansion
      setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
    self.num_features = inp
    self.avgpool = nn.AdaptiveAvgPool2d(1)
    self.fc = nn.Linear(inp, num_classes) if num_classes else None

  def features(self, x):
    """Args: x: f32[B, 3, H, W]. Returns: the pooled features f32[B, D]."""
    x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
    for i in range(1, 5):
      x = getattr(self, f"layer{i}")(x)
    return torch.flatten(self.avgpool(x), 1)

  def forward(self, x):
    """Args: x: f32[B, 3, H, W]. Returns: logits f32[B, classes], or the features without fc."""
    f = self.features(x)
    return f if self.fc is None else self.fc(f)


def randomize_bn(model: nn.Module, seed: int = 0) -> nn.Module:
  """Give every BatchNorm non-trivial statistics and affine terms, so the test sees them.

  Args:
    model: the torch module (changed in place).
    seed: the generator seed.

  Returns:
    The same module.
  """
  g = torch.Generator().manual_seed(seed)
  for m in model.modules():
    if isinstance(m, nn.BatchNorm2d):
      with torch.no_grad():
        m.weight.copy_(1 + 0.2 * torch.randn(m.weight.shape, generator=g))
        m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=g))
        m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
        m.running_var.copy_(1 + 0.3 * torch.rand(m.running_var.shape, generator=g))
  return model
