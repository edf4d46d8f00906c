"""The package's furniture: where the `.sh3f` zips are, their licences, and the catalog of one zip
(`PluginFurnitureCatalog.properties`: ids, names, sizes, model paths) with each model's credit.
"""

from __future__ import annotations

import os
import posixpath
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

FURNITURE_DIR = Path("/usr/share/sweethome3d/furniture")
FURNITURE_DIR_ENV = "CNAV_SH3D_DIR"  # overrides FURNITURE_DIR (tests, other distributions)
INSTALL_HINT = "apt-get install sweethome3d-furniture"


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
