"""The Sweet Home 3D furniture library: real CC0 / CC-BY models from Debian's `sweethome3d-furniture`.

Two halves, in four modules (`catalog`: the package's zips, licences and catalogs; `selection`: the curated
choice and the manifest; `conversion`: one model into a GLB; `library`: the cache and the runtime library):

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

from .catalog import INSTALL_HINT, PERMISSIVE_LICENSES, SH3D_ZIPS, furniture_dir, parse_properties, read_catalog
from .conversion import TARGET_FACES, convert_entry
from .library import CACHE_VERSION, Sh3dLibrary, build_and_report, load_sh3d_library
from .selection import (
    MANIFEST_FORMAT,
    SELECTION,
    ManifestEntry,
    build_manifest,
    credits_markdown,
    credits_path,
    manifest_path,
    read_manifest,
    split_instances,
)

__all__ = ["CACHE_VERSION", "INSTALL_HINT", "MANIFEST_FORMAT", "PERMISSIVE_LICENSES", "SELECTION", "SH3D_ZIPS",
           "TARGET_FACES", "ManifestEntry", "Sh3dLibrary", "build_and_report", "build_manifest", "convert_entry",
           "credits_markdown", "credits_path", "furniture_dir", "load_sh3d_library", "manifest_path",
           "parse_properties", "read_catalog", "read_manifest", "split_instances"]
