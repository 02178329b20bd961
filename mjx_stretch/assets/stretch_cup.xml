<!--
  Hello Robot Stretch RE1 and a cup on the floor, built from primitive geoms and one
  convex mesh so that MJX collides it with its native functions.  Numbers and
  simplifications: ../MODEL.md.

  Collision layers (contype / conaffinity bits):
    1  floor          <-> cup_wall, cup_foot (the cup's 16-sided prism, twice)
    2  robot pushers  <-> cup_wall (finger pads, palm, arm tube, base bumper)
  Nothing else collides: robot links never touch each other or the floor (joint
  limits keep them apart).  Pairs: plane-mesh (floor) and capsule-mesh (pushers).
-->
<mujoco model="stretch_re1_cup">
  <compiler angle="radian" autolimits="true"/>
  <!-- Elliptic cones with impratio 3 and hard pad contacts keep a held cup from creeping
       down through the fingers; stiff friction needs a longer line search to converge
       (MODEL.md, "Physics step"). -->
  <option timestep="0.01" integrator="implicitfast" cone="elliptic" impratio="3"
          iterations="8" ls_iterations="20">
    <flag eulerdamp="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480" azimuth="-50" elevation="-25"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <joint damping="0.5" armature="0.05"/>
    <geom contype="0" conaffinity="0" condim="3" friction="1.0 0.005 0.0001"
          solref="0.02 1" solimp="0.9 0.95 0.001"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
    <default class="pusher">
      <geom contype="2" conaffinity="0" group="3" rgba="0.9 0.6 0.1 0.3"/>
      <default class="pad">
        <!-- Flat pads: capsules along the pointing direction, two per finger.  Their
             parameters win over the cup's (priority) and their contact is nearly hard
             (solimp 0.99), which bounds creep under a held cup's weight. -->
        <geom type="capsule" size="0.008" condim="4" friction="1.5 0.02 0.0001" priority="1"
              solimp="0.99 0.99 0.001" rgba="0.2 0.2 0.2 1" group="1"/>
      </default>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.78" rgb2="0.74 0.74 0.70"
             width="512" height="512"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="body" rgba="0.12 0.12 0.13 1"/>
    <material name="trim" rgba="0.75 0.75 0.78 1"/>
    <material name="mast" rgba="0.85 0.85 0.87 1"/>
    <material name="cup" rgba="0.85 0.2 0.15 1"/>
    <material name="goal" rgba="0.1 0.35 0.95 1"/>
    <mesh name="cup_hull" vertex="0.03500 0.00000 -0.050  0.03234 0.01339 -0.050  0.02475 0.02475 -0.050  0.01339 0.03234 -0.050  0.00000 0.03500 -0.050  -0.01339 0.03234 -0.050  -0.02475 0.02475 -0.050  -0.03234 0.01339 -0.050  -0.03500 0.00000 -0.050  -0.03234 -0.01339 -0.050  -0.02475 -0.02475 -0.050  -0.01339 -0.03234 -0.050  -0.00000 -0.03500 -0.050  0.01339 -0.03234 -0.050  0.02475 -0.02475 -0.050  0.03234 -0.01339 -0.050  0.03500 0.00000 0.050  0.03234 0.01339 0.050  0.02475 0.02475 0.050  0.01339 0.03234 0.050  0.00000 0.03500 0.050  -0.01339 0.03234 0.050  -0.02475 0.02475 0.050  -0.03234 0.01339 0.050  -0.03500 0.00000 0.050  -0.03234 -0.01339 0.050  -0.02475 -0.02475 0.050  -0.01339 -0.03234 0.050  -0.00000 -0.03500 0.050  0.01339 -0.03234 0.050  0.02475 -0.02475 0.050  0.03234 -0.01339 0.050"/>
  </asset>

  <worldbody>
    <light pos="0 -0.5 2.5" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="4 4 0.05" material="floor" contype="1"
          conaffinity="0" friction="0.5 0.005 0.0001"/>
    <camera name="scene" pos="0.95 -1.45 0.95" mode="targetbody" target="cam_target"/>
    <body name="cam_target" pos="-0.1 -0.45 0.15"/>

    <!-- The goal marker: a mocap body so each episode can place it; visual only. -->
    <body name="goal" mocap="true" pos="0 -0.6 0">
      <geom name="goal_marker" class="visual" type="cylinder" size="0.06 0.0015"
            pos="0 0 0.0015" material="goal"/>
    </body>

    <!-- Differential-drive base.  The two wheels are not simulated as rolling
         contacts: the base sits on planar joints driven by position servos whose
         targets integrate the unicycle model of the two wheel commands, so the
         base cannot move sideways (see mjx_stretch/env.py). -->
    <body name="base" pos="0 0 0">
      <joint name="base_x" type="slide" axis="1 0 0" damping="5" armature="0"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="5" armature="0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="2" armature="0"/>
      <inertial pos="0 0 0.12" mass="20.0" diaginertia="0.40 0.40 0.45"/>
      <geom name="base_shell" class="visual" type="box" size="0.17 0.165 0.09"
            pos="0 0 0.115" material="body"/>
      <geom name="base_top" class="visual" type="box" size="0.16 0.155 0.004"
            pos="0 0 0.207" material="trim"/>
      <geom name="wheel_r" class="visual" type="cylinder" size="0.0508 0.02"
            pos="0.06 -0.15765 0.0508" euler="1.5708 0 0" material="trim"/>
      <geom name="wheel_l" class="visual" type="cylinder" size="0.0508 0.02"
            pos="0.06 0.15765 0.0508" euler="1.5708 0 0" material="trim"/>
      <geom name="caster" class="visual" type="sphere" size="0.025" pos="-0.13 0 0.025"
            material="trim"/>
      <geom name="base_bumper" class="pusher" type="capsule" size="0.165"
            fromto="0 0 0.06 0 0 0.16"/>
      <!-- Mast, fixed to the base. -->
      <geom name="mast" class="visual" type="box" size="0.04 0.03 0.65"
            pos="-0.05 0.10 0.86" material="mast"/>
      <geom name="head" class="visual" type="box" size="0.05 0.05 0.04"
            pos="-0.05 0.10 1.55" material="body"/>

      <!-- Lift carriage: 0 to 1.10 m along the mast. -->
      <body name="lift" pos="-0.05 0.05 0.125" gravcomp="1">
        <joint name="lift" type="slide" axis="0 0 1" range="0 1.10" armature="0.5"
               damping="10"/>
        <inertial pos="0 0 0" mass="1.0" diaginertia="0.004 0.004 0.004"/>
        <geom name="carriage" class="visual" type="box" size="0.055 0.045 0.05"
              material="body"/>
        <geom name="arm_inner" class="visual" type="box" size="0.018 0.12 0.018"
              pos="0 -0.12 0" material="body"/>

        <!-- Telescoping arm: extends 0 to 0.52 m to the robot's right (-y). -->
        <body name="arm" pos="0 -0.22 0" gravcomp="1">
          <joint name="arm" type="slide" axis="0 -1 0" range="0 0.52" armature="0.5"
                 damping="10"/>
          <inertial pos="0 0.12 0" mass="1.0" diaginertia="0.006 0.001 0.006"/>
          <geom name="arm_outer" class="visual" type="box" size="0.022 0.13 0.022"
                pos="0 0.11 0" material="trim"/>
          <geom name="arm_pusher" class="pusher" type="capsule" size="0.022"
                fromto="0 0.24 0 0 0 0"/>

          <!-- Wrist yaw and the gripper.  At yaw 0 the gripper points out along
               the arm (-y); its fingers close along +-x. -->
          <body name="wrist" pos="0 -0.01 0" gravcomp="1">
            <joint name="wrist_yaw" type="hinge" axis="0 0 1" range="-1.75 4.0"
                   armature="0.05" damping="0.2"/>
            <inertial pos="0 -0.08 -0.06" mass="0.3" diaginertia="0.0008 0.0008 0.0008"/>
            <geom name="wrist_drop" class="visual" type="box" size="0.015 0.015 0.045"
                  pos="0 0 -0.04" material="body"/>
            <geom name="gripper_body" class="visual" type="box" size="0.03 0.05 0.02"
                  pos="0 -0.06 -0.08" material="body"/>
            <geom name="palm" class="pusher" type="capsule" size="0.012"
                  fromto="-0.05 -0.11 -0.08 0.05 -0.11 -0.08"/>
            <site name="grasp" pos="0 -0.16 -0.08" size="0.006" rgba="0 1 0 0.6" group="2"/>
            <body name="finger_l" pos="0 -0.16 -0.08" gravcomp="1">
              <joint name="finger_l" type="slide" axis="1 0 0" range="0 0.045"
                     armature="0.5" damping="1"/>
              <inertial pos="0.01 0 0" mass="0.05" diaginertia="0.00002 0.00002 0.00002"/>
              <geom name="pad_l_top" class="pad" fromto="0.008 -0.015 0.02 0.008 0.015 0.02"/>
              <geom name="pad_l_low" class="pad" fromto="0.008 -0.015 -0.02 0.008 0.015 -0.02"/>
              <geom class="visual" type="box" size="0.008 0.045 0.006" pos="0.012 0.04 0.03"
                    material="body"/>
            </body>
            <body name="finger_r" pos="0 -0.16 -0.08" gravcomp="1">
              <joint name="finger_r" type="slide" axis="-1 0 0" range="0 0.045"
                     armature="0.5" damping="1"/>
              <inertial pos="-0.01 0 0" mass="0.05" diaginertia="0.00002 0.00002 0.00002"/>
              <geom name="pad_r_top" class="pad" fromto="-0.008 -0.015 0.02 -0.008 0.015 0.02"/>
              <geom name="pad_r_low" class="pad" fromto="-0.008 -0.015 -0.02 -0.008 0.015 -0.02"/>
              <geom class="visual" type="box" size="0.008 0.045 0.006" pos="-0.012 0.04 0.03"
                    material="body"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- The cup: 7 cm wide, 10 cm tall, 0.2 kg, drawn as a cylinder.  It collides as a
         16-sided prism (vertical walls from base to rim for the robot; it stands, slides
         and tips on the floor).  MJX gives a plane-mesh pair 4 contacts, a square inside
         the base; a twin prism turned 45 degrees adds the other 4, so the cup stands on an
         octagon (92% of the rim's radius) and tips when a real cup would. -->
    <body name="cup" pos="0 -0.55 0.05">
      <freejoint name="cup"/>
      <inertial pos="0 0 -0.005" mass="0.2" diaginertia="0.00022 0.00022 0.00012"/>
      <geom name="cup_wall" type="mesh" mesh="cup_hull" contype="0" conaffinity="3"
            friction="0.5 0.005 0.0001" group="3" rgba="1 1 1 0.2"/>
      <geom name="cup_foot" type="mesh" mesh="cup_hull" euler="0 0 0.785398163" contype="0"
            conaffinity="1" friction="0.5 0.005 0.0001" group="3" rgba="1 1 1 0.2"/>
      <geom name="cup_shell" class="visual" type="cylinder" size="0.035 0.05" material="cup"/>
      <geom name="cup_rim" class="visual" type="cylinder" size="0.037 0.004" pos="0 0 0.046"
            rgba="0.95 0.95 0.95 1"/>
    </body>
  </worldbody>

  <!-- The episode's memory (env.USERDATA: commanded speeds, reward context, the grasp
       lock's pose), carried in the physics state so that an auto-reset restores it. -->
  <size nuserdata="31"/>

  <!-- Position servos on every joint; the env moves their targets at bounded speeds
       and accelerations (the RE1's motion limits). -->
  <actuator>
    <position name="base_x" joint="base_x" kp="2000" kv="400" forcerange="-400 400"
              ctrlrange="-100 100"/>
    <position name="base_y" joint="base_y" kp="2000" kv="400" forcerange="-400 400"
              ctrlrange="-100 100"/>
    <position name="base_yaw" joint="base_yaw" kp="300" kv="60" forcerange="-250 250"
              ctrlrange="-1000 1000"/>
    <position name="lift" joint="lift" kp="2000" kv="150" forcerange="-200 200"
              ctrlrange="0 1.10"/>
    <position name="arm" joint="arm" kp="1000" kv="80" forcerange="-100 100"
              ctrlrange="0 0.52"/>
    <position name="wrist_yaw" joint="wrist_yaw" kp="10" kv="1.5" forcerange="-5 5"
              ctrlrange="-1.75 4.0"/>
    <position name="gripper" joint="finger_l" kp="600" kv="50" forcerange="-30 30"
              ctrlrange="-0.02 0.045"/>
  </actuator>

  <!-- One motor drives both fingers through a linkage, so they move as mirror images:
       a sideways load on a held cup cannot push both fingers aside. -->
  <equality>
    <joint name="fingers_mirror" joint1="finger_r" joint2="finger_l" polycoef="0 1 0 0 0"/>
    <!-- The grasp lock: while the closed gripper squeezes the cup, a weld holds the cup
         where the grip took it (its relative pose is set per env by env.py).  Friction
         alone lets a cup at the end of a turning arm slip out (MODEL.md). -->
    <weld name="grasp_lock" body1="wrist" body2="cup" active="false"
          solref="0.02 1" solimp="0.95 0.99 0.001"/>
  </equality>

  <!-- Grasp detection: the number of contacts between each pad and the cup (MJX matches
       contact sensors by geom only). -->
  <sensor>
    <contact name="touch_pad_l_top" geom1="pad_l_top" geom2="cup_wall" data="found" num="1"/>
    <contact name="touch_pad_l_low" geom1="pad_l_low" geom2="cup_wall" data="found" num="1"/>
    <contact name="touch_pad_r_top" geom1="pad_r_top" geom2="cup_wall" data="found" num="1"/>
    <contact name="touch_pad_r_low" geom1="pad_r_low" geom2="cup_wall" data="found" num="1"/>
  </sensor>
</mujoco>
