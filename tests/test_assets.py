"""Assets: every object loads in MuJoCo and MJX, units are radians, unsupported pairs raise, and
the pairs the MJX check looks at are the pairs MJX collides."""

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
  # <compiler angle="radian"/>: the wrist range is +-0.88 rad. Under MuJoCo's default degrees
  # the compiler would store +-0.88 degrees (0.0154 rad) here: this line tests the units.
  wrist_range = m.jnt_range[m.joint("wrist").id]
  np.testing.assert_allclose(wrist_range, [-0.88, 0.88])
  # MuJoCo never converts ctrlrange, so it alone cannot show a degree/radian slip; this checks
  # that the servo's target range is the joint's range, in the joint's converted units.
  np.testing.assert_allclose(m.actuator("wrist").ctrlrange, wrist_range)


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


# A world box under a free cylinder, filterparent at its default (enabled).
_WORLD_BOX_FREE_CYLINDER = """<mujoco><worldbody>
  <geom name="table" type="box" size=".2 .2 .01"/>
  <body name="can" pos="0 0 .045"><freejoint/><geom name="can" type="cylinder" size=".03 .04"/>
  </body></worldbody></mujoco>"""


def test_world_geoms_are_never_parent_filtered():
  """MuJoCo and MJX skip parent filtering when either weld body is the world: the free cylinder,
  a child of the world, touches the world's box, so the check must refuse what put_model does."""
  m = mujoco.MjModel.from_xml_string(_WORLD_BOX_FREE_CYLINDER)
  assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  assert d.ncon > 0  # MuJoCo C collides them
  assert assets.colliding_pairs(m) == [(m.geom("table").id, m.geom("can").id)]
  with pytest.raises(assets.AssetError, match=r"box-cylinder.*'table' and 'can'"):
    assets.check_mjx_collisions(m)
  with pytest.raises(NotImplementedError):
    mjx.put_model(m, impl="jax")


@pytest.mark.parametrize(
  "xml",
  [
    _WORLD_BOX_FREE_CYLINDER,
    # Parent filtering between two moving bodies, on and off.
    *(
      f"""<mujoco><option><flag filterparent="{flag}"/></option><worldbody>
      <body name="arm"><joint type="hinge"/><geom type="box" size=".1 .1 .1"/>
        <body name="hand"><joint type="hinge"/><geom type="sphere" size=".1"/>
          <body name="tip"><geom type="capsule" size=".05 .1"/></body></body></body>
      </worldbody></mujoco>"""
      for flag in ("enable", "disable")
    ),
    # An excluded body pair, and a pair that only an explicit <pair> makes.
    """<mujoco><worldbody><geom name="floor" type="plane" size="1 1 .1" contype="0" conaffinity="0"/>
      <body name="a"><freejoint/><geom name="a" type="sphere" size=".1"/></body>
      <body name="b"><freejoint/><geom type="sphere" size=".1"/></body>
    </worldbody><contact><exclude body1="b" body2="a"/><pair geom1="a" geom2="floor"/></contact>
    </mujoco>""",
  ],
  ids=["world_parent", "filterparent_on", "filterparent_off", "exclude_and_pair"],
)
def test_colliding_pairs_match_mjx(xml):
  m = mujoco.MjModel.from_xml_string(xml)
  ours = {tuple(sorted(p)) for p in assets.colliding_pairs(m)}
  theirs = {tuple(sorted((int(a), int(b)))) for a, b, _ in collision_driver.geom_pairs(m)}
  assert ours == theirs


@pytest.mark.parametrize("palm", assets.PALMS)
def test_colliding_pairs_match_mjx_for_every_asset(palm):
  for name in assets.object_names():
    m = assets.load_model(name, palm)
    ours = {tuple(sorted(p)) for p in assets.colliding_pairs(m)}
    theirs = {tuple(sorted((int(a), int(b)))) for a, b, _ in collision_driver.geom_pairs(m)}
    assert ours == theirs, name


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
