<!-- Table 1's real-world cuboid: 320 x 40 x 20 mm, 161.3 g, friction 0.3. -->
<body name="object" pos="0 0 0.010">
  <joint name="object_y" type="slide" axis="0 1 0"/>
  <joint name="object_z" type="slide" axis="0 0 1"/>
  <geom name="object" type="box" size="0.02 0.16 0.010" mass="0.1613" friction="0.3 0.005 0.0001"
        rgba=".2 .6 .5 1" contype="2" conaffinity="1"/>
</body>
