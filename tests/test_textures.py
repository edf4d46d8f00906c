"""Procedural floor / wall textures: deterministic, tileable, cached as PNGs, rendered by SAPIEN."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from cnav_sapien import textures
from cnav_sapien.assets import AssetError

ALL = [(k, v) for k in textures.TEXTURE_KINDS for v in range(textures.num_variants(k))]


def test_kinds_and_variants():
    assert set(textures.TEXTURE_KINDS) == {"wood", "tile", "carpet", "plaster"}
    assert all(textures.num_variants(k) >= 3 for k in textures.TEXTURE_KINDS)
    with pytest.raises(AssetError, match="unknown texture kind 'marble' .expected one of: wood, tile"):
        textures.texture_image("marble", 0)
    with pytest.raises(AssetError, match=r"unknown wood texture variant 9 \(expected 0..3\)"):
        textures.texture_path("wood", 9)


@pytest.mark.parametrize("kind,variant", ALL)
def test_texture_is_deterministic_and_tileable(kind, variant):
    image = textures.texture_image(kind, variant)
    assert image.shape == (textures.TEXTURE_PIXELS, textures.TEXTURE_PIXELS, 3) and image.dtype == np.uint8
    assert np.array_equal(image, textures.texture_image(kind, variant))
    assert image.std() > 1.0  # not a flat colour
    x = image.astype(np.float64)
    for axis in (0, 1):  # the wrap-around step is no larger than steps inside the image (plank seams, grout)
        steps = np.abs(np.diff(x, axis=axis)).mean(axis=(1 - axis, 2))
        wrap = np.abs(x.take(0, axis=axis) - x.take(-1, axis=axis)).mean()
        assert wrap <= 1.1 * steps.max() + 1.0, (axis, wrap, steps.max())


def test_variants_differ():
    for kind in textures.TEXTURE_KINDS:
        n = textures.num_variants(kind)
        means = [textures.texture_image(kind, v).reshape(-1, 3).mean(axis=0) for v in range(n)]
        for i in range(len(means)):
            for j in range(i):
                assert np.abs(means[i] - means[j]).max() > 8, (kind, i, j)


def test_texture_path_writes_the_png_once(tmp_path, monkeypatch):
    monkeypatch.setenv("CNAV_CACHE", str(tmp_path))
    path = textures.texture_path("tile", 3)
    assert path.parent == tmp_path / "textures" and path.suffix == ".png"
    assert np.array_equal(np.asarray(Image.open(path).convert("RGB")), textures.texture_image("tile", 3))
    mtime = path.stat().st_mtime_ns
    assert textures.texture_path("tile", 3) == path and path.stat().st_mtime_ns == mtime


def test_tiled_box_uvs_follow_the_real_size():
    vertices, triangles, normals, uvs = textures.tiled_box_mesh((2.0, 1.5, 0.01), "wood")
    assert vertices.shape == (24, 3) and triangles.shape == (12, 3) and uvs.shape == (24, 2)
    top = normals[:, 2] > 0.5
    span = uvs[top].max(axis=0) - uvs[top].min(axis=0)
    assert np.allclose(sorted(span), sorted([4.0 / 1.6, 3.0 / 1.6]))
    tri = vertices[triangles]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (np.einsum("ij,ij->i", face_normals, normals[triangles[:, 0]]) > 0).all()  # outward winding


def test_textured_floor_renders_in_sapien():
    sapien = pytest.importorskip("sapien")
    try:
        scene = sapien.Scene()
    except RuntimeError as e:  # no Vulkan device
        pytest.skip(f"SAPIEN cannot render here: {e}")
    material = textures.texture_material("wood", 1)
    assert material.base_color_texture is not None
    scene.set_ambient_light([0.8, 0.8, 0.8])
    entity = sapien.Entity()
    body = sapien.render.RenderBodyComponent()
    body.attach(textures.tiled_box_shape((2.0, 2.0, 0.01), "wood", 1))
    entity.add_component(body)
    scene.add_entity(entity)
    camera = scene.add_camera("camera", 64, 64, np.radians(60), 0.01, 10.0)
    camera.set_entity_pose(sapien.Pose([0.0, 0.0, 1.5], [0.7071068, 0.0, 0.7071068, 0.0]))  # looks down
    scene.update_render()
    camera.take_picture()
    rgba = camera.get_picture("Color")
    assert (rgba[..., 3] > 0.5).all()  # the floor fills the view
    rgb = rgba[..., :3].reshape(-1, 3)
    mean = rgb.mean(axis=0)
    assert mean[0] > mean[1] > mean[2], mean  # walnut brown
    assert rgb.mean(axis=1).std() > 0.01  # planks and grain, not a flat colour
