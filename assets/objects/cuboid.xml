<!-- The paper's training cuboid: 180 x 40 x 30 mm, 156 g, friction 0.3 (Methods, Task definition).
     Its frame is the geometric centre (the paper's O_p); it rides the rail on two slide joints:
     along the rail (y) and along the palm normal (z), so the palm contact, not a joint, carries
     its weight and Coulomb friction follows m g cos(theta). -->
<body name="object" pos="0 0 0.015">
  <joint name="object_y" type="slide" axis="0 1 0" damping="0" armature="0"/>
  <joint name="object_z" type="slide" axis="0 0 1" damping="0" armature="0"/>
  <geom name="object" type="box" size="0.02 0.09 0.015" mass="0.156" friction="0.3 0.005 0.0001"
        rgba=".2 .5 .8 1" contype="2" conaffinity="1"/>
</body>
