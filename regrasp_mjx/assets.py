"""The one loader of the project's MJCF assets, and the MJX support check run on every load.

The hand (``assets/hand.xml``) and each object (``assets/objects/NAME.xml``) are separate files;
``load_model`` inserts the object's body at the hand's OBJECT marker, so every object shares one
hand and one set of solver options. Needs ``mujoco`` only (no jax), so the MuJoCo C twin and the
deployment simulator use it too.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco

PROJECT_ROOT = pathlib.Path(__file__).resolve().parent.parent
ASSETS_DIR = PROJECT_ROOT / "assets"
_OBJECT_MARKER = "<!-- OBJECT -->"


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  """Nominal properties of one object (the paper's Methods and Table 1)."""

  name: str
  """Asset name: ``assets/objects/<name>.xml``."""
  mass_g: float
  """Nominal total mass in grams (the randomized mass replaces it)."""
  friction: float
  """Nominal Coulomb friction coefficient against the palm."""
  length_mm: float
  """Length along the rail in mm."""
  description: str


OBJECTS: dict[str, ObjectSpec] = {
  o.name: o
  for o in (
    ObjectSpec("cuboid", 156.0, 0.3, 180.0, "training cuboid 180x40x30 mm"),
    ObjectSpec("cylinder", 150.0, 0.3, 200.0, "sweep cylinder r15 x 200 mm (capsule proxy)"),
    ObjectSpec("hammer", 255.0, 0.3, 270.0, "hammer: handle 270x24x17 mm + steel head"),
    ObjectSpec("cuboid_real", 161.3, 0.3, 320.0, "Table 1 cuboid 320x40x20 mm"),
    ObjectSpec("cylinder_real", 125.7, 0.3, 300.0, "Table 1 cylinder r11 x 300 mm (capsule)"),
  )
}

# MJX's JAX backend collision table (mujoco/mjx/_src/collision_driver.py). Pairs not listed
# raise in mjx.put_model or, worse, would be skipped; we check before MJX sees the model.
_MJX_PAIRS = {
  frozenset(p)
  for p in [
    ("plane", "sphere"),
    ("plane", "capsule"),
    ("plane", "box"),
    ("plane", "ellipsoid"),
    ("plane", "cylinder"),
    ("plane", "mesh"),
    ("sphere", "sphere"),
    ("sphere", "capsule"),
    ("sphere", "box"),
    ("sphere", "cylinder"),
    ("sphere", "mesh"),
    ("sphere", "ellipsoid"),
    ("capsule", "capsule"),
    ("capsule", "box"),
    ("capsule", "mesh"),
    ("capsule", "ellipsoid"),
    ("capsule", "cylinder"),
    ("box", "box"),
    ("box", "mesh"),
    ("mesh", "mesh"),
    ("ellipsoid", "ellipsoid"),
    ("ellipsoid", "cylinder"),
    ("cylinder", "cylinder"),
    ("hfield", "sphere"),
    ("hfield", "capsule"),
    ("hfield", "box"),
    ("hfield", "mesh"),
  ]
}

_GEOM_TYPE_NAMES = {
  int(getattr(mujoco.mjtGeom, n)): n[len("mjGEOM_") :].lower()
  for n in dir(mujoco.mjtGeom)
  if n.startswith("mjGEOM_")
}


class AssetError(ValueError):
  """An asset that cannot be loaded or that MJX cannot simulate faithfully."""


def object_names() -> tuple[str, ...]:
  """Names of the objects shipped in ``assets/objects``."""
  return tuple(OBJECTS)


def check_object(name: str) -> ObjectSpec:
  """Returns the spec of ``name`` or raises AssetError listing the known objects."""
  if name not in OBJECTS:
    raise AssetError(f"unknown object {name!r}; expected one of {', '.join(OBJECTS)}")
  return OBJECTS[name]


@functools.cache
def model_xml(name: str) -> str:
  """The full MJCF text of the hand holding object ``name``."""
  check_object(name)
  hand = (ASSETS_DIR / "hand.xml").read_text()
  if _OBJECT_MARKER not in hand:
    raise AssetError(f"{ASSETS_DIR / 'hand.xml'} has no {_OBJECT_MARKER} marker")
  body = (ASSETS_DIR / "objects" / f"{name}.xml").read_text()
  return hand.replace(_OBJECT_MARKER, body)


PALMS = ("pads", "box")
"""Palm contact surfaces: two sphere pads (the default) or the flat palm box (box-box on MJX)."""
PALM_SUPPORT_MM = {"pads": 45.0, "box": 60.0}
"""How far along the rail each palm surface holds an object up: the pads' centres (+-45 mm) and
the palm box's half-length (60 mm) in ``hand.xml``. An object whose centre is further than this
plus half its length from the palm's centre touches neither and falls (``support_mm``)."""


def support_mm(name: str, palm: str = "pads") -> float:
  """|O_p| beyond which object ``name`` has left the palm ``palm`` (``PALM_SUPPORT_MM``)."""
  return PALM_SUPPORT_MM[palm] + OBJECTS[name].length_mm / 2.0


_PADS = ("palm_pad_a", "palm_pad_b")


def load_model(name: str = "cuboid", palm: str = "pads") -> mujoco.MjModel:
  """Compiles the hand with object ``name`` and checks that MJX supports every contact pair.

  ``palm="box"`` makes the palm box the contact surface instead of the two pads (same friction,
  same support for a rail-bound object; MJX's box-box collision is the costlier pair).
  """
  if palm not in PALMS:
    raise AssetError(f"unknown palm {palm!r}; expected one of {', '.join(PALMS)}")
  if palm == "pads":
    m = mujoco.MjModel.from_xml_string(model_xml(name))
  else:
    # Switched in the spec, before compiling: the compiled model's bounding-volume tree only
    # holds the geoms that collided at compile time.
    spec = mujoco.MjSpec.from_string(model_xml(name))
    spec.geom("palm").contype, spec.geom("palm").conaffinity = 1, 2
    for pad in _PADS:
      spec.geom(pad).contype = spec.geom(pad).conaffinity = 0
    m = spec.compile()
  check_mjx_collisions(m)
  return m


def colliding_pairs(m: mujoco.MjModel) -> list[tuple[int, int]]:
  """Geom pairs that MuJoCo's and MJX's broad phase may test.

  The rules of mujoco/mjx/_src/collision_driver.py, which MuJoCo C shares: contype/conaffinity,
  <exclude> body pairs, no pair within one weld body, and parent-child filtering, which never
  applies when either weld body is the world (a world geom still touches a free body, whose
  parent the world is); plane-plane and plane-hfield are skipped; explicit <pair>s are added.
  """
  filter_parent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
  excluded = {int(s) for s in m.exclude_signature}
  weld, parent = m.body_weldid, m.body_parentid
  pairs = []
  for g1 in range(m.ngeom):
    for g2 in range(g1 + 1, m.ngeom):
      compatible = (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (
        m.geom_contype[g2] & m.geom_conaffinity[g1]
      )
      if not compatible:
        continue
      b1, b2 = sorted((int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])))
      if (b1 << 16) + b2 in excluded:
        continue
      w1, w2 = weld[b1], weld[b2]
      if w1 == w2:
        continue
      parent_child = w1 == weld[parent[w2]] or w2 == weld[parent[w1]]
      if filter_parent and w1 != 0 and w2 != 0 and parent_child:
        continue
      types = {_GEOM_TYPE_NAMES[int(m.geom_type[g])] for g in (g1, g2)}
      if types in ({"plane"}, {"plane", "hfield"}):
        continue
      pairs.append((g1, g2))
  pairs.extend(zip(m.pair_geom1.tolist(), m.pair_geom2.tolist(), strict=True))
  return pairs


def check_mjx_collisions(m: mujoco.MjModel) -> None:
  """Raises AssetError naming the two geoms of the first pair MJX's JAX backend cannot collide."""
  for g1, g2 in colliding_pairs(m):
    t1 = _GEOM_TYPE_NAMES[int(m.geom_type[g1])]
    t2 = _GEOM_TYPE_NAMES[int(m.geom_type[g2])]
    if frozenset((t1, t2)) not in _MJX_PAIRS:
      n1 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g1) or f"geom {g1}"
      n2 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g2) or f"geom {g2}"
      raise AssetError(
        f"MJX has no {t1}-{t2} collision: geoms {n1!r} and {n2!r} would not touch; "
        "use a supported proxy (a capsule for a cylinder against a box)"
      )
