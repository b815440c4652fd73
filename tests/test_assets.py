"""Assets: every object loads in MuJoCo and MJX, units are radians, unsupported pairs raise."""

import math

import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver

from regrasp_mjx import assets


@pytest.mark.parametrize("name", assets.object_names())
def test_every_object_loads_in_mjx(name):
  m = assets.load_model(name)
  mx = mjx.put_model(m, impl="jax")
  assert mx.nq == m.nq == 4
  # The object's weight must rest on contacts with the palm's pads (filterparent disabled).
  pairs = {tuple(sorted(p)) for p in assets.colliding_pairs(m)}
  obj = m.geom("object").id
  for pad in ("palm_pad_a", "palm_pad_b"):
    assert tuple(sorted((m.geom(pad).id, obj))) in pairs


def test_box_palm_variant_collides_with_the_palm_box():
  m = assets.load_model("cuboid", palm="box")
  pairs = {tuple(sorted(p)) for p in assets.colliding_pairs(m)}
  obj = m.geom("object").id
  assert tuple(sorted((m.geom("palm").id, obj))) in pairs
  assert not any(m.geom(pad).id in p for pad in ("palm_pad_a", "palm_pad_b") for p in pairs)
  with pytest.raises(assets.AssetError, match="unknown palm 'felt'; expected one of pads, box"):
    assets.load_model("cuboid", palm="felt")


@pytest.mark.parametrize("name", assets.object_names())
def test_masses_and_radian_units(name):
  m = assets.load_model(name)
  spec = assets.OBJECTS[name]
  assert m.body("object").mass[0] * 1000 == pytest.approx(spec.mass_g, rel=1e-6)
  # <compiler angle="radian"/>: the wrist range is +-0.88 rad, not +-0.88 degrees.
  np.testing.assert_allclose(m.jnt_range[m.joint("wrist").id], [-0.88, 0.88])
  np.testing.assert_allclose(m.actuator("wrist").ctrlrange, [-0.88, 0.88])


def test_hammer_centre_of_mass_near_head():
  m = assets.load_model("hammer")
  # Handle 47.5 g at 0, head 207.5 g at 125 mm: (207.5 * 125) / 255 = 101.7 mm.
  assert m.body("object").ipos[1] * 1000 == pytest.approx(101.7, abs=0.1)


def test_pair_table_matches_mjx():
  ours = assets._MJX_PAIRS
  names = assets._GEOM_TYPE_NAMES
  theirs = {frozenset((names[int(a)], names[int(b)])) for a, b in collision_driver._COLLISION_FUNC}
  assert ours == theirs


def test_box_cylinder_is_rejected_with_names():
  xml = """<mujoco><option><flag filterparent="disable"/></option><worldbody>
    <body name="hand"><joint type="hinge" axis="1 0 0"/>
      <geom name="palm_box" type="box" size=".05 .05 .005"/>
      <body name="obj" pos="0 0 .02"><joint type="slide" axis="0 1 0"/>
        <geom name="rod" type="cylinder" size=".015 .1" euler="1.57 0 0"/></body>
    </body></worldbody></mujoco>"""
  m = mujoco.MjModel.from_xml_string(xml)
  with pytest.raises(assets.AssetError, match=r"box-cylinder.*'palm_box'.*'rod'|cylinder-box"):
    assets.check_mjx_collisions(m)
  # And MJX itself would not accept it: the check is not stricter than MJX.
  with pytest.raises(NotImplementedError):
    mjx.put_model(m, impl="jax")


def test_unknown_object_message():
  with pytest.raises(assets.AssetError, match="unknown object 'anvil'; expected one of cuboid"):
    assets.load_model("anvil")


def test_cylinder_proxy_has_the_cylinders_length():
  for name, r, length in (("cylinder", 15, 200), ("cylinder_real", 11, 300)):
    m = assets.load_model(name)
    g = m.geom("object")
    assert g.type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert g.size[0] * 1000 == pytest.approx(r)
    assert (2 * g.size[1] + 2 * g.size[0]) * 1000 == pytest.approx(length)
    assert math.isclose(m.body("object").mass[0] * 1000, assets.OBJECTS[name].mass_g)
