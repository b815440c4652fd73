<!-- Table 1's hammer: a wooden handle 270 x 24 x 17 mm, 47.5 g, and a steel head 93 x 20 x 19 mm,
     207.5 g, at the handle's +y end, lying across the rail. The frame (O_p) is the handle's
     geometric centre; the centre of mass sits 101.7 mm towards the head. The head's bottom is
     flush with the handle's so that only the handle rides on the palm. -->
<body name="object" pos="0 0 0.0085">
  <joint name="object_y" type="slide" axis="0 1 0"/>
  <joint name="object_z" type="slide" axis="0 0 1"/>
  <geom name="object" type="box" size="0.012 0.135 0.0085" mass="0.0475"
        friction="0.3 0.005 0.0001" rgba=".7 .5 .3 1" contype="2" conaffinity="1"/>
  <geom name="object_head" type="box" size="0.0465 0.010 0.0095" pos="0 0.125 0.001"
        mass="0.2075" friction="0.3 0.005 0.0001" rgba=".5 .5 .55 1" contype="2"
        conaffinity="1"/>
</body>
