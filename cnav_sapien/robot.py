"""The camera robot: a registered ManiSkill agent with a virtual x / y / yaw base and a tilting head camera.

Why a robot at all: ManiSkill 3.0.1 breaks without one (`robot_uids="none"`), and mounting the camera on a
link makes poses, `get_state_dict` and RecordEpisode work as for any ManiSkill robot. Motion is exact and
teleport-style (Habitat with perfect actuation): the env sets the joint positions; no physics is stepped.
"""

from __future__ import annotations

import numpy as np
import sapien
from mani_skill.agents.base_agent import BaseAgent
from mani_skill.agents.controllers import PDJointPosControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.sensors.camera import CameraConfig

from .assets import repo_root
from .constants import NAV

ROBOT_UID = "cnav_camera_robot"
JOINTS = ("root_x_joint", "root_y_joint", "root_yaw_joint", "camera_tilt_joint")


@register_agent()
class CNavCameraRobot(BaseAgent):
    """Holonomic camera robot: qpos = (x, y, yaw, tilt); camera at NAV.camera_height_m, tilt up is positive."""

    uid = ROBOT_UID
    urdf_path = str(repo_root() / "assets" / "robot" / "cnav_camera_robot.urdf")
    fix_root_link = True
    disable_self_collisions = True
    # Set by the env before loading, so camera size/fov are env kwargs (JSON-serialisable).
    camera_width: int = NAV.image_size
    camera_height: int = NAV.image_size
    camera_fov_deg: float = NAV.hfov_deg
    shader_pack: str = "minimal"

    @property
    def _sensor_configs(self):
        return [
            CameraConfig(
                uid="head",
                pose=sapien.Pose(),
                width=self.camera_width,
                height=self.camera_height,
                fov=float(np.deg2rad(self.camera_fov_deg)),
                near=0.05,
                far=NAV.depth_max_m,
                entity_uid="camera_link",
                shader_pack=self.shader_pack,
            )
        ]

    @property
    def _controller_configs(self):
        return dict(
            pd_joint_pos=PDJointPosControllerConfig(
                list(JOINTS), lower=None, upper=None, stiffness=1e4, damping=1e2, normalize_action=False
            )
        )
