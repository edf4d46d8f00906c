"""The Sweet Home 3D library: manifest, licenses, instance splits, conversion, cache and rendering.

Synthetic zips (built here) cover the conversion frame, broken files and the cache; the real package is
used where installed (its conversion is cached in data/cache/assets/, about a minute the first time).
"""

from __future__ import annotations

import json
import logging
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cnav_sapien import sh3d
from cnav_sapien.assets import AssetError, ModelInfo
from cnav_sapien.constants import CATEGORIES

PACKAGE = sh3d.furniture_dir()
HAS_PACKAGE = (PACKAGE / "Scopia.sh3f").is_file()
needs_package = pytest.mark.skipif(not HAS_PACKAGE, reason=f"no Sweet Home 3D furniture ({sh3d.INSTALL_HINT})")
SIZE_TOL = 0.03


def manifest_entries() -> list[sh3d.ManifestEntry]:
    return sh3d.read_manifest()[0]


@pytest.fixture(scope="session")
def lib() -> sh3d.Sh3dLibrary:
    if not HAS_PACKAGE:
        pytest.skip(f"no Sweet Home 3D furniture ({sh3d.INSTALL_HINT})")
    library = sh3d.load_sh3d_library()
    assert library is not None
    return library


# --- synthetic models -----------------------------------------------------------------------------------

# A chair in Sweet Home 3D terms: a seat, and a backrest at the back (-Z; the front faces +Z), Y up.
CHAIR_OBJ = """mtllib chair.mtl
usemtl red
{seat}
usemtl blue
{back}
"""
CHAIR_MTL = "newmtl red\nKd 0.9 0.1 0.1\nnewmtl blue\nKd 0.1 0.1 0.9\n"


def _box_obj(lo: tuple[float, float, float], hi: tuple[float, float, float], first: int) -> str:
    box = trimesh.creation.box(bounds=[lo, hi])
    lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in box.vertices]
    lines += [f"f {a + first} {b + first} {c + first}" for a, b, c in box.faces]
    return "\n".join(lines)


def chair_obj() -> str:
    seat = _box_obj((0, 0, 0), (40, 45, 40), 1)
    back = _box_obj((0, 45, 0), (40, 90, 5), 9)
    return CHAIR_OBJ.format(seat=seat, back=back)


def write_zip(path: Path, files: dict[str, str | bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return path


def entry(model_id: str, zip_name: str, model: str, **kw) -> dict:
    d = {
        "model_id": model_id, "catalog_id": f"Test#{model_id}", "name": "Chair", "category": "chair",
        "zip": zip_name, "model": model, "size_cm": [50.0, 60.0, 100.0], "model_rotation": None,
        "elevation_cm": 0.0, "license": "CC0-1.0", "creator": "tests", "source_url": "", "instance_split": "train",
        "against_wall": False,
    }
    d.update(kw)
    return d


def write_manifest(path: Path, entries: list[dict]) -> Path:
    path.write_text(json.dumps({"format": sh3d.MANIFEST_FORMAT, "models": entries}))
    return path


@pytest.fixture
def synthetic(tmp_path: Path) -> dict[str, Path]:
    furniture = tmp_path / "furniture"
    furniture.mkdir()
    write_zip(furniture / "good.sh3f", {
        "lib/chair/chair.obj": chair_obj(), "lib/chair/chair.mtl": CHAIR_MTL,
        "lib/broken/broken.obj": "v 1 2\nf 1 2 9\nthis is not an obj\n",
    })
    (furniture / "corrupt.sh3f").write_bytes(b"PK\x03\x04 definitely not a zip archive")
    manifest = write_manifest(tmp_path / "manifest.json", [
        entry("sh3d/chair", "good.sh3f", "lib/chair/chair.obj"),
        entry("sh3d/chair-rotated", "good.sh3f", "lib/chair/chair.obj", model_rotation=[0, 0, 1, 0, 1, 0, -1, 0, 0]),
        entry("sh3d/no-such-model", "good.sh3f", "lib/nothing/nothing.obj"),
        entry("sh3d/broken-obj", "good.sh3f", "lib/broken/broken.obj"),
        entry("sh3d/in-corrupt-zip", "corrupt.sh3f", "lib/chair/chair.obj"),
        entry("sh3d/in-missing-zip", "missing.sh3f", "lib/chair/chair.obj"),
        entry("sh3d/bad-category", "good.sh3f", "lib/chair/chair.obj", category="spaceship"),
    ])
    return {"furniture": furniture, "manifest": manifest, "cache": tmp_path / "cache"}


def load(s: dict[str, Path]) -> sh3d.Sh3dLibrary | None:
    return sh3d.load_sh3d_library(furniture=s["furniture"], manifest=s["manifest"], directory=s["cache"])


# --- conversion frame, skips, cache (no package needed) -----------------------------------------------------


def test_conversion_frame_size_and_front(synthetic):
    lib = load(synthetic)
    mesh = lib.mesh("sh3d/chair")
    assert np.allclose(mesh.extents, [0.5, 0.6, 1.0], rtol=1e-3)
    assert abs(mesh.bounds[0, 2]) < 1e-6 and np.allclose(mesh.bounds.mean(axis=0)[:2], 0, atol=1e-6)
    top = mesh.vertices[mesh.vertices[:, 2] > 0.7]
    assert top[:, 1].min() > 0.2  # the backrest (Sweet Home 3D -Z) is at the back, +Y: the front faces -Y
    rotated = lib.mesh("sh3d/chair-rotated")  # modelRotation first: x' = z, so the backrest goes to -X
    assert np.allclose(rotated.extents, [0.5, 0.6, 1.0], rtol=1e-3)
    assert rotated.vertices[rotated.vertices[:, 2] > 0.7][:, 0].max() < -0.15
    glb = trimesh.load(lib.visual_path("sh3d/chair"), force="scene")
    assert np.allclose(glb.extents, [0.5, 0.6, 1.0], rtol=1e-3)
    colours = sorted(tuple(g.visual.material.baseColorFactor[:3]) for g in glb.geometry.values())
    assert colours == [(26, 26, 230), (230, 26, 26)]


def test_broken_entries_are_skipped_with_one_line_each(synthetic, caplog):
    with caplog.at_level(logging.WARNING, logger="cnav_sapien.sh3d"):
        lib = load(synthetic)
    assert lib.model_ids() == ["sh3d/chair", "sh3d/chair-rotated"]
    for bad in ("no-such-model", "broken-obj", "in-corrupt-zip", "in-missing-zip", "bad-category"):
        lines = [r.getMessage() for r in caplog.records if f"sh3d/{bad}" in r.getMessage()]
        assert len(lines) == 1 and "skipped" in lines[0], (bad, lines)
        assert "\n" not in lines[0]
    with pytest.raises(AssetError, match="unknown sh3d model 'sh3d/no-such-model'"):
        lib.info("sh3d/no-such-model")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cnav_sapien.sh3d"):
        load(synthetic)  # cached failures are reported again, never silently dropped
    assert sum("sh3d/broken-obj" in r.getMessage() for r in caplog.records) == 1


def test_missing_package_returns_none(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="cnav_sapien.sh3d"):
        assert sh3d.load_sh3d_library(furniture=tmp_path / "nowhere") is None
    (message,) = [r.getMessage() for r in caplog.records]
    assert "apt-get install sweethome3d-furniture" in message


def test_broken_manifest_returns_none(synthetic, caplog):
    synthetic["manifest"].write_text("{ not json")
    with caplog.at_level(logging.WARNING, logger="cnav_sapien.sh3d"):
        assert load(synthetic) is None
    assert any("manifest" in r.getMessage() for r in caplog.records)


def test_cache_is_reused_and_version_mismatch_rebuilds(synthetic, caplog, monkeypatch):
    lib = load(synthetic)
    index_path = synthetic["cache"] / "index.json"
    index = json.loads(index_path.read_text())
    assert index["cache_version"] == sh3d.CACHE_VERSION and index["manifest_hash"]

    def no_conversion(*args, **kwargs):
        raise AssertionError("a cached model was converted again")

    with monkeypatch.context() as m:
        m.setattr(sh3d.library, "convert_entry", no_conversion)  # where the cache calls it
        assert load(synthetic).model_ids() == lib.model_ids()

    index["cache_version"] = sh3d.CACHE_VERSION - 1
    index_path.write_text(json.dumps(index))
    stale = lib.visual_path("sh3d/chair")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cnav_sapien.sh3d"):
        rebuilt = load(synthetic)
    version_lines = [r.getMessage() for r in caplog.records if "cache version" in r.getMessage()]
    assert len(version_lines) == 1 and "rebuilding" in version_lines[0]
    assert json.loads(index_path.read_text())["cache_version"] == sh3d.CACHE_VERSION
    assert rebuilt.model_ids() == lib.model_ids() and rebuilt.visual_path("sh3d/chair").is_file()
    assert stale.name == rebuilt.visual_path("sh3d/chair").name  # same key: same file, rewritten


def test_split_instances_is_deterministic_and_disjoint():
    ids = [f"sh3d/m{i}" for i in range(10)]
    split = sh3d.split_instances(ids)
    assert split == sh3d.split_instances(list(reversed(ids)))
    assert sum(s == "eval" for s in split.values()) == 3 and set(split.values()) == {"train", "eval"}
    assert sh3d.split_instances(["a", "b"]) in ({"a": "train", "b": "eval"}, {"a": "eval", "b": "train"})
    assert sh3d.split_instances(["a"]) == {"a": "both"}


def test_parse_properties_escapes():
    props = sh3d.parse_properties("a=1\nname#2=Frame H\\u00f4i An\n# comment\nlong=x \\\n   y\nk\\=ey : v\n")
    assert props == {"a": "1", "name#2": "Frame Hôi An", "long": "x y", "k=ey": "v"}


# --- the shipped manifest and credits -------------------------------------------------------------------------


def test_manifest_licenses_categories_and_ids():
    entries = manifest_entries()
    assert len(entries) >= 100
    assert len({e.model_id for e in entries}) == len(entries)
    for e in entries:
        assert e.license in sh3d.PERMISSIVE_LICENSES, e
        assert e.zip in sh3d.SH3D_ZIPS, e  # never the GPL default catalog
        assert e.category in CATEGORIES or re.fullmatch(r"distractor:[a-z_]+", e.category), e
        assert re.fullmatch(r"sh3d/[a-z0-9-]+", e.model_id), e
        assert len(e.size_cm) == 3 and min(e.size_cm) > 0
        assert e.model_rotation is None or len(e.model_rotation) == 9
    covered = {e.category for e in entries}
    assert len(covered & set(CATEGORIES)) >= 18
    assert len({c for c in covered if c.startswith("distractor:")}) >= 5


def test_manifest_instance_splits_are_disjoint():
    entries = manifest_entries()
    for category in {e.category for e in entries}:
        models = [e for e in entries if e.category == category]
        train = {e.model_id for e in models if e.instance_split == "train"}
        evaluation = {e.model_id for e in models if e.instance_split == "eval"}
        assert not train & evaluation
        if len(models) >= 2:
            assert train and evaluation and len(train) + len(evaluation) == len(models), category
        else:
            assert models[0].instance_split == "both"


def test_credits_cover_every_cc_by_model():
    text = sh3d.credits_path().read_text()
    data = json.loads(sh3d.manifest_path().read_text())
    assert text == sh3d.credits_markdown(data)
    rows = {line.split("|")[1].strip(" `"): line for line in text.splitlines() if line.startswith("| `sh3d/")}
    for e in manifest_entries():
        if e.license.startswith("CC-BY"):
            assert e.model_id in rows, e.model_id
            assert e.creator in rows[e.model_id] and e.license in rows[e.model_id]


@needs_package
def test_manifest_is_what_the_script_builds():
    assert sh3d.build_manifest() == json.loads(sh3d.manifest_path().read_text())


# --- the real library -----------------------------------------------------------------------------------------


@needs_package
def test_every_manifest_model_converts_with_catalog_size(lib):
    assert lib.model_ids() == sorted(e.model_id for e in manifest_entries())
    for model_id in lib.model_ids():
        info = lib.info(model_id)
        assert isinstance(info, ModelInfo) and info.source == "sh3d"
        mesh = lib.mesh(model_id)
        assert np.allclose(mesh.extents, info.size, rtol=SIZE_TOL, atol=2e-3), (model_id, mesh.extents, info.size)
        assert abs(mesh.bounds[0, 2]) < 1e-4, model_id  # bottom at z = 0, height along +Z
        assert np.allclose(mesh.bounds.mean(axis=0)[:2], 0, atol=1e-3), model_id
        assert 0 < info.faces <= 1.25 * sh3d.TARGET_FACES and len(mesh.faces) == info.faces, model_id
        assert lib.visual_path(model_id).stat().st_size > 0
    stats = lib.stats()
    assert stats["faces"] < stats["faces_source"]


@needs_package
def test_seats_face_minus_y(lib):
    """Backrests and toilet tanks are at the back (+Y) of every chair, sofa and toilet."""
    for category in ("chair", "sofa", "toilet"):
        for split in ("train", "eval"):
            for info in lib.models(category, split):
                v = lib.mesh(info.model_id).vertices
                top = v[v[:, 2] > 0.75 * info.size[2]]
                assert top[:, 1].mean() > 0.2 * info.size[1] / 2, info.model_id


@needs_package
def test_library_splits_and_info(lib):
    for category in lib.categories():
        train = {m.model_id for m in lib.models(category, "train")}
        evaluation = {m.model_id for m in lib.models(category, "eval")}
        assert train and evaluation
        assert not train & evaluation or train == evaluation  # equal only for a single "both" model
    with pytest.raises(AssetError, match="expected one of: train, eval"):
        lib.models("bed", "test")
    bed = lib.models("bed", "train")[0]
    assert bed.against_wall and bed.license in sh3d.PERMISSIVE_LICENSES and bed.creator
    hull = lib.collision_hull(bed.model_id)
    assert hull.is_convex and np.allclose(hull.extents, bed.size, rtol=SIZE_TOL)


@needs_package
def test_converted_glb_renders_coloured_in_sapien(lib):
    sapien = pytest.importorskip("sapien")
    try:
        scene = sapien.Scene()
    except RuntimeError as e:  # no Vulkan device
        pytest.skip(f"SAPIEN cannot render here: {e}")
    scene.set_ambient_light([0.5, 0.5, 0.5])
    scene.add_directional_light([0.3, 0.5, -1.0], [1.0, 1.0, 1.0])
    builder = scene.create_actor_builder()
    builder.add_visual_from_file(str(lib.visual_path("sh3d/blendswap-ccby-green-stool")))
    builder.build_static()
    camera = scene.add_camera("camera", 64, 64, np.radians(50), 0.01, 10.0)
    camera.set_entity_pose(sapien.Pose([0.0, -1.2, 0.3], [0.7071068, 0.0, 0.0, 0.7071068]))  # looks along +Y
    scene.update_render()
    camera.take_picture()
    rgba = camera.get_picture("Color")
    stool = rgba[..., 3] > 0.5  # alpha is 0 where no object was drawn
    assert stool.sum() > 100
    colour = rgba[..., :3][stool].mean(axis=0)
    assert colour[1] > 1.2 * colour[0] and colour[1] > 2.0 * colour[2], colour  # base colour (95, 163, 11)
