<!--
  The re-grasp hand: a wrist hinge, a palm with a guide rail along its y axis, and a finger that
  clamps the object against the palm. The object fragment (assets/objects/NAME.xml) is inserted
  at the OBJECT marker by regrasp_mjx.assets.load_model; nothing else should read this file.

  Frames: the palm's top surface is the plane z = 0 of the hand body; the rail runs along y; the
  wrist axis is +x (in the palm plane, perpendicular to the rail). A positive wrist angle raises
  the +y end of the palm, so the object slides towards -y.
-->
<mujoco model="regrasp_hand">
  <!-- Hinge ranges below are radians: MuJoCo's default angle unit is degrees. -->
  <compiler angle="radian" autolimits="true" inertiafromgeom="true"/>
  <!-- Elliptic cones with impratio 10 keep sub-friction-angle creep to 0.04-0.36 mm over 3 s
       (tests/test_physics.py); Newton with 10 iterations and 10 line-search steps is enough
       for MJX (MuJoCo C needs more line-search steps: regrasp_mjx.sim raises them). -->
  <option timestep="0.002" cone="elliptic" impratio="10" solver="Newton" iterations="10"
          ls_iterations="10">
    <!-- The object is a child of the hand (it rides the rail); without this flag MuJoCo drops
         every parent-child contact and the palm would not carry the object's weight. -->
    <flag filterparent="disable"/>
  </option>
  <default>
    <geom solimp="0.95 0.99 0.001"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" density="0"/>
    </default>
  </default>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".1 .15 .2"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.05" pos="0 0 -0.4" material="grid"
          contype="0" conaffinity="0"/>
    <camera name="side" pos="0.75 0 0.05" xyaxes="0 1 0 0 0 1" fovy="40"/>
    <camera name="top" pos="0 0 0.45" xyaxes="1 0 0 0 1 0" fovy="60"/>
    <body name="hand" pos="0 0 0">
      <inertial pos="0 0 -0.02" mass="0.6" diaginertia="0.002 0.001 0.002"/>
      <!-- Wrist: the paper's W_p, limited to +-0.88 rad in simulation. -->
      <joint name="wrist" type="hinge" axis="1 0 0" range="-0.88 0.88" damping="0.05"
             armature="0.01"/>
      <!-- The palm's contact surface: two sphere pads on the rail's centre line, 90 mm apart, their
           tops flush with the palm plane. Contact forces and Coulomb friction are the same as on
           a flat palm (the object cannot pitch: it rides the rail), and a sphere-box contact is
           a fraction of MJX's box-box cost (env steps/s in BENCHMARKS.md). contype 1 touches
           the object (conaffinity 2) only. The palm box itself collides only with
           EnvConfig(palm="box") (regrasp_mjx.assets.load_model switches the pads off then). -->
      <geom name="palm" type="box" size="0.045 0.06 0.005" pos="0 0 -0.005" rgba=".75 .7 .6 1"
            contype="0" conaffinity="0" friction="0 0.005 0.0001"/>
      <geom name="palm_pad_a" type="sphere" size="0.004" pos="0 0.045 -0.004" rgba=".75 .7 .6 1"
            contype="1" conaffinity="2" friction="0 0.005 0.0001"/>
      <geom name="palm_pad_b" type="sphere" size="0.004" pos="0 -0.045 -0.004" rgba=".75 .7 .6 1"
            contype="1" conaffinity="2" friction="0 0.005 0.0001"/>
      <!-- The guide rail's walls are drawn, not simulated: the slide joints of the object are
           the rail, so wall contacts would only add friction the paper's model does not have. -->
      <geom class="visual" type="box" size="0.003 0.06 0.008" pos="0.026 0 0.008"
            rgba=".4 .4 .45 1"/>
      <geom class="visual" type="box" size="0.003 0.06 0.008" pos="-0.026 0 0.008"
            rgba=".4 .4 .45 1"/>
      <geom class="visual" type="box" size="0.02 0.03 0.02" pos="0 0 -0.03" rgba=".3 .3 .3 1"/>
      <!-- The finger closes along the palm normal and clamps the object against the palm.
           Its servo target ramps from open to closed over the configured closing time. -->
      <body name="finger" pos="0 0 0.045" gravcomp="1">
        <inertial pos="0 0 0" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
        <joint name="finger" type="slide" axis="0 0 1" range="-0.05 0.005" damping="2"/>
        <geom class="visual" type="box" size="0.012 0.02 0.004" pos="0 0 0.01" rgba=".6 .6 .65 1"/>
        <geom name="fingertip_a" type="sphere" size="0.006" pos="0 0.012 0" rgba=".9 .5 .3 1"
              contype="1" conaffinity="2" friction="1.0 0.005 0.0001"/>
        <geom name="fingertip_b" type="sphere" size="0.006" pos="0 -0.012 0" rgba=".9 .5 .3 1"
              contype="1" conaffinity="2" friction="1.0 0.005 0.0001"/>
      </body>
      <!-- OBJECT -->
    </body>
  </worldbody>
  <actuator>
    <!-- A soft servo: a stiff one (kp 50) kicks the palm at every 0.01 rad step and starts
         slips early. -->
    <position name="wrist" joint="wrist" kp="5" kv="0.2" ctrlrange="-0.88 0.88"/>
    <!-- Clamp force is limited to 8 N; the target is below the palm so it always presses. -->
    <position name="finger" joint="finger" kp="400" kv="4" ctrlrange="-0.05 0.005"
              forcerange="-8 8"/>
  </actuator>
</mujoco>
