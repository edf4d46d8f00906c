"""Turns a `SceneSpec` into SAPIEN actors: one static actor for the shell, one per object.

Why so few triangles for the shell: lavapipe renders on the CPU and is triangle-bound, so floors, walls and
the ceiling are boxes (12 triangles each) whose UVs tile a generated texture at its real size
(`cnav_sapien.textures`), and furniture comes from decimated GLBs.
"""

from __future__ import annotations

import colorsys
from functools import lru_cache

import numpy as np
import sapien
from transforms3d.euler import euler2quat

from ..libraries import get_library
from ..scenes.spec import SceneSpec
from ..textures import num_variants, tiled_box_shape


def _tiled_box(builder, centre: list[float], half: list[float], kind: str, variant: int) -> None:
    shape = tiled_box_shape(tuple(half), kind, variant % num_variants(kind))
    shape.local_pose = sapien.Pose(centre)
    # ManiSkill's builder attaches procedural render shapes this way (see its add_plane_repeated_visual)
    builder._procedural_shapes.append(shape)


@lru_cache(maxsize=256)
def _visual_parts(path: str) -> tuple[tuple[np.ndarray, ...], ...]:
    """The model's parts as SAPIEN itself loads the file (unscaled): (vertices, triangles, normals, uvs, base
    colour RGBA, metallic, roughness) each; read once per process."""
    loaded = sapien.render.RenderShapeTriangleMesh(path)
    return tuple((p.vertices.copy(), p.triangles.copy(), p.get_vertex_normal().copy(), p.get_vertex_uv().copy(),
                  tuple(float(c) for c in p.material.base_color), float(p.material.metallic),
                  float(p.material.roughness)) for p in loaded.parts)


def random_part_colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A colour drawn uniformly in hue, with the saturation and brightness range of real furniture."""
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.8), rng.uniform(0.12, 0.95))
    return (r, g, b, 1.0)


def recoloured_shapes(path: str, scale: tuple[float, float, float], rng: np.random.Generator | None
                      ) -> list[sapien.render.RenderShapeTriangleMesh]:
    """The model's render shapes built from its geometry with *fresh* materials: each part a random colour
    (`rng`), or its own colour when `rng` is None (the same picture as loading the file).

    Why fresh shapes and not edited materials: SAPIEN's resource manager can hand the same loaded mesh and
    materials to every shape made from one file, so editing them could recolour other objects and later
    houses that use the model (the tests check that a plain house after a recoloured one is unchanged)."""
    shapes = []
    for vertices, triangles, normals, uvs, colour, metallic, roughness in _visual_parts(path):
        if rng is not None:
            colour = random_part_colour(rng)
        material = sapien.render.RenderMaterial(base_color=list(colour), metallic=metallic, roughness=roughness)
        shape = sapien.render.RenderShapeTriangleMesh(vertices, triangles, normals, uvs, material)
        shape.set_scale(np.asarray(scale, np.float32))
        shapes.append(shape)
    return shapes


def build_house_actors(scene, spec: SceneSpec, recolor: float = 0.0) -> dict:
    """Adds the house to a ManiSkill scene; returns {"shell": actor, "objects": [actors]}.

    `recolor`: the probability that an object's parts get random colours (seeded by the house seed and object
    id, so a house looks the same at every visit). Pretraining houses use it so that the default backbones
    learn furniture by shape, not by the few colours the train models have (domain randomisation)."""
    builder = scene.create_actor_builder()
    for room in spec.rooms:
        w, d = room.x1 - room.x0, room.y1 - room.y0
        _tiled_box(builder, [(room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2, -0.025], [w / 2, d / 2, 0.025],
                   room.floor_texture, spec.seed + room.room_id)
    ceiling = sapien.render.RenderMaterial(base_color=[0.93, 0.93, 0.92, 1.0], roughness=1.0)
    builder.add_box_visual(sapien.Pose([spec.width / 2, spec.depth / 2, spec.wall_height + 0.025]),
                           [spec.width / 2 + 0.2, spec.depth / 2 + 0.2, 0.025], material=ceiling)
    for wall in spec.walls:
        t = wall.thickness / 2
        half = [max(abs(wall.x1 - wall.x0) / 2, t), max(abs(wall.y1 - wall.y0) / 2, t), wall.height / 2]
        centre = [(wall.x0 + wall.x1) / 2, (wall.y0 + wall.y1) / 2, wall.height / 2]
        _tiled_box(builder, centre, half, "plaster", spec.seed)
    builder.initial_pose = sapien.Pose()
    shell = builder.build_static(name="house_shell")
    library = get_library(spec.library)
    objects = []
    for obj in spec.objects:
        b = scene.create_actor_builder()
        rng = np.random.default_rng([int(spec.seed), int(obj.object_id)]) if recolor > 0 else None
        if rng is not None and rng.random() < recolor:
            b._procedural_shapes.extend(recoloured_shapes(str(library.visual_path(obj.model_id)),
                                                          tuple(obj.scale), rng))
        else:
            b.add_visual_from_file(str(library.visual_path(obj.model_id)), scale=list(obj.scale))
        b.initial_pose = sapien.Pose([obj.x, obj.y, obj.z], euler2quat(0, 0, obj.yaw))
        objects.append(b.build_static(name=f"object_{obj.object_id}_{obj.category.replace(':', '_')}"))
    return {"shell": shell, "objects": objects}
