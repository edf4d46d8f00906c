"""Turns a `SceneSpec` into SAPIEN actors: one static actor for the shell, one per object.

Why so few triangles for the shell: lavapipe renders on the CPU and is triangle-bound, so floors, walls and
the ceiling are boxes (12 triangles each), and furniture comes from decimated GLBs.
"""

from __future__ import annotations

import sapien
from transforms3d.euler import euler2quat

from ..assets import get_library
from ..scenes.spec import SceneSpec

FLOOR_COLOURS = {"wood": (0.55, 0.40, 0.26), "tile": (0.78, 0.78, 0.76), "carpet": (0.45, 0.42, 0.50)}
WALL_COLOURS = {"plaster": (0.86, 0.84, 0.80), "tile": (0.80, 0.86, 0.88)}


def _material(kind: str, variant: int, colours: dict) -> sapien.render.RenderMaterial:
    try:
        from ..textures import texture_material

        return texture_material(kind, variant)
    except Exception:  # textures are optional: fall back to a flat colour of the same kind
        rgb = colours.get(kind, (0.7, 0.7, 0.7))
        return sapien.render.RenderMaterial(base_color=[*rgb, 1.0], roughness=0.9)


def build_house_actors(scene, spec: SceneSpec) -> dict:
    """Adds the house to a ManiSkill scene; returns {"shell": actor, "objects": [actors]}."""
    builder = scene.create_actor_builder()
    for room in spec.rooms:
        w, d = room.x1 - room.x0, room.y1 - room.y0
        builder.add_box_visual(
            sapien.Pose([(room.x0 + room.x1) / 2, (room.y0 + room.y1) / 2, -0.025]), [w / 2, d / 2, 0.025],
            material=_material(room.floor_texture, room.room_id % 3, FLOOR_COLOURS),
        )
    ceiling = sapien.render.RenderMaterial(base_color=[0.93, 0.93, 0.92, 1.0], roughness=1.0)
    builder.add_box_visual(sapien.Pose([spec.width / 2, spec.depth / 2, spec.wall_height + 0.025]),
                           [spec.width / 2 + 0.2, spec.depth / 2 + 0.2, 0.025], material=ceiling)
    wall_material = _material("plaster", spec.seed % 3, WALL_COLOURS)
    for wall in spec.walls:
        t = wall.thickness / 2
        hx, hy = abs(wall.x1 - wall.x0) / 2, abs(wall.y1 - wall.y0) / 2
        half = [max(hx, t), max(hy, t), wall.height / 2]
        centre = [(wall.x0 + wall.x1) / 2, (wall.y0 + wall.y1) / 2, wall.height / 2]
        builder.add_box_visual(sapien.Pose(centre), half, material=wall_material)
    builder.initial_pose = sapien.Pose()
    shell = builder.build_static(name="house_shell")
    library = get_library(spec.library)
    objects = []
    for obj in spec.objects:
        b = scene.create_actor_builder()
        b.add_visual_from_file(str(library.visual_path(obj.model_id)), scale=list(obj.scale))
        b.initial_pose = sapien.Pose([obj.x, obj.y, obj.z], euler2quat(0, 0, obj.yaw))
        objects.append(b.build_static(name=f"object_{obj.object_id}_{obj.category.replace(':', '_')}"))
    return {"shell": shell, "objects": objects}
