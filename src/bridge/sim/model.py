"""MJCF assembly: the floating parallel-jaw gripper, its impedance actuators and a task's scene.

The gripper is a free body driven by six ``<position>`` actuators acting on the ``tcp`` site
relative to a mocap ``ref`` site.  With ``refsite`` the actuator length is the TCP's offset from the
reference in the reference frame, so ``kp`` is a true Cartesian stiffness (N/m, N m/rad) and
``kv`` a damping; ``implicitfast`` integrates that damping implicitly (stable at high gains) and
no Python runs per 1 ms step.  Each finger is a servoed base plus a spring-mounted pad (a fin-ray
stand-in): the measured width (between the finger bases) encodes how hard the object is squeezed,
so a recorded width, replayed, reproduces the grip force; the servo's force limit makes the grip
finite, so objects can slip and pivot in hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# Gripper geometry (m).  TCP frame: z = approach (out of the fingertips), x = closing axis.
PAD_HALF = (0.003, 0.009, 0.007)  # pad half-sizes: thickness, width, height
FINGER_MAX_HALF_WIDTH = 0.0425  # each base travels 0..this from the centre line
PAD_STIFFNESS = 4000.0  # N/m per pad (compliance of the finger pad)
PAD_TRAVEL = 0.006  # m
PALM_Z = -0.026  # palm centre along the approach axis (above the TCP)
GRIPPER_MASS = 1.0  # kg (matches Gains.NOMINAL_MASS)
GRIPPER_INERTIA = 0.01  # kg m^2 (matches Gains.NOMINAL_MASS rotational entries)

ROBOT_RGBA = {"body": "0.92 0.92 0.92 1", "finger": "0.75 0.75 0.78 1", "pad": "0.15 0.15 0.15 1",
              "handle": "0 0 0 0"}
HANDHELD_RGBA = {"body": "0.10 0.25 0.65 1", "finger": "0.95 0.55 0.10 1", "pad": "0.95 0.85 0.20 1",
                 "handle": "0.10 0.25 0.65 1"}

OPTION_XML = """
  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="10" solver="Newton" iterations="50"
          ls_iterations="20" gravity="0 0 -9.81"/>
  <size memory="8M"/>
  <visual>
    <global offwidth="640" offheight="640"/>
    <quality shadowsize="0" offsamples="0"/>
    <map znear="0.01"/>
  </visual>
  <default>
    <geom condim="4" friction="0.5 0.005 0.0001" solref="0.004 1" solimp="0.95 0.99 0.0005" margin="0"/>
    <joint solreflimit="0.004 1" solimplimit="0.95 0.99 0.0005"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
  </default>
"""


def gripper_xml(start_z: float = 0.25) -> str:
    """The gripper body (pointing down at the origin of x/y) and the mocap reference."""
    px, py, pz = PAD_HALF
    pad = f"""<geom name="pad_{{s}}" type="box" size="{px} {py} {pz}" pos="{{sign}}{px} 0 0" friction="1.0 0.01 0.0001"
                rgba="{ROBOT_RGBA['pad']}" mass="0.02"/>"""
    finger = f"""<geom name="finger_{{s}}" type="box" size="0.003 0.010 0.0075" pos="{{sign}}0.0105 0 -0.0165"
                rgba="{ROBOT_RGBA['finger']}" mass="0.04"/>"""

    def side(s: str, sign: str, axis: str) -> str:
        return f"""
      <body name="finger_{s}" pos="0 0 0" gravcomp="1">
        <joint name="finger_{s}" type="slide" axis="{axis} 0 0" range="0 {FINGER_MAX_HALF_WIDTH}" damping="5"
               armature="0.01" limited="true"/>
        {finger.format(s=s, sign=sign)}
        <body name="pad_{s}" pos="0 0 0" gravcomp="1">
          <joint name="pad_{s}" type="slide" axis="{axis} 0 0" range="0 {PAD_TRAVEL}" stiffness="{PAD_STIFFNESS}"
                 springref="0.0" damping="3" armature="0.002" limited="true"/>
          {pad.format(s=s, sign=sign)}
        </body>
      </body>"""

    # finger_l sits at +x, its joint coordinate = half width; pad_l slides toward +x (outwards) when pressed
    return f"""
    <body name="ref" mocap="true" pos="0 0 {start_z}" quat="0 1 0 0">
      <site name="ref" size="0.004" rgba="1 0 0 0" group="4"/>
    </body>
    <body name="gripper" pos="0 0 {start_z}" quat="0 1 0 0" gravcomp="1">
      <freejoint name="gripper"/>
      <inertial pos="0 0 -0.05" mass="{GRIPPER_MASS}"
                diaginertia="{GRIPPER_INERTIA} {GRIPPER_INERTIA} {GRIPPER_INERTIA}"/>
      <site name="tcp" size="0.003" rgba="0 1 0 0" group="4"/>
      <geom name="palm" type="box" size="0.050 0.014 0.008" pos="0 0 {PALM_Z - 0.004}" rgba="{ROBOT_RGBA['body']}"
            mass="0"/>
      <geom name="housing" type="cylinder" size="0.030 0.030" pos="0 0 -0.07" rgba="{ROBOT_RGBA['body']}" mass="0"/>
      <geom name="handle" class="visual" type="capsule" size="0.014 0.05" pos="0 0.045 -0.09"
            quat="0.924 0.383 0 0" rgba="{ROBOT_RGBA['handle']}"/>
      <camera name="wrist" pos="0 -0.07 -0.055" xyaxes="1 0 0 0 -0.94 0.34" fovy="80"/>
      {side("l", "", "1")}
      {side("r", "-", "-1")}
    </body>
"""


IMPEDANCE_ACTUATORS = """
    <position name="imp_x" site="tcp" refsite="ref" gear="1 0 0 0 0 0" kp="1000" kv="63" ctrllimited="false"/>
    <position name="imp_y" site="tcp" refsite="ref" gear="0 1 0 0 0 0" kp="1000" kv="63" ctrllimited="false"/>
    <position name="imp_z" site="tcp" refsite="ref" gear="0 0 1 0 0 0" kp="1000" kv="63" ctrllimited="false"/>
    <position name="imp_rx" site="tcp" refsite="ref" gear="0 0 0 1 0 0" kp="30" kv="1.1" ctrllimited="false"/>
    <position name="imp_ry" site="tcp" refsite="ref" gear="0 0 0 0 1 0" kp="30" kv="1.1" ctrllimited="false"/>
    <position name="imp_rz" site="tcp" refsite="ref" gear="0 0 0 0 0 1" kp="30" kv="1.1" ctrllimited="false"/>
    <position name="finger_l" joint="finger_l" kp="{kp}" kv="{kv}" forcelimited="true" forcerange="-{f} {f}"
              ctrllimited="true" ctrlrange="0 {wmax}"/>
    <position name="finger_r" joint="finger_r" kp="{kp}" kv="{kv}" forcelimited="true" forcerange="-{f} {f}"
              ctrllimited="true" ctrlrange="0 {wmax}"/>
"""


def build_model(scene_xml: str, extra_xml: str = "", *, timestep: float = 0.001, finger_kp: float = 15000.0,
                finger_force_limit: float = 20.0, start_z: float = 0.25) -> mujoco.MjModel:
    """Compile gripper + task scene (``scene_xml`` goes inside <worldbody>, ``extra_xml`` after it)."""
    xml = f"""<mujoco model="bridge_sim">
  <compiler angle="radian" autolimits="true"/>
  {OPTION_XML.format(timestep=timestep)}
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.50 0.45" rgb2="0.50 0.46 0.41"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 0 1.2" dir="0 0 -1" castshadow="false" diffuse="0.8 0.8 0.8"/>
    <light name="side" pos="0.6 -0.6 0.8" dir="-0.5 0.5 -0.6" castshadow="false" diffuse="0.35 0.35 0.35"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" material="table"/>
    {gripper_xml(start_z)}
    {scene_xml}
  </worldbody>
  <contact>
    <exclude body1="gripper" body2="finger_l"/>
    <exclude body1="gripper" body2="finger_r"/>
    <exclude body1="gripper" body2="pad_l"/>
    <exclude body1="gripper" body2="pad_r"/>
    <exclude body1="finger_l" body2="finger_r"/>
    <exclude body1="finger_l" body2="pad_r"/>
    <exclude body1="finger_r" body2="pad_l"/>
  </contact>
  <actuator>
    {IMPEDANCE_ACTUATORS.format(kp=finger_kp, kv=2 * (finger_kp * 0.06) ** 0.5, f=finger_force_limit,
                                wmax=FINGER_MAX_HALF_WIDTH)}
  </actuator>
  {extra_xml}
</mujoco>"""
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:  # pragma: no cover - a bug in a task's MJCF
        raise RuntimeError(f"MJCF failed to compile: {e}") from None


GRIPPER_BODIES = ("gripper", "finger_l", "finger_r", "pad_l", "pad_r")


@dataclass(frozen=True)
class GripperIds:
    """Indices of the gripper's parts in a built model (looked up once)."""

    tcp_site: int
    gripper_body: int
    mocap: int  # the ``ref`` body's mocap index
    imp_act: np.ndarray  # the six impedance actuators x, y, z, rx, ry, rz
    finger_act: np.ndarray  # left, right
    g_qadr: int  # the gripper's free joint in qpos / qvel
    g_vadr: int
    finger_qadr: np.ndarray
    pad_geoms: np.ndarray  # left, right
    geom_is_gripper: np.ndarray  # (ngeom,) bool


def gripper_ids(m: mujoco.MjModel) -> GripperIds:
    name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
    obj = mujoco.mjtObj
    gj = name(obj.mjOBJ_JOINT, "gripper")
    gbodies = {name(obj.mjOBJ_BODY, b) for b in GRIPPER_BODIES}
    return GripperIds(
        tcp_site=name(obj.mjOBJ_SITE, "tcp"), gripper_body=name(obj.mjOBJ_BODY, "gripper"),
        mocap=int(m.body_mocapid[name(obj.mjOBJ_BODY, "ref")]),
        imp_act=np.array([name(obj.mjOBJ_ACTUATOR, f"imp_{a}") for a in ("x", "y", "z", "rx", "ry", "rz")]),
        finger_act=np.array([name(obj.mjOBJ_ACTUATOR, f"finger_{s}") for s in "lr"]),
        g_qadr=int(m.jnt_qposadr[gj]), g_vadr=int(m.jnt_dofadr[gj]),
        finger_qadr=np.array([m.jnt_qposadr[name(obj.mjOBJ_JOINT, f"finger_{s}")] for s in "lr"]),
        pad_geoms=np.array([name(obj.mjOBJ_GEOM, f"pad_{s}") for s in "lr"]),
        geom_is_gripper=np.isin(m.geom_bodyid, list(gbodies)))
