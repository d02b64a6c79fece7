"""MJCF generation for the rotation-symmetric tabletop.

Geometry (metres, world frame z up, table centre at the origin = rotation axis):

* round table of radius ``TABLE_RADIUS`` whose top surface is the plane z = 0;
* one directional light straight above (direction -z), no shadows, so lighting is
  invariant under rotation about z;
* ``top`` camera on the z axis at height ``TOP_CAM_HEIGHT`` with identity orientation
  (looks down -z, image right = world +x, image up = world +y); its field of view makes
  the image half-width at table height ``TOP_HALF_WIDTH``, so the inscribed image circle
  contains the whole object workspace (positions up to ``POS_RADIUS`` plus object extents);
* a floating parallel-jaw gripper ``ee`` (no arm base; a free body with gravity compensation,
  welded to the mocap body ``ee_target`` so that it has real velocities and friction works),
  whose origin is the pinch point between the fingers; the fingers close along the gripper's local y axis and a
  ``wrist`` camera looks down between them;
* object slots (free bodies) whose kind (block / bar / pad / marker) is fixed per task and whose
  colour is assigned at reset.
"""
from __future__ import annotations

import math

IMAGE_SIZE = 64  # side of the square top and wrist camera images (pixels) unless told otherwise

TABLE_RADIUS = 0.36
TOP_CAM_HEIGHT = 0.70
TOP_HALF_WIDTH = 0.22          # image half-width at z = 0
POS_RADIUS = 0.14              # object centres are sampled in this disk
WORKSPACE_RADIUS = 0.20        # gripper xy is clipped to this disk
Z_MIN, Z_MAX = 0.028, 0.30     # gripper pinch-point height limits
BLOCK_HALF = 0.025             # 5 cm cubes
BAR_HALF = (0.06, 0.0125, 0.0125)
PAD_HALF = (0.045, 0.002)      # radius, half-height of flat round pads
MARKER_HALF = (0.075, 0.02, 0.001)
FINGER_HALF = (0.012, 0.006, 0.025)  # x (along jaw), y (thickness), z
FINGER_MAX = 0.04              # each finger travels 0 .. FINGER_MAX -> gap 0 .. 0.08
MAX_WIDTH = 2 * FINGER_MAX

# Object kinds: geometry, collision, mass and the clearance radius used when sampling layouts;
# ``yaw_period``: the object looks the same turned by this angle about z (a square block pi/2,
# a bar or marker pi: they have a long axis), None for a round pad (no orientation).
KINDS = {
    "block": dict(radius=0.036, height=BLOCK_HALF, yaw_period=math.pi / 2),
    "bar": dict(radius=0.062, height=BAR_HALF[2], yaw_period=math.pi),
    "pad": dict(radius=PAD_HALF[0], height=PAD_HALF[1], yaw_period=None),
    "marker": dict(radius=MARKER_HALF[0], height=MARKER_HALF[2], yaw_period=math.pi),
}

COLORS = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.10, 0.70, 0.20),
    "blue": (0.12, 0.25, 0.90),
    "yellow": (0.95, 0.85, 0.10),
    "purple": (0.60, 0.20, 0.75),
    "orange": (1.00, 0.50, 0.05),
    "cyan": (0.10, 0.80, 0.85),
    "white": (0.95, 0.95, 0.95),
}


def _object_xml(i: int, kind: str) -> str:
    name = f"obj{i}"
    if kind == "block":
        h = BLOCK_HALF
        geom = (f'<geom name="{name}" type="box" size="{h} {h} {h}" mass="0.05" '
                f'friction="1.2 0.01 0.001" condim="4" rgba="1 1 1 1"/>')
        z = h
    elif kind == "bar":
        hx, hy, hz = BAR_HALF
        geom = (f'<geom name="{name}" type="box" size="{hx} {hy} {hz}" mass="0.04" '
                f'friction="1.2 0.01 0.001" condim="4" rgba="1 1 1 1"/>')
        z = hz
    elif kind == "pad":
        r, hz = PAD_HALF
        geom = (f'<geom name="{name}" type="cylinder" size="{r} {hz}" mass="0.2" '
                f'friction="1.0 0.01 0.001" rgba="1 1 1 1"/>')
        z = hz
    elif kind == "marker":
        hx, hy, hz = MARKER_HALF
        # a flat marker painted on the table: it rests on the table (contype bit 2 matches the
        # table's conaffinity) but nothing else collides with it
        geom = (f'<geom name="{name}" type="box" size="{hx} {hy} {hz}" mass="0.2" '
                f'contype="2" conaffinity="0" rgba="1 1 1 1"/>')
        z = hz
    else:  # pragma: no cover - guarded by callers
        raise ValueError(f"unknown object kind {kind!r}")
    return (f'<body name="{name}" pos="0 0 {z}"><freejoint name="{name}_joint"/>'
            f'{geom}</body>')


def build_xml(kinds: list[str]) -> str:
    """Return the MJCF string for a scene with one object slot per entry of ``kinds``."""
    fovy = math.degrees(2 * math.atan(TOP_HALF_WIDTH / TOP_CAM_HEIGHT))
    fx, fy, fz = FINGER_HALF
    objects = "\n".join(_object_xml(i, k) for i, k in enumerate(kinds))
    return f"""
<mujoco model="equivla_tabletop">
  <compiler angle="radian"/>
  <option timestep="0.004" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0 0 0" specular="0 0 0"/>
    <map znear="0.01" zfar="5"/>
  </visual>
  <worldbody>
    <light name="top_light" directional="true" pos="0 0 2" dir="0 0 -1" castshadow="false"
           diffuse="0.75 0.75 0.75" specular="0 0 0"/>
    <geom name="floor" type="plane" size="0 0 0.05" pos="0 0 -0.40" rgba="0.30 0.30 0.32 1"
          contype="0" conaffinity="0"/>
    <geom name="table" type="cylinder" size="{TABLE_RADIUS} 0.02" pos="0 0 -0.02"
          rgba="0.62 0.55 0.45 1" friction="1.0 0.01 0.001" contype="1" conaffinity="3"/>
    <camera name="top" pos="0 0 {TOP_CAM_HEIGHT}" quat="1 0 0 0" fovy="{fovy:.6f}"/>
    <body name="ee_target" mocap="true" pos="0 0 0.2"/>
    <body name="ee" pos="0 0 0.2" gravcomp="1">
      <freejoint name="ee_joint"/>
      <geom name="palm" mass="0.3" type="box" size="0.016 {FINGER_MAX + 2 * fy + 0.004} 0.006"
            pos="0 0 {fz + 0.016}" rgba="0.25 0.25 0.28 1" contype="0" conaffinity="0"/>
      <geom name="wrist_post" mass="0.1" type="cylinder" size="0.012 0.03" pos="0 0 {fz + 0.05}"
            rgba="0.25 0.25 0.28 1" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="0 0 {fz + 0.012}" quat="1 0 0 0" fovy="75"/>
      <body name="finger_l" pos="0 0 0">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" damping="40"
               armature="0.01"/>
        <geom name="finger_l" type="box" size="{fx} {fy} {fz}" pos="0 {fy} 0" mass="0.02"
              friction="1.5 0.02 0.002" condim="4" rgba="0.80 0.80 0.82 1"/>
      </body>
      <body name="finger_r" pos="0 0 0">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" damping="40"
               armature="0.01"/>
        <geom name="finger_r" type="box" size="{fx} {fy} {fz}" pos="0 {-fy} 0" mass="0.02"
              friction="1.5 0.02 0.002" condim="4" rgba="0.80 0.80 0.82 1"/>
      </body>
    </body>
    {objects}
  </worldbody>
  <equality>
    <weld name="ee_weld" body1="ee_target" body2="ee" solref="0.01 1"/>
  </equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="300" ctrlrange="0 {FINGER_MAX}"
              forcerange="-12 12"/>
    <position name="finger_r" joint="finger_r" kp="300" ctrlrange="0 {FINGER_MAX}"
              forcerange="-12 12"/>
  </actuator>
</mujoco>
"""
