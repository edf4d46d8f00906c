"""Frozen backbones: the small CNNs, their pretraining and manifest-checked weights, CLIP RN50 loading."""

from __future__ import annotations

import json
import zipfile

import pytest
import torch
from torch.utils.data import Dataset

from agents.backbones import (
    BackboneError,
    SmallBackboneConfig,
    load_backbones,
    load_open_clip_rn50,
    open_clip_backbones,
    pretrain_backbones,
    save_backbones,
    small_backbones,
)
from agents.clip_rn50 import (
    OPENAI_DATASET_MEAN,
    OPENAI_DATASET_STD,
    ClipResNetConfig,
    clip_preprocess,
    clip_resnet,
    load_clip_resnet,
)
from cnav_sapien.constants import NUM_CATEGORIES

SMALL = SmallBackboneConfig(image_size=32, rgb_channels=(8, 16, 32), rgb_dim=32, depth_channels=(8, 16),
                            depth_dim=16)


pytestmark = pytest.mark.usefixtures("one_thread")


class SquaresDataset(Dataset):
    """Frames with a coloured square per visible category (colour = category) and a depth plane; labels as
    `render_pretrain_frames` gives them (visible, per-category distance, image band of each square)."""

    def __init__(self, n: int, seed: int = 0, bands: int = 4):
        g = torch.Generator().manual_seed(seed)
        self.items = []
        for _ in range(n):
            rgb = torch.zeros(32, 32, 3, dtype=torch.uint8)
            visible = torch.zeros(NUM_CATEGORIES)
            columns = torch.zeros(NUM_CATEGORIES, bands)
            distance = torch.full((NUM_CATEGORIES,), float("nan"))
            plane = float(torch.rand(1, generator=g) * 5 + 0.5)
            for c in torch.randperm(4, generator=g)[: int(torch.randint(1, 3, (1,), generator=g))].tolist():
                y, x = torch.randint(0, 24, (2,), generator=g).tolist()
                rgb[y:y + 8, x:x + 8] = torch.tensor([60 * (c + 1), 255 - 60 * c, 40 * c], dtype=torch.uint8)
                visible[c] = 1
                distance[c] = plane
                columns[c, x * bands // 32] = columns[c, (x + 7) * bands // 32] = 1
            depth = torch.full((32, 32, 1), plane)
            self.items.append((rgb, depth, visible, distance, columns))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_small_backbones_encode_frames_default_shapes():
    bb = small_backbones()
    rgb = torch.randint(0, 256, (5, 128, 128, 3), dtype=torch.uint8)
    depth = torch.rand(5, 128, 128, 1) * 10
    rgb_feat, depth_feat = bb.encode_frames(rgb, depth, batch_size=2)
    assert rgb_feat.shape == (5, 512) and depth_feat.shape == (5, 128)
    assert not rgb_feat.requires_grad
    one, _ = bb.encode_frames(rgb[:1], depth[:1])
    torch.testing.assert_close(one, rgb_feat[:1], rtol=0, atol=1e-5)  # batching does not change results
    with pytest.raises(BackboneError, match="expected rgb"):
        bb.encode_frames(rgb, depth[..., 0])


def test_pretrain_save_load_and_hash_check(tmp_path):
    frames = SquaresDataset(96)
    _, first = pretrain_backbones(frames, config=SMALL, epochs=1, batch_size=32, seed=0, progress=False)
    bb, summary = pretrain_backbones(frames, config=SMALL, epochs=12, batch_size=32, seed=0,
                                     data_seeds=[2_000_000, 2_000_001], out_dir=tmp_path, progress=False)
    assert summary["final"]["visible_bce"] < first["final"]["visible_bce"]
    assert summary["final"]["columns_bce"] < first["final"]["columns_bce"] and summary["columns"] == 4
    assert summary["final"]["loss"] < first["final"]["loss"]
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["data_seeds"] == [2_000_000, 2_000_001] and manifest["config"]["rgb_dim"] == 32
    loaded = load_backbones(tmp_path)
    rgb = torch.stack([frames[i][0] for i in range(4)])
    depth = torch.stack([frames[i][1] for i in range(4)])
    for a, b in zip(loaded.encode_frames(rgb, depth), bb.encode_frames(rgb, depth), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    weights = tmp_path / "weights.pt"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(BackboneError) as e:
        load_backbones(tmp_path)
    assert "does not match the manifest" in str(e.value) and "\n" not in str(e.value)


def test_missing_manifest(tmp_path):
    with pytest.raises(BackboneError, match="manifest .* not found"):
        load_backbones(tmp_path)


TINY_CLIP = ClipResNetConfig(name="tiny", layers=(1, 1, 1, 1), width=8, embed_dim=16, image_size=64)


def _random_clip_tower(config: ClipResNetConfig, seed: int = 0) -> torch.nn.Module:
    """A CLIP tower whose every tensor matters (open_clip's init zeroes bn3 and leaves BN statistics trivial)."""
    torch.manual_seed(seed)
    tower = clip_resnet(config).eval()
    with torch.no_grad():
        for name, t in tower.state_dict().items():
            if name.startswith("layer") and name.endswith("bn3.weight"):
                t.uniform_(0.2, 0.5)
            elif name.endswith("running_mean") or (".bn" in name or name.startswith("bn")) and name.endswith("bias"):
                t.normal_(0, 0.1)
            elif name.endswith("running_var"):
                t.uniform_(0.5, 1.5)
    return tower


def _clip_state_dict(tower: torch.nn.Module) -> dict[str, torch.Tensor]:
    """open_clip's key layout: the image tower under ``visual.``, beside text-tower entries the loader ignores."""
    return {**{f"visual.{k}": v for k, v in tower.state_dict().items()}, "logit_scale": torch.tensor(4.6),
            "token_embedding.weight": torch.zeros(8, 4)}


def test_open_clip_rn50_from_a_local_checkpoint(tmp_path):
    """A randomly initialised RN50 saved with open_clip's keys loads through the same code as real weights."""
    reference = _random_clip_tower(ClipResNetConfig())
    path = tmp_path / "rn50.pt"
    torch.save(_clip_state_dict(reference), path)
    bb = open_clip_backbones(path, small_backbones().depth)
    assert bb.rgb_dim == 1024 and bb.depth_dim == 128 and bb.kind == "open_clip"
    rgb = torch.randint(0, 256, (2, 96, 128, 3), dtype=torch.uint8)
    rgb_feat, depth_feat = bb.encode_frames(rgb, torch.rand(2, 96, 128, 1))
    assert rgb_feat.shape == (2, 1024) and depth_feat.shape == (2, 128)
    x = torch.nn.functional.interpolate(rgb.permute(0, 3, 1, 2).float() / 255, size=(224, 298), mode="bicubic",
                                        antialias=True).clamp(0, 1)[..., 37:261]  # shorter side 224, centre crop
    mean = torch.tensor(OPENAI_DATASET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(OPENAI_DATASET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        expected = reference((x - mean) / std)
    torch.testing.assert_close(rgb_feat, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("layout", ["pt", "nested_bin", "safetensors"])
def test_clip_checkpoint_layouts(tmp_path, layout):
    """Plain state dict, ``{"state_dict": ...}`` with DDP's ``module.`` prefix, safetensors: the same tower."""
    reference = _random_clip_tower(TINY_CLIP)
    state = _clip_state_dict(reference)
    if layout == "pt":
        path = tmp_path / "clip.pt"
        torch.save(state, path)
    elif layout == "nested_bin":
        path = tmp_path / "clip.bin"
        torch.save({"epoch": 3, "state_dict": {f"module.{k}": v for k, v in state.items()}}, path)
    else:
        from safetensors.torch import save_file

        path = tmp_path / "open_clip_model.safetensors"
        save_file({k: v.contiguous() for k, v in state.items() if not k.endswith("num_batches_tracked")}, str(path))
    tower = load_clip_resnet(path, TINY_CLIP)
    assert not tower.training
    x = clip_preprocess(torch.randint(0, 256, (3, 80, 48, 3), dtype=torch.uint8), image_size=TINY_CLIP.image_size)
    assert x.shape == (3, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(tower(x), reference(x), rtol=0, atol=0)


def test_open_clip_errors(tmp_path):
    with pytest.raises(BackboneError, match="not found"):
        load_open_clip_rn50(tmp_path / "nothing.pt")
    with pytest.raises(BackboneError, match="unknown CLIP model 'ViT-B-32' \\(expected one of: RN50\\)"):
        load_open_clip_rn50(tmp_path / "nothing.pt", model_name="ViT-B-32")
    smaller = tmp_path / "rn50_half_width.pt"
    torch.save(_clip_state_dict(clip_resnet(ClipResNetConfig(width=32))), smaller)  # same keys, other shapes
    with pytest.raises(BackboneError, match="does not fit RN50: visual.conv1.weight has shape") as e:
        load_open_clip_rn50(smaller)
    assert "\n" not in str(e.value)
    wrong = tmp_path / "wrong.pt"
    torch.save({"visual.conv1.weight": torch.zeros(16, 3, 3, 3)}, wrong)
    with pytest.raises(BackboneError, match="does not fit RN50: [0-9]+ missing and 0 unexpected keys") as e:
        load_open_clip_rn50(wrong)
    assert "\n" not in str(e.value)
    text_only = tmp_path / "text.pt"
    torch.save({"token_embedding.weight": torch.zeros(8, 4)}, text_only)
    with pytest.raises(BackboneError, match="no 'visual.\\*' tensors"):
        load_open_clip_rn50(text_only)
    torchscript = tmp_path / "RN50.pt"
    with zipfile.ZipFile(torchscript, "w") as zf:  # the layout of OpenAI's TorchScript RN50.pt
        zf.writestr("RN50/constants.pkl", b"")
        zf.writestr("RN50/data.pkl", b"")
    with pytest.raises(BackboneError, match="is a TorchScript archive .*torch.jit.load") as e:
        load_open_clip_rn50(torchscript)
    assert "\n" not in str(e.value)
    for name, data in [("garbage.pt", b"not a checkpoint"), ("garbage.safetensors", b"not safetensors")]:
        (tmp_path / name).write_bytes(data)
        with pytest.raises(BackboneError, match="is unreadable") as e:
            load_open_clip_rn50(tmp_path / name)
        assert "\n" not in str(e.value)


def test_save_refuses_open_clip_kind(tmp_path):
    bb = small_backbones(SMALL)
    bb.kind = "open_clip"
    with pytest.raises(BackboneError, match="only small and efficientnet_lite0 backbones are saved"):
        save_backbones(tmp_path, bb)


def test_augment_mirrors_labels_with_the_image():
    from agents.backbones import augment_frames

    rgb = torch.zeros(64, 8, 8, 3, dtype=torch.uint8)
    rgb[:, :, :2] = 200  # a bright strip on the left
    depth = torch.arange(8.0).view(1, 1, 8, 1).expand(64, 8, 8, 1).clone()
    columns = torch.zeros(64, NUM_CATEGORIES, 4)
    columns[:, 0, 0] = 1  # category 0 in the leftmost band
    out_rgb, out_depth, out_columns = augment_frames(rgb, depth, columns, torch.Generator().manual_seed(0))
    flipped = out_columns[:, 0, 3] == 1
    assert 0 < int(flipped.sum()) < 64 and torch.all(out_columns[:, 0].sum(-1) == 1)
    assert torch.all(out_depth[flipped, 0, 0, 0] == 7) and torch.all(out_depth[~flipped, 0, 0, 0] == 0)
    left, right = out_rgb[..., :2, :].float().mean((1, 2, 3)), out_rgb[..., -2:, :].float().mean((1, 2, 3))
    assert torch.all((right > left) == flipped)  # the strip moved with the labels
    assert out_rgb.dtype == torch.uint8 and not torch.equal(out_rgb[~flipped], rgb[~flipped])  # colours jittered


def test_pretrain_reports_held_out_validation():
    _, summary = pretrain_backbones(SquaresDataset(64), config=SMALL, epochs=2, batch_size=32, seed=0,
                                    progress=False, augment=True, val_dataset=SquaresDataset(32, seed=1))
    val = summary["validation"]
    assert val["val_frames"] == 32 and summary["augment"] is True
    assert {"val_loss", "val_visible_bce", "val_columns_bce", "val_exact_visible_rate"} <= set(val)
    assert 0.0 <= val["val_exact_visible_rate"] <= 1.0 and val["val_loss"] > 0


def test_manifest_without_layout_fields_is_the_first_layout():
    legacy = {"image_size": 32, "rgb_channels": [8, 16], "rgb_dim": 16, "depth_channels": [8], "depth_dim": 8}
    config = SmallBackboneConfig.from_dict(legacy)
    assert config.stem_stride == 0 and config.pool_grid == (1, 1)
    bb = small_backbones(config)
    rgb_feat, depth_feat = bb.encode_frames(torch.zeros(1, 32, 32, 3, dtype=torch.uint8), torch.ones(1, 32, 32, 1))
    assert rgb_feat.shape == (1, 16) and depth_feat.shape == (1, 8)


def _efficientnet(depth_config: SmallBackboneConfig = SMALL, **rgb):
    from agents.backbones import EfficientNetConfig, SmallDepthNet, efficientnet_backbones

    torch.manual_seed(0)
    return efficientnet_backbones(SmallDepthNet(depth_config), EfficientNetConfig(image_size=64, **rgb))


def test_efficientnet_backbones_encode_and_round_trip(tmp_path):
    from agents.feature_cache import backbone_id

    bb = _efficientnet(pool_grid=(2, 2))
    rgb = torch.randint(0, 255, (3, 48, 48, 3), dtype=torch.uint8)
    depth = torch.rand(3, 48, 48, 1) * 5
    r, d = bb.encode_frames(rgb, depth)
    assert r.shape == (3, 192 * 4) and d.shape == (3, SMALL.depth_dim)
    save_backbones(tmp_path / "eff", bb)
    manifest = json.loads((tmp_path / "eff" / "manifest.json").read_text())
    assert manifest["kind"] == "efficientnet_lite0" and manifest["rgb_weights_sha256"]
    # only the depth CNN is stored: the RGB weights are the package's file
    assert all(not k.startswith("rgb") for k in torch.load(tmp_path / "eff" / "weights.pt", weights_only=True))
    loaded = load_backbones(tmp_path / "eff")
    assert backbone_id(loaded) == backbone_id(bb)
    torch.testing.assert_close(loaded.encode_frames(rgb, depth)[0], r)


def test_efficientnet_layouts_have_their_own_ids_and_identities(tmp_path):
    """Same weights, another layer or pooling: other features, so another cache key and detector identity."""
    from agents.backbones import manifest_identity, read_manifest
    from agents.feature_cache import backbone_id

    a, b, c = _efficientnet(), _efficientnet(pool_grid=(2, 2)), _efficientnet(layer=13)
    assert len({backbone_id(a), backbone_id(b), backbone_id(c)}) == 3
    identities = set()
    for i, bb in enumerate((a, b, c)):
        save_backbones(tmp_path / str(i), bb)
        identities.add(manifest_identity(read_manifest(tmp_path / str(i))))
    assert len(identities) == 3


def test_efficientnet_folder_with_other_rgb_weights_is_refused(tmp_path):
    save_backbones(tmp_path, _efficientnet())
    path = tmp_path / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["rgb_weights_sha256"] = "0" * 64
    path.write_text(json.dumps(manifest))
    with pytest.raises(BackboneError, match="not those .* was made with"):
        load_backbones(tmp_path)
    manifest["kind"] = "resnet"
    path.write_text(json.dumps(manifest))
    with pytest.raises(BackboneError, match="unknown kind 'resnet'"):
        load_backbones(tmp_path)
