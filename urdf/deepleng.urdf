<?xml version="1.0"?>
<!--
  DeepLeng-like AUV: one hull, one vectored thruster on a yaw/pitch gimbal.

  Frames: hull frame = body frame B, x forward (nose), y left, z up (FLU), origin at the
  hull's centre of origin (CO, geometric centre).  Units SI, angles in radians.
  Tags (see DESIGN.md section 3): P published, M DFKI-affiliated simulation model files
  (uuv_simulator DeepLeng xacro), D derived here, E estimate.

  Mass budget (total 116 kg, M): hull 114.5 kg + gimbal ring 0.2 kg + thruster 1.3 kg (E).
  Trim (D): the gimbal and thruster masses sit on the pivot (x = -1.325 m, on the hull axis),
  so the vehicle's centre of gravity does not move with the thruster angles.  The hull's own
  CG is placed so that the whole vehicle's CG lies 10 mm straight below the centre of
  buoyancy (CB = CO):
      x_hull = 1.5 kg * 1.325 m / 114.5 kg      =  0.0173580786 m
      z_hull = -0.010 m * 116 kg / 114.5 kg      = -0.0101310044 m
  Neutral buoyancy (paper, D): volume = m_total / rho = 116 / 1028 = 0.11284046692607 m^3.
-->
<robot name="deepleng">

  <material name="deepleng_yellow"><color rgba="1.0 0.78 0.0 1.0"/></material>
  <material name="thruster_grey"><color rgba="0.25 0.25 0.28 1.0"/></material>

  <link name="hull">
    <inertial>
      <!-- hull CG: see the trim computation above (D) -->
      <origin xyz="0.0173580786 0 -0.0101310044" rpy="0 0 0"/>
      <mass value="114.5"/>
      <!-- at the CG, body axes: Ixx 1.14, Iyy = Izz 87 kg m^2 (M, idealized slender body) -->
      <inertia ixx="1.14" ixy="0" ixz="0" iyy="87.0" iyz="0" izz="87.0"/>
    </inertial>
    <!-- hull: L = 3.0 m, D = 0.28 m (M): a 2.72 m cylinder capped by two hemispheres -->
    <visual name="hull_body">
      <origin xyz="0 0 0" rpy="0 1.5707963268 0"/>
      <geometry><cylinder radius="0.14" length="2.72"/></geometry>
      <material name="deepleng_yellow"/>
    </visual>
    <visual name="hull_nose">
      <origin xyz="1.36 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.14"/></geometry>
      <material name="deepleng_yellow"/>
    </visual>
    <visual name="hull_tail">
      <origin xyz="-1.36 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.14"/></geometry>
      <material name="deepleng_yellow"/>
    </visual>
  </link>

  <!-- Gimbal ring between the two thruster joints (E: 0.2 kg, small inertia, on the pivot) -->
  <link name="thruster_yaw_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>

  <!-- Thruster: thrust acts along this link's +x axis, through its origin (the pivot).
       E: 1.3 kg, inertia of a short duct about the pivot. -->
  <link name="thruster">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.3"/>
      <inertia ixx="0.008" ixy="0" ixz="0" iyy="0.012" iyz="0" izz="0.012"/>
    </inertial>
    <visual name="thruster_duct">
      <origin xyz="-0.12 0 0" rpy="0 1.5707963268 0"/>
      <geometry><cylinder radius="0.11" length="0.16"/></geometry>
      <material name="thruster_grey"/>
    </visual>
    <visual name="thruster_hub">
      <origin xyz="-0.04 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.05"/></geometry>
      <material name="thruster_grey"/>
    </visual>
  </link>

  <!-- Pivot at x = -1.325 m on the hull axis (M).  Angles +-30 deg (E), rate 1.43 rad/s (M),
       joint torque 10 N m (E).  +psi (about hull z, up) turns the thrust to the left, so the
       stern is pushed left and the nose turns right (negative yaw rate). -->
  <joint name="thruster_yaw" type="revolute">
    <parent link="hull"/>
    <child link="thruster_yaw_link"/>
    <origin xyz="-1.325 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.5235987756" upper="0.5235987756" velocity="1.43" effort="10.0"/>
  </joint>

  <!-- +phi (about the yawed y axis, left) tilts the thrust downward, so the stern is pushed
       down and the nose pitches up (negative pitch rate in FLU). -->
  <joint name="thruster_pitch" type="revolute">
    <parent link="thruster_yaw_link"/>
    <child link="thruster"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5235987756" upper="0.5235987756" velocity="1.43" effort="10.0"/>
  </joint>

  <!-- Extension elements: Pinocchio and other URDF parsers ignore them.
       Values positive, in the named link's body axes (FLU), order surge, sway, heave, roll,
       pitch, yaw (kg, kg m^2, N s/m, N s^2/m^2 ...).  A full 6x6 row-major matrix="..." may
       replace diag="..." in added_mass and linear_damping. -->
  <hydrodynamics link="hull" fluid_density="1028.0" volume="0.11284046692607">
    <!-- CB at the CO (D): the geometric centre of a symmetric hull -->
    <center_of_buoyancy xyz="0 0 0"/>
    <!-- prolate spheroid L/D = 10.7 with Lamb's k-factors (D) -->
    <added_mass diag="2.35 122 122 0.34 51.4 51.4"/>
    <!-- M -->
    <linear_damping diag="30 80 80 5 200 200"/>
    <!-- Cd 0.42 axial, 1.2 cross-flow, strip theory (D) -->
    <quadratic_damping diag="13.3 518 518 15 437 437"/>
  </hydrodynamics>

  <!-- Thrust along the thruster link's +x axis, bounds in N (paper: +-70 N). -->
  <thruster link="thruster" min_thrust="-70.0" max_thrust="70.0"/>

</robot>
