<!-- The sweep cylinder of Table 4: radius 15 mm, length 200 mm, lying along the rail, 150 g
     nominal. MJX's JAX backend has no box-cylinder collision, so it collides as a capsule of the
     same radius whose total length (cylinder part plus both caps) is the cylinder's 200 mm; the
     contact with the flat palm is the same line, the caps only round the ends. fromto gives the
     capsule's axis (the cylinder part: 200 - 2 x 15 = 170 mm). -->
<body name="object" pos="0 0 0.015">
  <joint name="object_y" type="slide" axis="0 1 0"/>
  <joint name="object_z" type="slide" axis="0 0 1"/>
  <geom name="object" type="capsule" size="0.015" fromto="0 -0.085 0 0 0.085 0" mass="0.150"
        friction="0.3 0.005 0.0001" rgba=".8 .4 .2 1" contype="2" conaffinity="1"/>
</body>
