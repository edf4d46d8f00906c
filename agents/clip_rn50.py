"""CLIP's ResNet-50 image tower in plain torch: the architecture, its preprocessing, a local checkpoint loader.

Why vendored: open_clip needs torchvision (and timm), whose PyPI wheels pull a CUDA torch over the project's
CPU torch. Only the RN50 image tower is needed, and it is small: `Bottleneck`, `AttentionPool2d` and
`ModifiedResNet` below are open_clip's ``open_clip/modified_resnet.py`` (open_clip_torch 4.3.0, itself OpenAI
CLIP's ``clip/model.py``) with the same parameter names, forward passes and initialisation, less the
intermediates, locking and grad-checkpointing hooks. So open_clip checkpoints (``.pt``/``.bin`` state dicts,
``open_clip_model.safetensors`` of ``timm/resnet50_clip.openai``) and OpenAI CLIP state dicts load unchanged:
their ``visual.*`` entries are this module's state dict. Preprocessing is open_clip's eval transform (shortest
side to 224 bicubic, centre crop, OpenAI mean/std) on tensors, without torchvision.

The vendored code is under the MIT license of its authors:

    Copyright (c) 2012-2021 Gabriel Ilharco, Mitchell Wortsman, Nicholas Carlini, Rohan Taori, Achal Dave,
    Vaishaal Shankar, John Miller, Hongseok Namkoong, Hannaneh Hajishirzi, Ali Farhadi, Ludwig Schmidt
    (open_clip, https://github.com/mlfoundations/open_clip)
    Copyright (c) 2021 OpenAI (CLIP, https://github.com/openai/CLIP)

    Permission is hereby granted, free of charge, to any person obtaining a copy of this software and
    associated documentation files (the "Software"), to deal in the Software without restriction, including
    without limitation the rights to use, copy, modify, merge, publish, distribute, sublicense, and/or sell
    copies of the Software, and to permit persons to whom the Software is furnished to do so, subject to the
    following conditions:

    The above copyright notice and this permission notice shall be included in all copies or substantial
    portions of the Software.

    THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING BUT NOT
    LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO
    EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER LIABILITY, WHETHER
    IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM, OUT OF OR IN CONNECTION WITH THE SOFTWARE OR
    THE USE OR OTHER DEALINGS IN THE SOFTWARE.

Examples:
    >>> import torch
    >>> from agents.clip_rn50 import ClipResNetConfig, clip_preprocess, clip_resnet
    >>> tiny = ClipResNetConfig(name="tiny", layers=(1, 1, 1, 1), width=8, embed_dim=16, image_size=64)
    >>> x = clip_preprocess(torch.zeros(2, 48, 80, 3, dtype=torch.uint8), image_size=tiny.image_size)
    >>> x.shape, clip_resnet(tiny).eval()(x).shape
    (torch.Size([2, 3, 64, 64]), torch.Size([2, 16]))
"""

from __future__ import annotations

import zipfile
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

OPENAI_DATASET_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_DATASET_STD = (0.26862954, 0.26130258, 0.27577711)
VISUAL_PREFIX = "visual."


class ClipCheckpointError(ValueError):
    """A missing, unreadable or mismatched CLIP checkpoint; the one-line message names the file."""


@dataclass(frozen=True)
class ClipResNetConfig:
    """Shape of a CLIP modified ResNet (open_clip's ``vision_cfg`` with ``embed_dim``); defaults are RN50."""

    name: str = "RN50"
    layers: tuple[int, int, int, int] = (3, 4, 6, 3)
    width: int = 64
    embed_dim: int = 1024
    image_size: int = 224
    head_width: int = 64

    @property
    def heads(self) -> int:
        return self.width * 32 // self.head_width


CLIP_RESNETS = {"RN50": ClipResNetConfig()}


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        # all convs have stride 1; an avgpool follows the second convolution when stride > 1
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.act1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.act2 = nn.ReLU(inplace=True)
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.act3 = nn.ReLU(inplace=True)
        self.downsample = None
        self.stride = stride
        if stride > 1 or inplanes != planes * Bottleneck.expansion:
            # the downsampling layer is an avgpool then a stride-1 convolution
            self.downsample = nn.Sequential(OrderedDict([
                ("-1", nn.AvgPool2d(stride)),
                ("0", nn.Conv2d(inplanes, planes * self.expansion, 1, stride=1, bias=False)),
                ("1", nn.BatchNorm2d(planes * self.expansion)),
            ]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x
        out = self.act1(self.bn1(self.conv1(x)))
        out = self.act2(self.bn2(self.conv2(out)))
        out = self.avgpool(out)
        out = self.bn3(self.conv3(out))
        if self.downsample is not None:
            identity = self.downsample(x)
        out += identity
        return self.act3(out)


class AttentionPool2d(nn.Module):
    """QKV attention pooling: the mean token, with learned positions, attends over the feature map."""

    def __init__(self, spatial_dim: int | tuple[int, int], embed_dim: int, num_heads: int,
                 output_dim: int | None = None):
        super().__init__()
        spatial_h, spatial_w = _pair(spatial_dim)
        self.positional_embedding = nn.Parameter(torch.randn(spatial_h * spatial_w + 1, embed_dim) / embed_dim ** 0.5)
        self.k_proj = nn.Linear(embed_dim, embed_dim)
        self.q_proj = nn.Linear(embed_dim, embed_dim)
        self.v_proj = nn.Linear(embed_dim, embed_dim)
        self.c_proj = nn.Linear(embed_dim, output_dim or embed_dim)
        self.num_heads = num_heads

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.reshape(x.shape[0], x.shape[1], x.shape[2] * x.shape[3]).permute(0, 2, 1)  # NCHW -> N(HW)C
        x = torch.cat([x.mean(dim=1, keepdim=True), x], dim=1)  # N(HW+1)C
        x = x + self.positional_embedding[None, :, :].to(x.dtype)
        n, length, c = x.shape
        head_dim = c // self.num_heads
        q = self.q_proj(x).reshape(n, length, self.num_heads, head_dim).transpose(1, 2)
        k = self.k_proj(x).reshape(n, length, self.num_heads, head_dim).transpose(1, 2)
        v = self.v_proj(x).reshape(n, length, self.num_heads, head_dim).transpose(1, 2)
        x = F.scaled_dot_product_attention(q, k, v)
        x = x.transpose(1, 2).reshape(n, length, c)
        return self.c_proj(x)[:, 0]


class ModifiedResNet(nn.Module):
    """CLIP's ResNet: normalised images [N, 3, S, S] -> [N, output_dim].

    Unlike torchvision's ResNet: a 3-convolution stem with an average pool instead of a max pool,
    anti-aliased strided convolutions (an avgpool before each stride-2 stage), and QKV attention pooling
    instead of global average pooling.
    """

    def __init__(self, layers: Sequence[int], output_dim: int, heads: int, image_size: int | tuple[int, int] = 224,
                 width: int = 64):
        super().__init__()
        self.output_dim = output_dim
        image_h, image_w = self.image_size = _pair(image_size)
        self.conv1 = nn.Conv2d(3, width // 2, kernel_size=3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.act1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(width // 2, width // 2, kernel_size=3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.act2 = nn.ReLU(inplace=True)
        self.conv3 = nn.Conv2d(width // 2, width, kernel_size=3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.act3 = nn.ReLU(inplace=True)
        self.avgpool = nn.AvgPool2d(2)
        self._inplanes = width  # mutated by _make_layer during construction
        self.layer1 = self._make_layer(width, layers[0])
        self.layer2 = self._make_layer(width * 2, layers[1], stride=2)
        self.layer3 = self._make_layer(width * 4, layers[2], stride=2)
        self.layer4 = self._make_layer(width * 8, layers[3], stride=2)
        self.grid_size = (image_h // 32, image_w // 32)
        self.attnpool = AttentionPool2d(self.grid_size, width * 32, heads, output_dim)
        self.init_parameters()

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        layers = [Bottleneck(self._inplanes, planes, stride)]
        self._inplanes = planes * Bottleneck.expansion
        layers += [Bottleneck(self._inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def init_parameters(self) -> None:
        std = self.attnpool.c_proj.in_features ** -0.5
        for proj in (self.attnpool.q_proj, self.attnpool.k_proj, self.attnpool.v_proj, self.attnpool.c_proj):
            nn.init.normal_(proj.weight, std=std)
        for stage in (self.layer1, self.layer2, self.layer3, self.layer4):
            for name, param in stage.named_parameters():
                if name.endswith("bn3.weight"):
                    nn.init.zeros_(param)

    def stem(self, x: torch.Tensor) -> torch.Tensor:
        x = self.act1(self.bn1(self.conv1(x)))
        x = self.act2(self.bn2(self.conv2(x)))
        x = self.act3(self.bn3(self.conv3(x)))
        return self.avgpool(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.attnpool(x)


def _pair(size: int | tuple[int, int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def clip_resnet(config: ClipResNetConfig = CLIP_RESNETS["RN50"]) -> ModifiedResNet:
    """A randomly initialised CLIP image tower of shape `config` (open_clip's initialisation)."""
    return ModifiedResNet(config.layers, config.embed_dim, config.heads, config.image_size, config.width)


def clip_preprocess(rgb: torch.Tensor, *, image_size: int = 224,
                    mean: Sequence[float] | torch.Tensor = OPENAI_DATASET_MEAN,
                    std: Sequence[float] | torch.Tensor = OPENAI_DATASET_STD) -> torch.Tensor:
    """uint8 RGB [N, H, W, 3] -> normalised float [N, 3, image_size, image_size], open_clip's eval transform.

    The shorter side is resized to `image_size` (bicubic, anti-aliased, clamped to [0, 1] like PIL's uint8
    output), the longer one to ``int(image_size * long / short)``, then the centre is cropped as torchvision's
    ``CenterCrop`` does and the channels are normalised with `mean` / `std`.
    """
    x = rgb.permute(0, 3, 1, 2).float().div(255.0)
    h, w = x.shape[-2:]
    short, long = min(h, w), max(h, w)
    new_long = int(image_size * long / short)
    size = (image_size, new_long) if h <= w else (new_long, image_size)
    if (h, w) != size:
        x = F.interpolate(x, size=size, mode="bicubic", align_corners=False, antialias=True).clamp(0.0, 1.0)
    top, left = int(round((size[0] - image_size) / 2.0)), int(round((size[1] - image_size) / 2.0))
    x = x[:, :, top:top + image_size, left:left + image_size]
    mean = torch.as_tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.as_tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def _read_state_dict(path: Path) -> Mapping:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        try:
            return load_file(str(path), device="cpu")
        except Exception as e:  # noqa: BLE001 - any failure means the file is not a safetensors file
            raise ClipCheckpointError(f"CLIP checkpoint {path} is unreadable ({type(e).__name__})") from None
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as zf:
            if any(name.endswith("/constants.pkl") for name in zf.namelist()):
                raise ClipCheckpointError(
                    f"CLIP checkpoint {path} is a TorchScript archive (like OpenAI's RN50.pt); save its state dict "
                    f"once with torch.save(torch.jit.load(path, map_location='cpu').state_dict(), 'rn50_state.pt')")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure means the file is not a loadable state dict
        raise ClipCheckpointError(f"CLIP checkpoint {path} is unreadable ({type(e).__name__})") from None
    if isinstance(checkpoint, Mapping) and isinstance(checkpoint.get("state_dict"), Mapping):
        checkpoint = checkpoint["state_dict"]
    if not isinstance(checkpoint, Mapping):
        raise ClipCheckpointError(f"CLIP checkpoint {path} holds a {type(checkpoint).__name__}, not a state dict")
    return checkpoint


def visual_state_dict(state_dict: Mapping) -> dict[str, torch.Tensor]:
    """The image tower's entries of a full open_clip / OpenAI CLIP state dict, ``visual.`` removed.

    A ``module.`` prefix (a checkpoint saved from DistributedDataParallel) is dropped first, as open_clip does.
    """
    keys = [k for k in state_dict if isinstance(k, str)]
    if keys and keys[0].startswith("module."):
        state_dict = {k.removeprefix("module."): v for k, v in state_dict.items()}
    return {k[len(VISUAL_PREFIX):]: v for k, v in state_dict.items()
            if isinstance(k, str) and k.startswith(VISUAL_PREFIX) and isinstance(v, torch.Tensor)}


def load_clip_resnet(path: str | Path, config: ClipResNetConfig = CLIP_RESNETS["RN50"]) -> ModifiedResNet:
    """The CLIP image tower of shape `config` with the ``visual.*`` weights of the local checkpoint `path`, eval mode.

    `path`: an open_clip or OpenAI CLIP state dict (``.pt``/``.bin``, possibly under ``"state_dict"``) or
    ``.safetensors`` file. Every tensor of the tower must be there with its exact shape (BatchNorm's
    ``num_batches_tracked`` counters, which eval mode never reads, may be absent); other keys (the text tower,
    ``logit_scale``) are ignored. Raises `ClipCheckpointError` in one line otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise ClipCheckpointError(f"CLIP checkpoint {path} not found (weights are never downloaded: pass a local file)")
    weights = visual_state_dict(_read_state_dict(path))
    if not weights:
        raise ClipCheckpointError(f"CLIP checkpoint {path} has no '{VISUAL_PREFIX}*' tensors (expected an open_clip "
                                  "or OpenAI CLIP state dict)")
    model = clip_resnet(config)
    expected = model.state_dict()
    missing = [k for k in expected if k not in weights and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in weights if k not in expected]
    if missing or unexpected:
        example = VISUAL_PREFIX + (missing or unexpected)[0]
        raise ClipCheckpointError(f"CLIP checkpoint {path} does not fit {config.name}: {len(missing)} missing and "
                                  f"{len(unexpected)} unexpected keys (e.g. {example!r})")
    for key, value in weights.items():
        if value.shape != expected[key].shape:
            raise ClipCheckpointError(f"CLIP checkpoint {path} does not fit {config.name}: {VISUAL_PREFIX}{key} has "
                                      f"shape {tuple(value.shape)} (expected {tuple(expected[key].shape)})")
    model.load_state_dict({**expected, **weights})
    return model.eval()
