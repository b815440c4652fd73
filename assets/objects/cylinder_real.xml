<!-- Table 1's real-world cylinder: radius 11 mm, length 300 mm, 125.7 g, friction 0.3. Collides
     as a capsule of the same radius and total length (cylinder part 300 - 2 x 11 = 278 mm): MJX
     has no box-cylinder collision. -->
<body name="object" pos="0 0 0.011">
  <joint name="object_y" type="slide" axis="0 1 0"/>
  <joint name="object_z" type="slide" axis="0 0 1"/>
  <geom name="object" type="capsule" size="0.011" fromto="0 -0.139 0 0 0.139 0" mass="0.1257"
        friction="0.3 0.005 0.0001" rgba=".8 .6 .2 1" contype="2" conaffinity="1"/>
</body>
