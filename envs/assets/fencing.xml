<!--
  Fencing-v0: two 7-DoF arms with bats facing each other across a spherical target area.

  PR2-like kinematics for both arms (shoulder pan, shoulder lift, upper-arm roll, elbow
  flex, forearm roll, wrist flex, wrist roll), built from primitives, with the same
  capabilities: equal link lengths, joint ranges, servos and damping. The protector's
  base is at x = -0.55, the attacker's at x = +0.55 (turned to face it), both 1 m above
  the floor; the target (a site, not a body) is the sphere of radius 0.25 m midway between
  them, at the world's origin, so that site positions are relative to the target.
  The four bat ends are consecutive sites (protector base, tip, attacker base, tip), the
  protector's bat centre coming before them and the attacker's after.
  Gravity is off, as on a gravity-compensated arm. Only the two bats collide (with each
  other); the arm links pass through everything.
-->
<mujoco model="fencing">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 0" integrator="implicitfast"/>
  <default>
    <joint damping="3" armature="0.02" limited="true"/>
    <geom contype="0" conaffinity="0" density="400"/>
  </default>
  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/>
  </visual>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -1" size="2 2 0.1" rgba="0.85 0.85 0.85 1"/>
    <site name="target" pos="0 0 0" size="0.25" rgba="1 0.5 0 0.25"/>
    <body name="protector_base" pos="-0.55 0 0" quat="1 0 0 0">
      <geom name="protector_pedestal" type="cylinder" size="0.06 0.5" pos="0 0 -0.5" rgba="0.4 0.4 0.4 1"/>
      <body name="protector_shoulder">
        <joint name="protector_shoulder_pan" axis="0 0 1" range="-1.6 1.6"/>
        <geom name="protector_shoulder_geom" type="sphere" size="0.07" rgba="0.2 0.4 0.8 1"/>
        <body name="protector_upper_arm">
          <joint name="protector_shoulder_lift" axis="0 1 0" range="-1.4 1.4"/>
          <joint name="protector_upper_arm_roll" axis="1 0 0" range="-2.6 2.6"/>
          <geom name="protector_upper_arm_geom" type="capsule" fromto="0 0 0 0.4 0 0" size="0.045" rgba="0.2 0.4 0.8 1"/>
          <body name="protector_forearm" pos="0.4 0 0">
            <joint name="protector_elbow_flex" axis="0 1 0" range="-2.3 2.3"/>
            <joint name="protector_forearm_roll" axis="1 0 0" range="-3.1 3.1"/>
            <geom name="protector_forearm_geom" type="capsule" fromto="0 0 0 0.32 0 0" size="0.04" rgba="0.2 0.4 0.8 1"/>
            <body name="protector_hand" pos="0.32 0 0">
              <joint name="protector_wrist_flex" axis="0 1 0" range="-2.0 2.0"/>
              <joint name="protector_wrist_roll" axis="1 0 0" range="-3.1 3.1"/>
              <geom name="protector_hand_geom" type="sphere" size="0.035" rgba="0.2 0.4 0.8 1"/>
              <geom name="protector_bat" type="capsule" fromto="0.05 0 0 0.75 0 0" size="0.02" mass="0.3"
                    contype="1" conaffinity="1" rgba="0.9 0.9 0.2 1"/>
              <site name="protector_bat_center" pos="0.4 0 0" size="0.01"/>
              <site name="protector_bat_base" pos="0.05 0 0" size="0.01"/>
              <site name="protector_bat_tip" pos="0.75 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="attacker_base" pos="0.55 0 0" quat="0 0 0 1">
      <geom name="attacker_pedestal" type="cylinder" size="0.06 0.5" pos="0 0 -0.5" rgba="0.4 0.4 0.4 1"/>
      <body name="attacker_shoulder">
        <joint name="attacker_shoulder_pan" axis="0 0 1" range="-1.6 1.6"/>
        <geom name="attacker_shoulder_geom" type="sphere" size="0.07" rgba="0.8 0.3 0.2 1"/>
        <body name="attacker_upper_arm">
          <joint name="attacker_shoulder_lift" axis="0 1 0" range="-1.4 1.4"/>
          <joint name="attacker_upper_arm_roll" axis="1 0 0" range="-2.6 2.6"/>
          <geom name="attacker_upper_arm_geom" type="capsule" fromto="0 0 0 0.4 0 0" size="0.045" rgba="0.8 0.3 0.2 1"/>
          <body name="attacker_forearm" pos="0.4 0 0">
            <joint name="attacker_elbow_flex" axis="0 1 0" range="-2.3 2.3"/>
            <joint name="attacker_forearm_roll" axis="1 0 0" range="-3.1 3.1"/>
            <geom name="attacker_forearm_geom" type="capsule" fromto="0 0 0 0.32 0 0" size="0.04" rgba="0.8 0.3 0.2 1"/>
            <body name="attacker_hand" pos="0.32 0 0">
              <joint name="attacker_wrist_flex" axis="0 1 0" range="-2.0 2.0"/>
              <joint name="attacker_wrist_roll" axis="1 0 0" range="-3.1 3.1"/>
              <geom name="attacker_hand_geom" type="sphere" size="0.035" rgba="0.8 0.3 0.2 1"/>
              <geom name="attacker_bat" type="capsule" fromto="0.05 0 0 0.75 0 0" size="0.02" mass="0.3"
                    contype="1" conaffinity="1" rgba="0.9 0.9 0.2 1"/>
              <site name="attacker_bat_base" pos="0.05 0 0" size="0.01"/>
              <site name="attacker_bat_tip" pos="0.75 0 0" size="0.01"/>
              <site name="attacker_bat_center" pos="0.4 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <intvelocity name="protector_shoulder_pan_servo" joint="protector_shoulder_pan" kp="60" actrange="-1.6 1.6" ctrlrange="-1 1"/>
    <intvelocity name="protector_shoulder_lift_servo" joint="protector_shoulder_lift" kp="60" actrange="-1.4 1.4" ctrlrange="-1 1"/>
    <intvelocity name="protector_upper_arm_roll_servo" joint="protector_upper_arm_roll" kp="60" actrange="-2.6 2.6" ctrlrange="-1 1"/>
    <intvelocity name="protector_elbow_flex_servo" joint="protector_elbow_flex" kp="60" actrange="-2.3 2.3" ctrlrange="-1 1"/>
    <intvelocity name="protector_forearm_roll_servo" joint="protector_forearm_roll" kp="60" actrange="-3.1 3.1" ctrlrange="-1 1"/>
    <intvelocity name="protector_wrist_flex_servo" joint="protector_wrist_flex" kp="60" actrange="-2.0 2.0" ctrlrange="-1 1"/>
    <intvelocity name="protector_wrist_roll_servo" joint="protector_wrist_roll" kp="60" actrange="-3.1 3.1" ctrlrange="-1 1"/>
    <intvelocity name="attacker_shoulder_pan_servo" joint="attacker_shoulder_pan" kp="60" actrange="-1.6 1.6" ctrlrange="-1 1"/>
    <intvelocity name="attacker_shoulder_lift_servo" joint="attacker_shoulder_lift" kp="60" actrange="-1.4 1.4" ctrlrange="-1 1"/>
    <intvelocity name="attacker_upper_arm_roll_servo" joint="attacker_upper_arm_roll" kp="60" actrange="-2.6 2.6" ctrlrange="-1 1"/>
    <intvelocity name="attacker_elbow_flex_servo" joint="attacker_elbow_flex" kp="60" actrange="-2.3 2.3" ctrlrange="-1 1"/>
    <intvelocity name="attacker_forearm_roll_servo" joint="attacker_forearm_roll" kp="60" actrange="-3.1 3.1" ctrlrange="-1 1"/>
    <intvelocity name="attacker_wrist_flex_servo" joint="attacker_wrist_flex" kp="60" actrange="-2.0 2.0" ctrlrange="-1 1"/>
    <intvelocity name="attacker_wrist_roll_servo" joint="attacker_wrist_roll" kp="60" actrange="-3.1 3.1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
