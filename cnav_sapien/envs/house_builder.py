"""Turns a `SceneSpec` into SAPIEN actors: one static actor for the shell, one per object.

Why so few triangles for the shell: lavapipe renders on the CPU and is triangle-bound, so floors, walls and
the ceiling are boxes (12 triangles each) whose UVs tile a generated texture at its real size
(`cnav_sapien.textures`), and furniture comes from decimated GLBs.
"""

from __future__ import annotations

import sapien
from transforms3d.euler import euler2quat

from ..assets import get_library
from ..scenes.spec import SceneSpec
from ..textures import num_variants, tiled_box_shape


def _tiled_box(builder, centre: list[float], half: list[float], kind: str, variant: int) -> None:
    shape = tiled_box_shape(tuple(half), kind, variant % num_variants(kind))
    shape.local_pose = sapien.Pose(centre)
    # ManiSkill's builder attaches procedural render shapes this way (see its add_plane_repeated_visual)
    builder._procedural_shapes.append(shape)


def build_house_actors(scene, spec: SceneSpec) -> dict:
    """Adds the house to a ManiSkill scene; returns {"shell": actor, "objects": [actors]}."""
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
        b.add_visual_from_file(str(library.visual_path(obj.model_id)), scale=list(obj.scale))
        b.initial_pose = sapien.Pose([obj.x, obj.y, obj.z], euler2quat(0, 0, obj.yaw))
        objects.append(b.build_static(name=f"object_{obj.object_id}_{obj.category.replace(':', '_')}"))
    return {"shell": shell, "objects": objects}
