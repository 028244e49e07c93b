"""ResNet18/34 image backbone (torchvision's layout, written here) and the 2D sine position embedding.

torchvision is not imported (it fails to import in this environment); the module and parameter names
match ``torchvision.models.resnet18/34`` so a locally saved torchvision state dict loads as is
(``fc.*`` is dropped: the backbone ends at ``layer4``, stride 32, 512 channels).

Examples:
    >>> import torch
    >>> from sril_trl.modules.backbone import ResNetBackbone
    >>> net = ResNetBackbone("resnet18").eval()
    >>> net(torch.zeros(1, 3, 64, 96)).shape
    torch.Size([1, 512, 2, 3])
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import torch
from torch import nn

__all__ = [
    "FrozenBatchNorm2d",
    "BasicBlock",
    "ResNetBackbone",
    "sine_position_embedding_2d",
    "RESNET_LAYERS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]

logger = logging.getLogger(__name__)

#: blocks per stage of the BasicBlock ResNets
RESNET_LAYERS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters (buffers, not parameters), as in DETR/ACT.

    Examples:
        >>> import torch
        >>> bn = FrozenBatchNorm2d(2)
        >>> bool(torch.allclose(bn(torch.ones(1, 2, 3, 3)), torch.ones(1, 2, 3, 3), atol=1e-4))
        True
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a BatchNorm2d state dict also holds num_batches_tracked, meaningless here
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[:, None, None] + shift[:, None, None]


def _norm_layer(norm: str):
    if norm == "frozen":
        return FrozenBatchNorm2d
    if norm == "batch":
        return nn.BatchNorm2d
    raise ValueError(f"backbone norm must be 'frozen' or 'batch', got {norm!r}")


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock (two 3x3 convs, identity or 1x1-conv shortcut)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1, norm: str = "frozen") -> None:
        super().__init__()
        norm_layer = _norm_layer(norm)
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = norm_layer(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = norm_layer(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride, bias=False), norm_layer(planes)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetBackbone(nn.Module):
    """ResNet18/34 trunk (conv1 .. layer4) returning the stride-32 feature map [B, 512, H/32, W/32].

    Args:
        name: ``"resnet18"`` or ``"resnet34"``.
        norm: ``"frozen"`` (FrozenBatchNorm2d, the DETR/ACT choice for pretrained weights) or
            ``"batch"`` (trainable BatchNorm2d, running statistics used in eval mode).
        pretrained: path of a local torchvision ``resnet18/34`` state dict (``.pt``/``.pth``);
            never downloaded.
    """

    num_channels = 512

    def __init__(self, name: str = "resnet18", norm: str = "frozen", pretrained: str | Path | None = None):
        super().__init__()
        if name not in RESNET_LAYERS:
            raise ValueError(f"backbone must be one of {sorted(RESNET_LAYERS)}, got {name!r}")
        norm_layer = _norm_layer(norm)
        self.name = name
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = norm_layer(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = 64
        for i, (planes, blocks) in enumerate(zip((64, 128, 256, 512), RESNET_LAYERS[name])):
            stride = 1 if i == 0 else 2
            layer = [BasicBlock(inplanes, planes, stride, norm)]
            layer += [BasicBlock(planes, planes, 1, norm) for _ in range(blocks - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
            inplanes = planes
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        if pretrained is not None:
            self.load_pretrained(pretrained)

    def load_pretrained(self, path: str | Path) -> None:
        """Load a torchvision ResNet state dict from a local file (``fc.*`` entries are ignored)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"pretrained_backbone: no such file {str(path)!r} (weights are never downloaded)")
        state = torch.load(path, map_location="cpu", weights_only=True)
        for wrapper in ("state_dict", "model"):
            if isinstance(state, dict) and isinstance(state.get(wrapper), dict):
                state = state[wrapper]
        if not isinstance(state, dict):
            raise ValueError(f"pretrained_backbone {str(path)!r} does not hold a state dict")
        state = {k: v for k, v in state.items() if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
        own = {k: v for k, v in self.state_dict().items() if not k.endswith("num_batches_tracked")}
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        wrong = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
        if missing or unexpected or wrong:
            raise ValueError(
                f"pretrained_backbone {str(path)!r} is not a torchvision {self.name} state dict: "
                f"missing {missing[:3]}, unexpected {unexpected[:3]}, wrong shape {wrong[:3]}"
            )
        self.load_state_dict(state, strict=False)
        logger.info("loaded %s weights from %s", self.name, path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def sine_position_embedding_2d(
    height: int, width: int, dim: int, *, temperature: float = 10000.0, device=None
) -> torch.Tensor:
    """DETR's normalized sine position embedding of an ``height x width`` grid: [dim, height, width].

    The first ``dim/2`` channels encode the row, the last ``dim/2`` the column (sin/cos interleaved).

    Examples:
        >>> sine_position_embedding_2d(2, 3, 8).shape
        torch.Size([8, 2, 3])
    """
    if dim % 4:
        raise ValueError(f"d_model must be divisible by 4 for the 2D sine embedding, got {dim}")
    npf = dim // 2
    eps, scale = 1e-6, 2 * math.pi
    y = torch.arange(1, height + 1, dtype=torch.float32, device=device)
    x = torch.arange(1, width + 1, dtype=torch.float32, device=device)
    y = y / (y[-1] + eps) * scale
    x = x / (x[-1] + eps) * scale
    dim_t = temperature ** (2 * (torch.arange(npf, dtype=torch.float32, device=device) // 2) / npf)
    pos_y = y[:, None] / dim_t  # [H, npf]
    pos_x = x[:, None] / dim_t  # [W, npf]
    pos_y = torch.stack([pos_y[:, 0::2].sin(), pos_y[:, 1::2].cos()], -1).flatten(1)
    pos_x = torch.stack([pos_x[:, 0::2].sin(), pos_x[:, 1::2].cos()], -1).flatten(1)
    pos = torch.cat(
        [pos_y[:, None, :].expand(height, width, npf), pos_x[None, :, :].expand(height, width, npf)], -1
    )
    return pos.permute(2, 0, 1).contiguous()
