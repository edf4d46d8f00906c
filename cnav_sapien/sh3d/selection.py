"""The curated selection: which catalog models stand for which benchmark category or distractor, which stand
against a wall, the deterministic train / eval instance split, and the manifest and credits built from them
(`assets/sh3d_manifest.json`, `assets/CREDITS.md`; `scripts/build_sh3d_manifest.py`).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

from ..assets import (
    AssetError,
    repo_root,
    stable_hash,
)
from ..constants import CATEGORIES
from ..fileio import atomic_write_bytes
from .catalog import (
    INSTALL_HINT,
    PACKAGE_URL,
    PERMISSIVE_LICENSES,
    SH3D_ZIPS,
    CatalogEntry,
    furniture_dir,
    model_slug,
    read_catalog,
    read_model_credit,
)

MANIFEST_FORMAT = 1
EVAL_FRACTION = 0.3  # share of a category's models held out for evaluation houses


def manifest_path() -> Path:
    return repo_root() / "assets" / "sh3d_manifest.json"


def credits_path() -> Path:
    return repo_root() / "assets" / "CREDITS.md"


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
