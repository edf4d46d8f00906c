"""The Sweet Home 3D furniture library: real CC0 / CC-BY models from Debian's `sweethome3d-furniture`.

Two halves:

- *Manifest* (`build_manifest`, run by `scripts/build_sh3d_manifest.py`): a curated choice of catalog models
  (`SELECTION`) mapped to the benchmark categories and to some distractor furniture, with license, creator,
  catalog size and a deterministic train / eval instance split, written to `assets/sh3d_manifest.json`
  together with `assets/CREDITS.md`.
- *Library* (`load_sh3d_library`): converts every manifest model once per machine from the package's
  `.sh3f` zips (OBJ + MTL + textures) into GLBs in the canonical frame of `cnav_sapien.assets`, decimated to
  about `TARGET_FACES` faces, with textures baked into per-face-cluster colours, and serves them.

Sweet Home 3D conventions: model units are arbitrary (the catalog gives the size in cm), Y is up and the
front faces +Z; Sweet Home 3D applies the optional catalog `modelRotation` (row-major 3x3, v' = R v) first,
then stretches the model's bounding box to the catalog width (x), height (y) and depth (z). The canonical
frame adds a +90 deg rotation about X, (x, y, z) -> (x, -z, y), so Z is up and the front faces -Y.

Why bake textures into colours: decimation does not carry UVs, and at the benchmark's 128 x 128 images
per-face colours (a few k-means clusters per textured material) keep most of the look for a fraction of the
cost; SAPIEN renders the resulting GLB materials' base colours directly.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import posixpath
import re
import time
import zipfile
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh
from trimesh.resolvers import Resolver

from .assets import (
    INSTANCE_SPLITS,
    AssetError,
    ModelInfo,
    cache_root,
    repo_root,
    stable_hash,
)
from .constants import CATEGORIES
from .fileio import atomic_write_bytes, directory_lock, file_sha256

log = logging.getLogger(__name__)

FURNITURE_DIR = Path("/usr/share/sweethome3d/furniture")
FURNITURE_DIR_ENV = "CNAV_SH3D_DIR"  # overrides FURNITURE_DIR (tests, other distributions)
INSTALL_HINT = "apt-get install sweethome3d-furniture"
MANIFEST_FORMAT = 1
CACHE_VERSION = 1  # bump when the conversion changes: caches of other versions are detected and rebuilt
TARGET_FACES = 3000  # per model after decimation (lavapipe renders ~6M triangles/s)
MIN_GROUP_FACES = 12  # a material keeps at least this many faces when decimated
TEXTURE_CLUSTERS = 4  # colours per textured material after baking
EVAL_FRACTION = 0.3  # share of a category's models held out for evaluation houses


def manifest_path() -> Path:
    return repo_root() / "assets" / "sh3d_manifest.json"


def credits_path() -> Path:
    return repo_root() / "assets" / "CREDITS.md"


def furniture_dir() -> Path:
    return Path(os.environ.get(FURNITURE_DIR_ENV, FURNITURE_DIR))


@dataclass(frozen=True)
class Sh3dZip:
    """One `.sh3f` library of the package: the prefix of its model ids and its license."""

    slug: str
    spdx: str
    holder: str  # the copyright line the library's LICENSE.TXT asks to keep
    url: str  # where the models come from


# Only permissive libraries: the package holds no GPL model (the GPL default catalog ships with the
# sweethome3d application, not with this package). Reallusion's zip (people) is not used.
SH3D_ZIPS: dict[str, Sh3dZip] = {
    "BlendSwap-CC-0.sh3f": Sh3dZip("blendswap-cc0", "CC0-1.0", "Blend Swap contributors", "https://www.blendswap.com"),
    "BlendSwap-CC-BY.sh3f": Sh3dZip(
        "blendswap-ccby", "CC-BY-3.0", "Blend Swap contributors", "https://www.blendswap.com"
    ),
    "KatorLegaz.sh3f": Sh3dZip(
        "katorlegaz", "CC-BY-3.0-US", "Copyright (C) 2003-2008 Andrew Kator & Jennifer Legaz",
        "http://www.katorlegaz.com",
    ),
    "Scopia.sh3f": Sh3dZip(
        "scopia", "CC-BY-3.0", "Copyright (C) Emmanuel Puybaret / eTeks and Scopia Visual Interfaces Systems, s.l.",
        "http://www.scopia.es",
    ),
}
PERMISSIVE_LICENSES = ("CC0-1.0", "CC-BY-3.0", "CC-BY-3.0-US")
PACKAGE_URL = "https://www.sweethome3d.com/freeModels.jsp (Debian package sweethome3d-furniture)"

# Curated catalog ids per benchmark category (`CATEGORIES`) and per distractor kind. Left out on purpose:
# wall-mounted pieces (shower heads, upper cabinets, hanging lamps), table-top frames ("picture") and
# cushions (none in the package: procedural), people, vehicles and outdoor pieces.
SELECTION: dict[str, tuple[str, ...]] = {
    "bed": (
        "Blend Swap CC-0#bed1", "Blend Swap CC-0#bed2", "Blend Swap CC-0#bedWithTexture", "Blend Swap CC-0#bed3",
        "Blend Swap CC-BY#lettoCloud", "Blend Swap CC-BY#juniorBed", "Scopia#bed1", "Scopia#iron_bed",
        "Scopia#children_bed", "Scopia#captains-bed",
    ),
    "cabinet": (
        "Blend Swap CC-0#cupboard", "Blend Swap CC-0#highCabinet", "Blend Swap CC-BY#wardrobe",
        "Blend Swap CC-BY#wardrobe2", "Blend Swap CC-0#wardrobeWithSlidingDoors", "Scopia#wardrobe1",
        "Blend Swap CC-0#televisionCabinet",
    ),
    "chair": (
        "Blend Swap CC-0#armchair", "Blend Swap CC-0#antiqueChair", "Blend Swap CC-0#chair2",
        "Blend Swap CC-BY#plaidChair", "Blend Swap CC-BY#kitchenChair", "Blend Swap CC-BY#chair3",
        "Blend Swap CC-0#thonet", "Kator Legaz#dining-chair", "Scopia#chair3", "Scopia#office_chair",
        "Scopia#armchair", "Blend Swap CC-BY#armchair1",
    ),
    "chest_of_drawers": (
        "Blend Swap CC-0#bedsideTable2", "Blend Swap CC-BY#bedsideTable", "Blend Swap CC-BY#chest",
        "Blend Swap CC-BY#dresserWithDrawers", "Scopia#changing-table", "Scopia#dressing-table",
        "Blend Swap CC-0#drawersCabinet", "Kator Legaz#filing-cabinet",
    ),
    "clothes": (
        "Kator Legaz#hanging-clothes1", "Kator Legaz#hanging-clothes2", "Scopia#clothes-rack",
        "Scopia#clothes-horse", "Scopia#clothes-basket", "Blend Swap CC-BY#suit", "Scopia#folded_clothes",
        "Scopia#blouson",
    ),
    "counter": (
        "Blend Swap CC-BY#kitchenIsland", "Blend Swap CC-0#islandExtension", "Blend Swap CC-BY#kitchenLowerCabinet",
        "Blend Swap CC-0#lowerCabinet",
    ),
    "fireplace": ("Scopia#fireplace1", "Scopia#fireplace2", "Scopia#chimney", "Scopia#round-chimney"),
    "gym_equipment": (
        "Blend Swap CC-BY#abdominalBench", "Blend Swap CC-BY#fitnessTower", "Blend Swap CC-BY#treadmill",
        "Scopia#indoor-bike", "Scopia#punching-ball",
    ),
    "plant": (
        "Blend Swap CC-0#decorativePlant", "Blend Swap CC-BY#decorativePlant", "Blend Swap CC-BY#mediumIndoorPlant",
        "Blend Swap CC-BY#yuccaPlant", "Blend Swap CC-0#plant", "Scopia#ficus", "Scopia#maceta",
        "Blend Swap CC-0#augalas", "Scopia#bonsai-tree", "Blend Swap CC-BY#spider_plant",
    ),
    "seating": (
        "Kator Legaz#bench", "Blend Swap CC-BY#classSeat", "Kator Legaz#painted-bench", "Blend Swap CC-0#bench",
        "Scopia#wood_bank",
    ),
    "shower": ("Blend Swap CC-0#showerStall", "Blend Swap CC-0#showerDoor", "Kator Legaz#showerCurtain"),
    "sink": (
        "Blend Swap CC-0#washbasin", "Blend Swap CC-BY#washbasin_jay_hardy", "Blend Swap CC-0#modernVanity",
        "Scopia#bathroom_vanity", "Scopia#double_vanity", "Blend Swap CC-BY#kitchenSink",
        "Blend Swap CC-0#sinkCabinet",
    ),
    "sofa": (
        "Blend Swap CC-0#sofa", "Blend Swap CC-0#couch2", "Blend Swap CC-BY#couch3", "Blend Swap CC-0#couch",
        "Blend Swap CC-BY#sofa3", "Blend Swap CC-0#sofa2", "Blend Swap CC-BY#sofa2", "Kator Legaz#mid-century-sofa",
        "Scopia#sofa_white_beige", "Scopia#leather_sofa",
    ),
    "stool": (
        "Blend Swap CC-0#stool2", "Blend Swap CC-0#silla2", "Blend Swap CC-0#stool", "Scopia#kitchen_stool",
        "Blend Swap CC-BY#green_stool", "Kator Legaz#bar-stool", "Blend Swap CC-0#pianoBench", "Scopia#puff",
    ),
    "table": (
        "Blend Swap CC-0#table", "Blend Swap CC-BY#table", "Blend Swap CC-0#oakTable", "Scopia#table4",
        "Scopia#round-table", "Blend Swap CC-BY#coffeeTable", "Blend Swap CC-0#lbDesk", "Blend Swap CC-BY#simpleDesk",
        "Kator Legaz#glass-dining-table", "Blend Swap CC-0#tableWithTablecloth",
    ),
    "toilet": (
        "Blend Swap CC-0#toiletsUnit", "Blend Swap CC-BY#modernToilet", "Blend Swap CC-BY#toilets_unit_jay_hardy",
    ),
    "towel": ("Blend Swap CC-0#towel2", "Blend Swap CC-BY#radiatorAndTowels", "Blend Swap CC-0#towel3"),
    "tv_monitor": (
        "Blend Swap CC-0#led_tv", "Scopia#tv", "Scopia#wall-flat-tv", "Kator Legaz#apple-imac-1998", "Scopia#apple_pc",
    ),
    "bathtub": ("Blend Swap CC-BY#bath_jay_hardy", "Scopia#corner_bathtub", "Scopia#islandBath"),
    "distractor:lamp": ("Scopia#living_lamp", "Kator Legaz#pedestal-vase-lamp", "Scopia#little_lamp3"),
    "distractor:shelving": (
        "Blend Swap CC-0#shelves", "Blend Swap CC-0#verticalShelves", "Kator Legaz#utility-shelving",
        "Scopia#kids_shelves", "Blend Swap CC-0#bookcase", "Blend Swap CC-BY#bookcase", "Kator Legaz#full-bookcase",
    ),
    "distractor:rug": ("Kator Legaz#oriental-rug", "Scopia#round-carpet", "Kator Legaz#bathmat", "Scopia#doormat"),
    "distractor:appliance": (
        "Blend Swap CC-0#refrigerator", "Kator Legaz#fridge", "Blend Swap CC-BY#washing_machine",
        "Scopia#clothes_washing_machine", "Blend Swap CC-BY#largeStove", "Blend Swap CC-0#doubleOven",
    ),
    "distractor:piano": ("Blend Swap CC-BY#piano", "Blend Swap CC-0#pianoAQueue"),
    "distractor:radiator": ("Blend Swap CC-0#radiator", "Blend Swap CC-0#radiator3"),
    "distractor:vase": ("Scopia#vase5",),
    "distractor:trash_can": ("Kator Legaz#bullet-trash-can", "Blend Swap CC-0#dustbin"),
}

# Placed with the back to a wall: per category, then per model where a model differs from its category.
AGAINST_WALL_CATEGORIES = frozenset({
    "bed", "cabinet", "chest_of_drawers", "clothes", "counter", "fireplace", "shower", "sink", "sofa", "toilet",
    "towel", "tv_monitor", "bathtub", "distractor:shelving", "distractor:appliance", "distractor:piano",
    "distractor:radiator",
})
AGAINST_WALL_OVERRIDES: dict[str, bool] = {
    "Blend Swap CC-BY#kitchenIsland": False, "Blend Swap CC-0#islandExtension": False, "Scopia#islandBath": False,
    "Blend Swap CC-0#pianoAQueue": False, "Scopia#clothes-horse": False, "Scopia#clothes-basket": False,
    "Scopia#folded_clothes": False, "Scopia#blouson": False, "Kator Legaz#apple-imac-1998": False,
    "Scopia#apple_pc": False, "Blend Swap CC-0#lbDesk": True, "Blend Swap CC-BY#simpleDesk": True,
}


# --- the catalog of a .sh3f zip ----------------------------------------------------------------------


@dataclass(frozen=True)
class CatalogEntry:
    """One piece of furniture of a Sweet Home 3D catalog (`PluginFurnitureCatalog.properties`)."""

    zip: str  # file name of the .sh3f library
    catalog_id: str
    name: str
    sh3d_category: str
    creator: str
    model: str  # path of the OBJ inside the zip (no leading slash)
    size_cm: tuple[float, float, float]  # width (x), depth (z), height (y) in Sweet Home 3D terms
    model_rotation: tuple[float, ...] | None  # row-major 3x3
    elevation_cm: float
    door_or_window: bool


def parse_properties(text: str) -> dict[str, str]:
    """A Java `.properties` file (ISO-8859-1 with `\\uXXXX` escapes and `\\` line continuations)."""
    out: dict[str, str] = {}
    lines = iter(text.splitlines())
    for raw in lines:
        line = raw.lstrip()
        if not line or line[0] in "#!":
            continue
        while _continued(line):
            line = line[:-1] + next(lines, "").lstrip()
        match = re.match(r"((?:\\.|[^=:\s\\])*)\s*[=:\s]\s*(.*)$", line)
        if match is None:
            out[_unescape(line)] = ""
            continue
        out[_unescape(match.group(1))] = _unescape(match.group(2))
    return out


def _continued(line: str) -> bool:
    return (len(line) - len(line.rstrip("\\"))) % 2 == 1


def _unescape(s: str) -> str:
    def repl(m: re.Match) -> str:
        c = m.group(1)
        if c.startswith("u"):
            return chr(int(c[1:], 16))
        return {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}.get(c, c)

    return re.sub(r"\\(u[0-9a-fA-F]{4}|.)", repl, s)


def read_catalog(zip_path: Path) -> list[CatalogEntry]:
    """Every piece of furniture of one `.sh3f` library, in catalog order."""
    with zipfile.ZipFile(zip_path) as zf:
        props = parse_properties(zf.read("PluginFurnitureCatalog.properties").decode("latin-1"))
    pieces: dict[int, dict[str, str]] = {}
    for key, value in props.items():
        name, sep, index = key.rpartition("#")
        if sep and index.isdigit():
            pieces.setdefault(int(index), {})[name] = value
    entries = []
    for _, p in sorted(pieces.items()):
        if "id" not in p or "model" not in p:
            continue
        rotation = tuple(float(x) for x in p["modelRotation"].split()) if p.get("modelRotation") else None
        entries.append(CatalogEntry(
            zip=zip_path.name,
            catalog_id=p["id"],
            name=p.get("name", p["id"]),
            sh3d_category=p.get("category", ""),
            creator=p.get("creator", ""),
            model=p["model"].lstrip("/"),
            size_cm=(float(p["width"]), float(p["depth"]), float(p["height"])),
            model_rotation=rotation,
            elevation_cm=float(p.get("elevation", 0.0)),
            door_or_window=p.get("doorOrWindow", "false") == "true",
        ))
    return entries


def model_slug(entry: CatalogEntry) -> str:
    """`<library>-<catalog name>`, e.g. "scopia-captains-bed" for "Scopia#captains-bed"."""
    name = re.sub(r"[^a-z0-9]+", "-", entry.catalog_id.split("#", 1)[-1].lower()).strip("-")
    return f"{SH3D_ZIPS[entry.zip].slug}-{name}"


@dataclass(frozen=True)
class SourceCredit:
    """What a model's own license file (Blend Swap models carry one) says."""

    license: str | None
    title: str | None
    author: str | None
    url: str | None


def read_model_credit(zf: zipfile.ZipFile, model: str) -> SourceCredit:
    folder = posixpath.dirname(model) + "/"
    names = [n for n in zf.namelist() if n.startswith(folder) and "license" in n.lower() and n.count("/") == 2]
    if not names:
        return SourceCredit(None, None, None, None)
    text = zf.read(sorted(names)[0]).decode("utf-8", errors="replace")
    title = author = None
    if m := re.search(r'Thank you for downloading "(.+?)" by (.+)', text):
        title, author = m.group(1).strip(), m.group(2).strip()
    elif m := re.search(r"<title>\s*(.+?) by (.+?) - \d+ - Creative Commons License</title>", text, re.S):
        title, author = m.group(1).strip(), m.group(2).strip()
    lic = None
    lowered = text.lower()
    if "creative commons zero" in lowered or "publicdomain/zero" in lowered:
        lic = "CC0-1.0"
    elif re.search(r"attribution[- ]share ?alike|noncommercial|non-commercial|licenses/by-(sa|nc|nd)", lowered):
        lic = "other"
    elif "creative commons attribution 3.0" in lowered or "licenses/by/3.0" in lowered:
        lic = "CC-BY-3.0"
    url = None
    if m := re.search(r"https?://www\.blendswap\.com/blends/view/\d+", text):
        url = m.group(0).replace("http://", "https://")
    return SourceCredit(lic, title, author, url)


# --- the manifest -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ManifestEntry:
    """One chosen model, as stored in `assets/sh3d_manifest.json`."""

    model_id: str  # "sh3d/<slug>"
    catalog_id: str
    name: str
    category: str  # a benchmark category or "distractor:<kind>"
    zip: str
    model: str  # OBJ path inside the zip
    size_cm: tuple[float, float, float]  # catalog width, depth, height
    model_rotation: tuple[float, ...] | None
    elevation_cm: float
    license: str
    creator: str
    source_url: str
    instance_split: str  # "train", "eval" or "both"
    against_wall: bool

    @classmethod
    def from_json(cls, d: dict) -> ManifestEntry:
        rotation = d.get("model_rotation")
        return cls(
            model_id=str(d["model_id"]), catalog_id=str(d["catalog_id"]), name=str(d["name"]),
            category=str(d["category"]), zip=str(d["zip"]), model=str(d["model"]),
            size_cm=tuple(float(x) for x in d["size_cm"]),
            model_rotation=None if rotation is None else tuple(float(x) for x in rotation),
            elevation_cm=float(d.get("elevation_cm", 0.0)), license=str(d["license"]), creator=str(d["creator"]),
            source_url=str(d.get("source_url", "")), instance_split=str(d["instance_split"]),
            against_wall=bool(d["against_wall"]),
        )

    def to_json(self) -> dict:
        d = asdict(self)
        d["size_cm"] = list(self.size_cm)
        d["model_rotation"] = None if self.model_rotation is None else list(self.model_rotation)
        return d


def split_instances(model_ids: Iterable[str], *, eval_fraction: float = EVAL_FRACTION) -> dict[str, str]:
    """Deterministic train / eval split of one category's models ("both" for a single model).

    Models are ordered by a hash of their id, so adding a model to a category moves few others.
    """
    ids = sorted(set(model_ids))
    if len(ids) == 1:
        return {ids[0]: "both"}
    ranked = sorted(ids, key=lambda m: stable_hash("instance-split", m))
    n_eval = min(len(ids) - 1, max(1, round(eval_fraction * len(ids))))
    return {m: ("eval" if i < n_eval else "train") for i, m in enumerate(ranked)}


def is_known_category(category: str) -> bool:
    return category in CATEGORIES or (category.startswith("distractor:") and len(category) > len("distractor:"))


def build_manifest(furniture: Path | None = None) -> dict:
    """The manifest of `SELECTION`, checked against the installed package (licenses, files, sizes)."""
    furniture = furniture or furniture_dir()
    catalogs: dict[str, CatalogEntry] = {}
    for zip_name in SH3D_ZIPS:
        path = furniture / zip_name
        if not path.is_file():
            raise AssetError(f"{path} not found: {INSTALL_HINT}")
        catalogs.update({e.catalog_id: e for e in read_catalog(path)})
    chosen: list[tuple[str, CatalogEntry]] = []
    seen: set[str] = set()
    for category, ids in SELECTION.items():
        if not is_known_category(category):
            raise AssetError(f"unknown category {category!r} (expected one of: {', '.join(CATEGORIES)}, "
                             "or distractor:<kind>)")
        for catalog_id in ids:
            if catalog_id not in catalogs:
                raise AssetError(f"catalog id {catalog_id!r} not found in {furniture}")
            if catalog_id in seen:
                raise AssetError(f"catalog id {catalog_id!r} chosen twice")
            seen.add(catalog_id)
            chosen.append((category, catalogs[catalog_id]))

    entries: list[ManifestEntry] = []
    zips: dict[str, zipfile.ZipFile] = {}
    try:
        for category, cat in chosen:
            zf = zips.setdefault(cat.zip, zipfile.ZipFile(furniture / cat.zip))
            if cat.model not in zf.namelist():
                raise AssetError(f"{cat.catalog_id}: {cat.model} missing from {cat.zip}")
            if cat.door_or_window:
                raise AssetError(f"{cat.catalog_id} is a door or window")
            lib = SH3D_ZIPS[cat.zip]
            credit = read_model_credit(zf, cat.model)
            license_ = credit.license or lib.spdx
            if license_ not in PERMISSIVE_LICENSES:
                raise AssetError(f"{cat.catalog_id}: license {license_!r} is not one of {PERMISSIVE_LICENSES}")
            creator = cat.creator or (credit.author or lib.holder)
            entries.append(ManifestEntry(
                model_id=f"sh3d/{model_slug(cat)}", catalog_id=cat.catalog_id, name=cat.name, category=category,
                zip=cat.zip, model=cat.model, size_cm=cat.size_cm, model_rotation=cat.model_rotation,
                elevation_cm=cat.elevation_cm, license=license_, creator=creator,
                source_url=credit.url or lib.url, instance_split="",
                against_wall=AGAINST_WALL_OVERRIDES.get(cat.catalog_id, category in AGAINST_WALL_CATEGORIES),
            ))
    finally:
        for zf in zips.values():
            zf.close()

    splits: dict[str, str] = {}
    for category in SELECTION:
        splits.update(split_instances(e.model_id for e in entries if e.category == category))
    entries = sorted(
        (ManifestEntry(**{**asdict(e), "instance_split": splits[e.model_id]}) for e in entries),
        key=lambda e: (e.category, e.model_id),
    )
    return {
        "format": MANIFEST_FORMAT,
        "source": PACKAGE_URL,
        "units": "size_cm: Sweet Home 3D catalog width, depth, height in cm; model_rotation: row-major 3x3",
        "models": [e.to_json() for e in entries],
    }


def credits_markdown(manifest: dict) -> str:
    """`assets/CREDITS.md`: every CC-BY model with its creator, license and source; CC0 ones listed too."""
    entries = [ManifestEntry.from_json(d) for d in manifest["models"]]
    lines = [
        "# Credits",
        "",
        "Furniture models from the Sweet Home 3D additional libraries, as packaged by Debian",
        f"(`sweethome3d-furniture`, {PACKAGE_URL.split(' ')[0]}). cnav-sapien does not ship the models: each",
        "machine converts them into `data/cache/assets/` (changes: converted to GLB, rescaled to the catalog",
        "size, decimated, textures baked into colours); the converted files keep the models' licenses.",
        "Generated by `scripts/build_sh3d_manifest.py`: do not edit by hand.",
        "",
        "## Creative Commons Attribution models",
        "",
        "| model | name | creator | license | source |",
        "|---|---|---|---|---|",
    ]
    for e in sorted(entries, key=lambda e: e.model_id):
        if e.license.startswith("CC-BY"):
            holder = SH3D_ZIPS[e.zip].holder if e.zip != "BlendSwap-CC-BY.sh3f" else ""
            creator = e.creator + (f" ({holder})" if holder and holder not in e.creator else "")
            lines.append(f"| `{e.model_id}` | {e.name} | {creator} | {_license_link(e.license)} | {e.source_url} |")
    lines += [
        "",
        "## Public domain (CC0) models",
        "",
        "No attribution is required; listed for reference.",
        "",
        "| model | name | creator | source |",
        "|---|---|---|---|",
    ]
    for e in sorted(entries, key=lambda e: e.model_id):
        if e.license == "CC0-1.0":
            lines.append(f"| `{e.model_id}` | {e.name} | {e.creator} | {e.source_url} |")
    lines += ["", "Floor and wall textures are generated by `cnav_sapien/textures.py` (no third-party content).", ""]
    return "\n".join(lines)


def _license_link(spdx: str) -> str:
    urls = {
        "CC-BY-3.0": "https://creativecommons.org/licenses/by/3.0/",
        "CC-BY-3.0-US": "https://creativecommons.org/licenses/by/3.0/us/",
        "CC0-1.0": "https://creativecommons.org/publicdomain/zero/1.0/",
    }
    return f"[{spdx}]({urls[spdx]})"


def write_manifest(
    furniture: Path | None = None, manifest: Path | None = None, credits: Path | None = None
) -> dict:
    """Build the manifest and write it with its CREDITS file (atomically); returns the manifest."""
    data = build_manifest(furniture)
    atomic_write_bytes(manifest or manifest_path(), (json.dumps(data, indent=1) + "\n").encode())
    atomic_write_bytes(credits or credits_path(), credits_markdown(data).encode())
    return data


def build_and_report(
    *, furniture: Path | None = None, manifest: Path | None = None, credits: Path | None = None,
    convert: bool = False, workers: int = 1,
) -> dict:
    """`scripts/build_sh3d_manifest.py`: write the manifest and credits, print a summary (and convert)."""
    data = write_manifest(furniture, manifest, credits)
    entries = [ManifestEntry.from_json(d) for d in data["models"]]
    print(f"wrote {manifest or manifest_path()} ({len(entries)} models) and {credits or credits_path()}")
    for category in sorted({e.category for e in entries}):
        counts = {s: sum(e.category == category and e.instance_split == s for e in entries)
                  for s in ("train", "eval", "both")}
        print(f"  {category:24s} train {counts['train']:2d}  eval {counts['eval']:2d}  both {counts['both']:2d}")
    if convert:
        logging.basicConfig(format="%(message)s")
        logging.getLogger(__name__).setLevel(logging.INFO)
        start = time.perf_counter()
        lib = load_sh3d_library(furniture=furniture, manifest=manifest, workers=workers)
        if lib is not None:
            s = lib.stats()
            print(f"converted {s['models']} models in {time.perf_counter() - start:.1f} s wall "
                  f"({s['seconds']:.1f} s of conversion): {s['faces_source']} -> {s['faces']} faces "
                  f"(largest model {s['faces_max']})")
    return data


def read_manifest(path: Path | None = None) -> tuple[list[ManifestEntry], str]:
    """The manifest's entries and its hash; raises AssetError on a missing or malformed file."""
    path = path or manifest_path()
    try:
        raw = path.read_bytes()
        data = json.loads(raw)
        if data.get("format") != MANIFEST_FORMAT:
            raise AssetError(f"format {data.get('format')!r} (expected {MANIFEST_FORMAT})")
        entries = [ManifestEntry.from_json(d) for d in data["models"]]
    except AssetError as e:
        raise AssetError(f"sh3d manifest {path}: {e}") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise AssetError(f"sh3d manifest {path} cannot be read: {e!r}") from None
    return entries, hashlib.sha256(raw).hexdigest()[:16]


# --- conversion ---------------------------------------------------------------------------------------


class _ZipResolver(Resolver):
    """Resolves MTL and texture names relative to the OBJ's folder in the zip (case-insensitively)."""

    def __init__(self, zf: zipfile.ZipFile, folder: str):
        self.zf, self.folder = zf, folder
        self.names = {n.lower(): n for n in zf.namelist()}

    def get(self, name: str) -> bytes:
        path = posixpath.normpath(posixpath.join(self.folder, name.strip().replace("\\", "/")))
        found = self.names.get(path.lower())
        if found is None:
            raise KeyError(name)
        return self.zf.read(found)

    def namespaced(self, namespace: str) -> _ZipResolver:
        return _ZipResolver(self.zf, posixpath.join(self.folder, namespace))

    def write(self, name: str, data: bytes) -> None:
        raise NotImplementedError("read-only")

    def keys(self) -> Iterator[str]:
        return iter(())


@dataclass(frozen=True)
class ConvertedModel:
    """A model converted into the cache: faces before/after decimation and the conversion time."""

    glb: bytes
    vertices: np.ndarray  # (n, 3) float32, canonical frame
    faces: np.ndarray  # (m, 3) int32
    faces_source: int
    seconds: float


def sh3d_to_canonical(
    vertices: np.ndarray, size_cm: tuple[float, float, float], model_rotation: tuple[float, ...] | None
) -> np.ndarray:
    """Sweet Home 3D placement of raw OBJ vertices, then Y-up cm -> Z-up m with the front facing -Y."""
    v = np.asarray(vertices, dtype=np.float64)
    if model_rotation is not None:
        v = v @ np.asarray(model_rotation, dtype=np.float64).reshape(3, 3).T
    w, d, h = size_cm
    v = _fit_box(v, np.array([w, h, d]), bottom_axis=1)
    return np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1) / 100.0


def _fit_box(v: np.ndarray, size: np.ndarray, *, bottom_axis: int) -> np.ndarray:
    """Stretch the bounding box of `v` to `size`, centred on the origin with its bottom on 0 along `bottom_axis`."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = hi - lo
    scale = np.where(extent > 1e-9, size / np.maximum(extent, 1e-12), 1.0)
    out = (v - (lo + hi) / 2) * scale
    out[:, bottom_axis] -= out[:, bottom_axis].min()
    return out


def _face_colors(geom: trimesh.Trimesh) -> np.ndarray:
    """(m, 4) float RGBA in [0, 1] per face: the material colour, times the texture where there is one."""
    material = getattr(geom.visual, "material", None)
    n = len(geom.faces)
    if material is None:
        return np.tile([0.7, 0.7, 0.7, 1.0], (n, 1))
    if isinstance(material, trimesh.visual.material.PBRMaterial):
        material = material.to_simple()
    rgba = np.asarray(material.diffuse, dtype=np.float64) / 255.0
    kwargs = getattr(material, "kwargs", {}) or {}
    if "d" in kwargs:
        rgba[3] = float(np.ravel(kwargs["d"])[0])
    elif "tr" in kwargs:
        rgba[3] = 1.0 - float(np.ravel(kwargs["tr"])[0])
    colors = np.tile(rgba, (n, 1))
    uv = getattr(geom.visual, "uv", None)
    image = getattr(material, "image", None)
    if image is None or uv is None or len(uv) != len(geom.vertices):
        return colors
    tri_uv = np.asarray(uv, dtype=np.float64)[geom.faces]  # (m, 3, 2)
    centre = tri_uv.mean(axis=1, keepdims=True)
    samples = np.concatenate([centre, (tri_uv + centre) / 2], axis=1)  # 4 points per face
    texels = trimesh.visual.color.uv_to_color(samples.reshape(-1, 2), image).reshape(n, 4, 4) / 255.0
    alpha = texels[..., 3:4]
    weight = np.maximum(alpha, 1e-3)
    rgb = (texels[..., :3] * weight).sum(axis=1) / weight.sum(axis=1)
    colors[:, :3] *= rgb
    # alpha-cut textures (leaves): mostly covered faces become opaque, mostly empty ones are dropped later
    colors[:, 3] *= np.where(alpha.mean(axis=1)[:, 0] >= 0.35, 1.0, 0.0)
    return colors


def _kmeans_colors(colors: np.ndarray, weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic weighted k-means of RGB colours: (labels, centres)."""
    unique = np.unique(np.round(colors[:, :3], 3), axis=0)
    k = min(k, len(unique))
    luma = colors[:, :3] @ np.array([0.299, 0.587, 0.114])
    order = np.argsort(luma, kind="stable")
    centres = colors[order[((np.arange(k) + 0.5) / k * len(order)).astype(int)], :3]
    labels = np.zeros(len(colors), dtype=np.int64)
    for _ in range(8):
        dist = ((colors[:, None, :3] - centres[None]) ** 2).sum(-1)
        labels = dist.argmin(axis=1)
        for j in range(k):
            mask = labels == j
            if mask.any():
                centres[j] = np.average(colors[mask, :3], axis=0, weights=weights[mask])
    return labels, centres


def _decimate(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """About `target` faces: quadric decimation, then vertex clustering where non-manifold or doubled
    surfaces (common in these models) stop the quadric collapse."""
    v, f = _cluster(vertices, faces, 0.0)
    if len(f) > target:
        v, f = _quadric(v, f, target)
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    cell = diag / 2000
    while len(f) > 1.25 * target and cell < diag / 20:
        v, f = _cluster(v, f, cell)
        if len(f) > target:
            v, f = _quadric(v, f, target)
        cell *= 2
    return v, f


def _quadric(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    import fast_simplification

    v2, f2 = fast_simplification.simplify(
        v.astype(np.float32), f.astype(np.int32), target_reduction=1 - target / len(f)
    )
    return _cluster(np.asarray(v2, dtype=np.float64), np.asarray(f2), 0.0)


def _cluster(v: np.ndarray, f: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices sharing a grid cell (exactly equal ones for cell 0); drop degenerate, repeated
    (also reversed: materials are double-sided) and unreferenced elements."""
    keys = np.round(v, 9) if cell <= 0 else np.floor(v / cell)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, v)
    merged /= counts[:, None]
    nf = inverse[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    nf = nf[np.sort(first)]
    used, remap = np.unique(nf, return_inverse=True)
    return merged[used], remap.reshape(-1, 3)


def _load_obj(zf: zipfile.ZipFile, model: str) -> list[trimesh.Trimesh]:
    try:
        data = zf.read(model)
    except KeyError:
        raise AssetError(f"{model} missing from {Path(zf.filename or '').name}") from None
    try:
        scene = trimesh.load(
            io.BytesIO(data), file_type="obj", resolver=_ZipResolver(zf, posixpath.dirname(model)),
            force="scene", process=False,
        )
    except Exception as e:  # trimesh raises many kinds on broken files
        raise AssetError(f"{model} cannot be parsed: {e!r}") from None
    geoms = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise AssetError(f"{model} holds no triangles")
    return geoms


def convert_entry(entry: ManifestEntry, zip_path: Path, *, target_faces: int = TARGET_FACES) -> ConvertedModel:
    """Convert one manifest model into the canonical frame: decimated, colours baked, as GLB bytes."""
    start = time.perf_counter()
    try:
        zf = zipfile.ZipFile(zip_path)
    except (OSError, zipfile.BadZipFile) as e:
        raise AssetError(f"{zip_path} cannot be opened: {e}") from None
    with zf:
        geoms = _load_obj(zf, entry.model)
        groups = []  # (vertices, faces, per-face RGBA)
        for g in geoms:
            colors = _face_colors(g)
            keep = colors[:, 3] > 0.02
            if keep.any():
                groups.append((np.asarray(g.vertices, dtype=np.float64), np.asarray(g.faces)[keep], colors[keep]))
    if not groups:
        raise AssetError(f"{entry.model} holds only fully transparent faces")
    faces_source = sum(len(f) for _, f, _ in groups)
    all_vertices = np.concatenate([v for v, _, _ in groups])
    placed = sh3d_to_canonical(all_vertices, entry.size_cm, entry.model_rotation)
    offsets = np.cumsum([0] + [len(v) for v, _, _ in groups])

    budget = target_faces / max(faces_source, 1)
    parts: dict[tuple[int, int, int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    for i, (_, faces, colors) in enumerate(groups):
        vertices = placed[offsets[i]:offsets[i + 1]]
        target = len(faces) if budget >= 1 else max(MIN_GROUP_FACES, round(len(faces) * budget))
        v, f = _decimate(vertices, faces, target)
        if not len(f):
            continue
        labels = _color_labels(vertices, faces, colors, v, f)
        for label, rgba in labels:
            parts.setdefault(tuple(int(round(c * 255)) for c in rgba), []).append((v, f[label]))
    if not parts:
        raise AssetError(f"{entry.model}: nothing left after decimation")

    # one submesh per colour; then stretch again so decimation never changes the catalog size
    submeshes = []
    for rgba, pieces in sorted(parts.items()):
        mesh = trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False) for v, f in pieces])
        mesh.remove_unreferenced_vertices()
        submeshes.append((rgba, mesh))
    stacked = np.concatenate([m.vertices for _, m in submeshes])
    w, d, h = (s / 100.0 for s in entry.size_cm)
    fitted = _fit_box(stacked, np.array([w, d, h]), bottom_axis=2)
    scene = trimesh.Scene()
    occupancy_v, occupancy_f, offset = [], [], 0
    for i, (rgba, mesh) in enumerate(submeshes):
        mesh = trimesh.Trimesh(fitted[offset:offset + len(mesh.vertices)], mesh.faces, process=False)
        occupancy_v.append(mesh.vertices)
        occupancy_f.append(mesh.faces + offset)
        offset += len(mesh.vertices)
        shaded = trimesh.graph.smooth_shade(mesh, angle=np.radians(35))
        shaded.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            name=f"c{i:02d}", baseColorFactor=rgba, metallicFactor=0.0, roughnessFactor=0.75, doubleSided=True,
            alphaMode="BLEND" if rgba[3] < 250 else "OPAQUE",
        ))
        scene.add_geometry(shaded, geom_name=f"part{i:02d}")
    glb = trimesh.exchange.gltf.export_glb(scene, include_normals=True)
    return ConvertedModel(
        glb=glb,
        vertices=np.concatenate(occupancy_v).astype(np.float32),
        faces=np.concatenate(occupancy_f).astype(np.int32),
        faces_source=faces_source,
        seconds=time.perf_counter() - start,
    )


def _color_labels(
    vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, new_v: np.ndarray, new_f: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Colours of the decimated faces: (face mask, RGBA) per colour, clustering textured materials."""
    unique = np.unique(np.round(colors, 3), axis=0)
    if len(unique) == 1:
        return [(np.ones(len(new_f), dtype=bool), colors[0])]
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) + 1e-12
    labels, centres = _kmeans_colors(colors, area, TEXTURE_CLUSTERS)
    alpha = float(np.average(colors[:, 3], weights=area))
    _, nearest = cKDTree(tri.mean(axis=1)).query(new_v[new_f].mean(axis=1))
    new_labels = labels[nearest]
    return [(new_labels == j, np.append(centres[j], alpha)) for j in range(len(centres)) if (new_labels == j).any()]


# --- the cache ----------------------------------------------------------------------------------------


def sh3d_cache_dir() -> Path:
    return cache_root() / "sh3d"


def _read_index(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        log.warning("sh3d asset cache index %s is unreadable: rebuilding the cache", path)
        return {}


def _convert_job(args: tuple[ManifestEntry, Path, Path, str]) -> tuple[str, dict]:
    """Convert one model into the cache folder; returns its index record (with "error" on failure)."""
    entry, zip_path, directory, key = args
    base = f"{entry.model_id.removeprefix('sh3d/')}-{key}"
    try:
        model = convert_entry(entry, zip_path)
    except AssetError as e:
        return entry.model_id, {"key": key, "error": str(e)}
    except Exception as e:  # a broken file must skip its model, never stop the library
        return entry.model_id, {"key": key, "error": f"{entry.model} cannot be converted: {e!r}"}
    buf = io.BytesIO()
    np.savez(buf, vertices=model.vertices, faces=model.faces)
    atomic_write_bytes(directory / f"{base}.npz", buf.getvalue())
    atomic_write_bytes(directory / f"{base}.glb", model.glb)
    return entry.model_id, {
        "key": key, "glb": f"{base}.glb", "mesh": f"{base}.npz", "faces": int(len(model.faces)),
        "faces_source": int(model.faces_source), "seconds": round(model.seconds, 3),
    }


def ensure_converted(
    entries: list[ManifestEntry], manifest_hash: str, furniture: Path, directory: Path, *, workers: int = 1
) -> dict[str, dict]:
    """Convert what the cache lacks; returns the index records of the models that converted."""
    with directory_lock(directory):  # parallel processes convert each model once
        index_path = directory / "index.json"
        index = _read_index(index_path)
        if index and index.get("cache_version") != CACHE_VERSION:
            log.warning(
                "sh3d asset cache %s was written by cache version %s (this code writes %s): rebuilding it",
                directory, index.get("cache_version"), CACHE_VERSION,
            )
            index = {}
        old_sources = index.get("sources", {})
        sources: dict[str, dict] = {}
        for zip_name in sorted({e.zip for e in entries}):
            path = furniture / zip_name
            if not path.is_file():
                continue
            st = path.stat()
            old = old_sources.get(zip_name, {})
            same = old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns
            sha = old["sha256"] if same and "sha256" in old else file_sha256(path, 16)
            sources[zip_name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha}

        records: dict[str, dict] = dict(index.get("models", {}))
        jobs = []
        for e in entries:
            if e.zip not in sources:
                records[e.model_id] = {"key": None, "error": f"{furniture / e.zip} not found"}
                continue
            key = stable_hash(CACHE_VERSION, e.to_json(), sources[e.zip]["sha256"])
            rec = records.get(e.model_id, {})
            if rec.get("key") == key and ("error" in rec or _files_present(directory, rec)):
                continue
            jobs.append((e, furniture / e.zip, directory, key))
        if jobs:
            log.info("converting %d Sweet Home 3D models into %s (once per machine)", len(jobs), directory)
            if workers > 1 and len(jobs) > 1:
                with ProcessPoolExecutor(max_workers=workers) as pool:
                    done = list(pool.map(_convert_job, jobs))
            else:
                done = [_convert_job(job) for job in jobs]
            records.update(done)
        wanted = {e.model_id for e in entries}
        records = {m: r for m, r in sorted(records.items()) if m in wanted}
        new_index = {
            "cache_version": CACHE_VERSION, "manifest_hash": manifest_hash, "target_faces": TARGET_FACES,
            "sources": sources, "models": records,
        }
        if new_index != index:
            atomic_write_bytes(index_path, (json.dumps(new_index, indent=1) + "\n").encode())
        _remove_stale(directory, records)
    for model_id, rec in records.items():
        if "error" in rec:
            log.warning("sh3d model %s skipped: %s", model_id, rec["error"])
    return {m: r for m, r in records.items() if "error" not in r}


def _files_present(directory: Path, rec: dict) -> bool:
    return all(name in rec and (directory / rec[name]).is_file() for name in ("glb", "mesh"))


def _remove_stale(directory: Path, records: dict[str, dict]) -> None:
    keep = {rec[k] for rec in records.values() for k in ("glb", "mesh") if k in rec}
    for path in directory.iterdir():
        if path.suffix in (".glb", ".npz") and path.name not in keep:
            path.unlink(missing_ok=True)


# --- the library --------------------------------------------------------------------------------------


class Sh3dLibrary:
    """Sweet Home 3D models converted into the cache; implements `cnav_sapien.assets.AssetLibrary`.

    Examples:
        >>> lib = load_sh3d_library()  # doctest: +SKIP
        >>> [m.model_id for m in lib.models("bed", "eval")]  # doctest: +SKIP
        ['sh3d/blendswap-cc0-bed2', 'sh3d/scopia-iron-bed', ...]
    """

    name = "sh3d"

    def __init__(self, entries: list[ManifestEntry], records: dict[str, dict], directory: Path):
        self.directory = directory
        self._entries = {e.model_id: e for e in entries if e.model_id in records}
        self._records = records
        self._meshes: dict[str, trimesh.Trimesh] = {}

    def model_ids(self) -> list[str]:
        return sorted(self._entries)

    def categories(self) -> list[str]:
        return sorted({e.category for e in self._entries.values()})

    def models(self, category: str, instance_split: str) -> list[ModelInfo]:
        if instance_split not in INSTANCE_SPLITS:
            expected = ", ".join(INSTANCE_SPLITS)
            raise AssetError(f"unknown instance split {instance_split!r} (expected one of: {expected})")
        return [
            self.info(m) for m, e in sorted(self._entries.items())
            if e.category == category and e.instance_split in (instance_split, "both")
        ]

    def entry(self, model_id: str) -> ManifestEntry:
        try:
            return self._entries[model_id]
        except KeyError:
            raise AssetError(f"unknown sh3d model {model_id!r} ({len(self._entries)} models loaded; see "
                             "Sh3dLibrary.model_ids())") from None

    def info(self, model_id: str) -> ModelInfo:
        e = self.entry(model_id)
        w, d, h = e.size_cm
        return ModelInfo(
            model_id=model_id, category=e.category, size=(w / 100.0, d / 100.0, h / 100.0), source="sh3d",
            instance_split=e.instance_split, license=e.license, creator=e.creator,
            faces=int(self._records[model_id]["faces"]), against_wall=e.against_wall,
            elevation=e.elevation_cm / 100.0,
        )

    def elevation(self, model_id: str) -> float:
        """Height (m) at which Sweet Home 3D places the model's bottom (wall-mounted pieces; usually 0)."""
        return self.entry(model_id).elevation_cm / 100.0

    def visual_path(self, model_id: str) -> Path:
        self.entry(model_id)
        return self.directory / self._records[model_id]["glb"]

    def mesh(self, model_id: str) -> trimesh.Trimesh:
        return self._mesh(model_id).copy()

    def collision_hull(self, model_id: str) -> trimesh.Trimesh:
        """The convex hull of the model: a cheap collision shape (it fills the space under tables)."""
        return self._mesh(model_id).convex_hull

    def _mesh(self, model_id: str) -> trimesh.Trimesh:
        if model_id not in self._meshes:
            self.entry(model_id)
            with np.load(self.directory / self._records[model_id]["mesh"]) as data:
                self._meshes[model_id] = trimesh.Trimesh(
                    data["vertices"].astype(np.float64), data["faces"], process=False
                )
        return self._meshes[model_id]

    def stats(self) -> dict:
        """Conversion numbers: models, faces before / after decimation, seconds."""
        recs = [self._records[m] for m in self._entries]
        return {
            "models": len(recs),
            "faces_source": int(sum(r["faces_source"] for r in recs)),
            "faces": int(sum(r["faces"] for r in recs)),
            "faces_max": int(max((r["faces"] for r in recs), default=0)),
            "seconds": round(sum(r["seconds"] for r in recs), 2),
        }


def load_sh3d_library(
    *, furniture: Path | None = None, manifest: Path | None = None, directory: Path | None = None,
    workers: int = 1,
) -> Sh3dLibrary | None:
    """The Sweet Home 3D library, converting the manifest's models into the cache the first time.

    Returns None (after one warning line) where the package is not installed or the manifest is unusable;
    a model whose file is missing or broken is skipped with one warning line.
    """
    furniture = furniture or furniture_dir()
    if not furniture.is_dir() or not any(furniture.glob("*.sh3f")):
        log.warning("Sweet Home 3D furniture not found in %s (%s); using procedural models only",
                    furniture, INSTALL_HINT)
        return None
    try:
        entries, manifest_hash = read_manifest(manifest)
    except AssetError as e:
        log.warning("%s; using procedural models only", e)
        return None
    valid = []
    for e in entries:
        if not is_known_category(e.category):
            log.warning("sh3d model %s skipped: unknown category %r", e.model_id, e.category)
        elif e.instance_split not in (*INSTANCE_SPLITS, "both"):
            log.warning("sh3d model %s skipped: unknown instance split %r", e.model_id, e.instance_split)
        else:
            valid.append(e)
    directory = directory or sh3d_cache_dir()
    records = ensure_converted(valid, manifest_hash, furniture, directory, workers=workers)
    return Sh3dLibrary(valid, records, directory)
