<?xml version="1.0"?>
<!-- A camera on a virtual holonomic base: x, y, yaw joints (as ManiSkill's Fetch base) and a camera tilt.
     The body has no visual, so the camera never sees itself; collisions are checked on the occupancy grid. -->
<robot name="cnav_camera_robot">
  <link name="root"/>
  <link name="x_link"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="y_link"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="base_link"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="camera_link"><inertial><mass value="0.1"/><inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="root_x_joint" type="prismatic">
    <parent link="root"/><child link="x_link"/><axis xyz="1 0 0"/>
    <limit lower="-100" upper="100" effort="1000" velocity="10"/>
  </joint>
  <joint name="root_y_joint" type="prismatic">
    <parent link="x_link"/><child link="y_link"/><axis xyz="0 1 0"/>
    <limit lower="-100" upper="100" effort="1000" velocity="10"/>
  </joint>
  <joint name="root_yaw_joint" type="continuous">
    <parent link="y_link"/><child link="base_link"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="camera_tilt_joint" type="revolute">
    <origin xyz="0 0 0.88"/>
    <parent link="base_link"/><child link="camera_link"/><axis xyz="0 -1 0"/>
    <limit lower="-0.5236" upper="0.5236" effort="100" velocity="10"/>
  </joint>
</robot>
