<!--
  CompetitiveCartpoles-v0: two cartpoles on one track, their carts joined by a spring.

  Both carts slide along the world x axis (their slide joints measure world x, so the
  model's reference pose has both carts at the origin; the env places them at ±offset
  on reset). The spring is a fixed tendon of length x_1 − x_0, whose stiffness and rest
  length the env sets from its arguments, so it pushes the carts apart or pulls them
  together with equal and opposite forces. Nothing collides: the carts pass through each
  other, as two cartpoles on parallel rails would.

  Actuator gears are the players' maximum forces; the env overwrites them.
-->
<mujoco model="competitive_cartpoles">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.02" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.7 1"/>
    <joint damping="0"/>
  </default>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>
  <worldbody>
    <light name="sun" pos="0 -4 4" dir="0 0.7 -0.7" directional="true"/>
    <geom name="track" type="capsule" fromto="-3 0 0 3 0 0" size="0.02" rgba="0.3 0.3 0.3 1"/>
    <body name="cart_0" pos="0 0 0">
      <joint name="cart_0_slide" type="slide" axis="1 0 0"/>
      <geom name="cart_0_geom" type="box" size="0.2 0.1 0.05" mass="1.0" rgba="0.2 0.4 0.8 1"/>
      <body name="pole_0" pos="0 0 0">
        <joint name="pole_0_hinge" type="hinge" axis="0 1 0"/>
        <geom name="pole_0_geom" type="capsule" fromto="0 0 0 0 0 1.0" size="0.025" mass="0.1"
              rgba="0.2 0.4 0.8 1"/>
      </body>
    </body>
    <body name="cart_1" pos="0 0 0">
      <joint name="cart_1_slide" type="slide" axis="1 0 0"/>
      <geom name="cart_1_geom" type="box" size="0.2 0.1 0.05" mass="1.0" rgba="0.8 0.3 0.2 1"/>
      <body name="pole_1" pos="0 0 0">
        <joint name="pole_1_hinge" type="hinge" axis="0 1 0"/>
        <geom name="pole_1_geom" type="capsule" fromto="0 0 0 0 0 1.0" size="0.025" mass="0.1"
              rgba="0.8 0.3 0.2 1"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="spring" stiffness="10" springlength="2.0">
      <joint joint="cart_1_slide" coef="1"/>
      <joint joint="cart_0_slide" coef="-1"/>
    </fixed>
  </tendon>
  <actuator>
    <motor name="player_0_motor" joint="cart_0_slide" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="player_1_motor" joint="cart_1_slide" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
