"""MuJoCo model of the JACO2 j2s7s300 arm in the FERL scene, generated from ``jaco.py``/``scene.py``.

The body frame of ``link_k`` equals the frame of link k in :mod:`ferl.robot.fk` exactly (same
origins, quaternions from the same URDF rpy, hinge about local z), so ``mj_kinematics`` is a third,
independent forward kinematics. Geometry is a set of capsules along each link's segment to the next
joint origin; masses follow the kinova URDF. Bodies are gravity-compensated (``gravcomp``) the way the
real arm's low-level controller is, so position actuators hold a pose with gravity on.

Object bodies (``human``, ``laptop``, ``object1``, ``object2``) are mocap bodies: their positions come
from a :class:`~ferl.world.scene.Scene` and can be moved at run time with :meth:`JacoModel.set_objects`.
They are visual markers only (no contacts). Bodies of objects the scene does not name are parked at
:data:`PARKED`, far below the floor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from ferl.robot.jaco import (
    FINGER_LIMITS,
    FINGER_ORIGINS,
    FINGER_TIP,
    JOINTS,
    N_JOINTS,
    TOOL_OFFSET,
    rpy_matrix,
)
from ferl.world import scene as sc
from ferl.world.scene import DEFAULT_SCENE, Scene

TIMESTEP = 0.002
"""500 Hz, the JACO2 control rate."""

LINK_NAMES: tuple[str, ...] = tuple(f"link_{k}" for k in range(1, N_JOINTS + 1))
JOINT_NAMES: tuple[str, ...] = tuple(f"joint_{k}" for k in range(1, N_JOINTS + 1))
FINGER_NAMES: tuple[str, ...] = ("finger_1", "finger_2", "finger_3")
ARM_BODIES: tuple[str, ...] = ("base",) + LINK_NAMES + FINGER_NAMES
"""Bodies whose geoms take part in the self-collision check."""

LINK_MASSES = (0.7477, 0.99, 0.99, 0.6763, 0.463, 0.463, 0.99)
"""Link masses (kg, kinova URDF); link_7 includes the hand and fingers (moving mass ~5.3 kg)."""
LINK_RADII = (0.046, 0.046, 0.043, 0.04, 0.04, 0.04, 0.042)
"""Capsule radius per link (m)."""
HAND_LENGTH = 0.085
"""Length of the hand capsule along link_7's -z (m)."""
BASE_RADIUS = 0.045
FINGER_MASS = 0.01
FINGER_RADIUS = 0.009
FINGER_TIP_END = (FINGER_TIP[0] + 0.036, FINGER_TIP[1] + 0.006, 0.0)
"""End of the distal (tip) segment in the finger frame, slightly curved towards the palm."""

KP = (150.0, 150.0, 150.0, 150.0, 60.0, 60.0, 60.0)
"""Position-actuator gains of the arm joints (Nm/rad)."""
DAMPING = (10.0, 10.0, 10.0, 10.0, 2.5, 2.5, 2.5)
ARMATURE = (0.1, 0.1, 0.1, 0.1, 0.03, 0.03, 0.03)
FORCE_LIMIT = (40.0, 40.0, 40.0, 40.0, 15.0, 15.0, 15.0)
FINGER_KP, FINGER_DAMPING, FINGER_ARMATURE = 2.0, 0.05, 0.001

PARKED = (0.0, 0.0, -10.0)
"""Where mocap bodies of objects absent from the scene are put."""
OBJECT_SHIFT = (0.0, 0.0, sc.TABLE_Z)
"""Offset of the laptop/object body from the stored centre (the boxes rest on the table)."""
OBJECT_BODIES: tuple[str, ...] = ("human", "laptop", "object1", "object2")
FURNITURE: tuple[str, ...] = ("mount", "table", "leg_1", "leg_2", "leg_3", "leg_4", "cabinet", "floor")
TABLE_GEOMS: tuple[str, ...] = ("mount", "table", "leg_1", "leg_2", "leg_3", "leg_4")

_ADJACENT: tuple[tuple[str, str], ...] = (
    (("base", "link_1"),)
    + tuple((LINK_NAMES[k], LINK_NAMES[k + 1]) for k in range(N_JOINTS - 1))
    + tuple(("link_7", f) for f in FINGER_NAMES)
    + (("finger_1", "finger_2"), ("finger_1", "finger_3"), ("finger_2", "finger_3"))
)
"""Body pairs never counted as self-collision (touching at a joint, or the fingers among each other)."""


def _f(x: float) -> str:
    return repr(float(x))


def _v(xs) -> str:
    return " ".join(_f(x) for x in xs)


def rpy_quat(rpy: tuple[float, float, float]) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of the URDF rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, rpy_matrix(rpy).reshape(-1))
    return q


def object_positions(scene: Scene) -> dict[str, tuple[float, float, float]]:
    """Mocap body position of every object body for ``scene`` (absent objects parked)."""
    pos = {name: PARKED for name in OBJECT_BODIES}
    for label, centre in zip(scene.labels, (scene.object_a, scene.object_b)):
        if label not in OBJECT_BODIES:
            raise ValueError(f"Scene.labels: unknown object {label!r}; known: {list(OBJECT_BODIES)}")
        c = np.asarray(centre, dtype=float)
        if label != "human":
            c = c + np.asarray(OBJECT_SHIFT)
        pos[label] = tuple(float(v) for v in c)
    return pos


def _capsule(name: str, a, b, radius: float, mass: float, rgba: str) -> str:
    return (
        f'<geom name="{name}" type="capsule" fromto="{_v(a)} {_v(b)}" size="{_f(radius)}" '
        f'mass="{_f(mass)}" rgba="{rgba}" class="arm"/>'
    )


def _arm_xml() -> str:
    lines: list[str] = [f'<body name="base" pos="0 0 0">']
    lines.append(
        f'<geom name="base_geom" type="cylinder" fromto="0 0 0 0 0 {_f(JOINTS[0].origin_xyz[2] - 0.002)}" '
        f'size="{_f(BASE_RADIUS)}" mass="0.46784" rgba="0.2 0.2 0.2 1" class="arm"/>'
    )
    for k, joint in enumerate(JOINTS):
        name = LINK_NAMES[k]
        lines.append(
            f'<body name="{name}" pos="{_v(joint.origin_xyz)}" quat="{_v(rpy_quat(joint.origin_rpy))}" gravcomp="1">'
        )
        if joint.continuous:
            lim = 'limited="false"'
        else:
            lim = f'limited="true" range="{_f(joint.lower)} {_f(joint.upper)}"'
        lines.append(
            f'<joint name="{JOINT_NAMES[k]}" type="hinge" pos="0 0 0" axis="0 0 1" {lim} '
            f'damping="{_f(DAMPING[k])}" armature="{_f(ARMATURE[k])}"/>'
        )
        rgba = "0.25 0.25 0.3 1" if k % 2 == 0 else "0.6 0.6 0.65 1"
        if k + 1 < N_JOINTS:
            end = JOINTS[k + 1].origin_xyz
            lines.append(_capsule(f"{name}_geom", (0, 0, 0), end, LINK_RADII[k], LINK_MASSES[k], rgba))
        else:
            hand_mass = LINK_MASSES[k] - len(FINGER_NAMES) * FINGER_MASS
            lines.append(_capsule("hand_geom", (0, 0, 0), (0, 0, -HAND_LENGTH), LINK_RADII[k], hand_mass, rgba))
            lines.append('<site name="ee" pos="0 0 0" size="0.01" rgba="1 0 0 1"/>')
            lines.append(f'<site name="tool" pos="{_v(TOOL_OFFSET)}" size="0.01" rgba="0 1 0 1"/>')
            for i, (xyz, rpy) in enumerate(FINGER_ORIGINS):
                fname = FINGER_NAMES[i]
                lines.append(f'<body name="{fname}" pos="{_v(xyz)}" quat="{_v(rpy_quat(rpy))}" gravcomp="1">')
                lines.append(
                    f'<joint name="{fname}_joint" type="hinge" pos="0 0 0" axis="0 0 1" limited="true" '
                    f'range="{_f(FINGER_LIMITS[0])} {_f(FINGER_LIMITS[1])}" damping="{_f(FINGER_DAMPING)}" '
                    f'armature="{_f(FINGER_ARMATURE)}"/>'
                )
                lines.append(_capsule(f"{fname}_proximal", (0, 0, 0), FINGER_TIP, FINGER_RADIUS, FINGER_MASS * 0.6, "0.8 0.8 0.8 1"))
                lines.append(_capsule(f"{fname}_tip", FINGER_TIP, FINGER_TIP_END, FINGER_RADIUS, FINGER_MASS * 0.4, "0.8 0.8 0.8 1"))
                lines.append("</body>")
    lines.extend(["</body>"] * (N_JOINTS + 1))
    return "\n".join(lines)


def _furniture_xml() -> str:
    g = []
    g.append(f'<geom name="floor" type="plane" pos="0 0 {_f(sc.FLOOR_Z)}" size="3 3 0.1" rgba="0.9 0.9 0.9 1" class="env"/>')
    g.append(f'<geom name="mount" type="box" pos="{_v(sc.MOUNT_CENTER)}" size="{_v(sc.MOUNT_HALF)}" rgba="0.3 0.3 0.3 1" class="env"/>')
    g.append(f'<geom name="table" type="box" pos="{_v(sc.TABLE_CENTER)}" size="{_v(sc.TABLE_HALF)}" rgba="0.6 0.45 0.3 1" class="env"/>')
    for i, c in enumerate(sc.LEG_CENTERS):
        g.append(
            f'<geom name="leg_{i + 1}" type="cylinder" pos="{_v(c)}" size="{_f(sc.LEG_RADIUS)} {_f(sc.LEG_HALF_LENGTH)}" '
            f'rgba="0.5 0.4 0.3 1" class="env"/>'
        )
    g.append(f'<geom name="cabinet" type="box" pos="{_v(sc.CABINET_CENTER)}" size="{_v(sc.CABINET_HALF)}" rgba="0.7 0.7 0.6 1" class="env"/>')
    return "\n".join(g)


def _objects_xml(scene: Scene) -> str:
    pos = object_positions(scene)
    shapes = {
        "human": '<geom name="human_geom" type="capsule" fromto="0 0 -0.45 0 0 0.45" size="0.18" rgba="0.9 0.7 0.6 0.6" class="marker"/>'
        '<geom name="human_head" type="sphere" pos="0 0 0.75" size="0.11" rgba="0.9 0.7 0.6 0.6" class="marker"/>',
        "laptop": f'<geom name="laptop_geom" type="box" size="{_v(sc.LAPTOP_HALF)}" rgba="0.1 0.1 0.1 1" class="marker"/>',
        "object1": '<geom name="object1_geom" type="cylinder" pos="0 0 0.06" size="0.04 0.06" rgba="0.2 0.4 0.9 1" class="marker"/>',
        "object2": '<geom name="object2_geom" type="cylinder" pos="0 0 0.06" size="0.04 0.06" rgba="0.9 0.3 0.2 1" class="marker"/>',
    }
    return "\n".join(
        f'<body name="{name}" mocap="true" pos="{_v(pos[name])}">{shapes[name]}</body>' for name in OBJECT_BODIES
    )


def _actuators_xml() -> str:
    a = []
    for k, joint in enumerate(JOINTS):
        ctrl = 'ctrllimited="false"' if joint.continuous else f'ctrllimited="true" ctrlrange="{_f(joint.lower)} {_f(joint.upper)}"'
        a.append(
            f'<position name="act_{k + 1}" joint="{JOINT_NAMES[k]}" kp="{_f(KP[k])}" {ctrl} '
            f'forcelimited="true" forcerange="{_f(-FORCE_LIMIT[k])} {_f(FORCE_LIMIT[k])}"/>'
        )
    for f in FINGER_NAMES:
        a.append(
            f'<position name="act_{f}" joint="{f}_joint" kp="{_f(FINGER_KP)}" ctrllimited="true" '
            f'ctrlrange="{_f(FINGER_LIMITS[0])} {_f(FINGER_LIMITS[1])}"/>'
        )
    return "\n".join(a)


def build_mjcf(scene: Scene = DEFAULT_SCENE) -> str:
    """MJCF XML of the arm and the FERL scene with the objects of ``scene``."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a ferl.world.scene.Scene, got {type(scene).__name__}")
    excludes = "\n".join(f'<exclude body1="{a}" body2="{b}"/>' for a, b in _ADJACENT)
    return f"""<mujoco model={quoteattr("jaco2_j2s7s300_ferl")}>
<compiler angle="radian" autolimits="false" inertiafromgeom="true"/>
<option timestep="{_f(TIMESTEP)}" integrator="implicitfast" gravity="0 0 -9.81"/>
<visual><global offwidth="1280" offheight="960"/></visual>
<default>
  <default class="arm"><geom contype="1" conaffinity="1" condim="3" group="1"/></default>
  <default class="env"><geom contype="2" conaffinity="1" condim="3" group="2"/></default>
  <default class="marker"><geom contype="0" conaffinity="0" group="3" mass="0"/></default>
</default>
<worldbody>
<light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>
{_furniture_xml()}
{_arm_xml()}
{_objects_xml(scene)}
</worldbody>
<contact>
{excludes}
</contact>
<actuator>
{_actuators_xml()}
</actuator>
</mujoco>
"""


def load_model(scene: Scene = DEFAULT_SCENE) -> mujoco.MjModel:
    """Compiled MuJoCo model of :func:`build_mjcf` ``(scene)``."""
    return mujoco.MjModel.from_xml_string(build_mjcf(scene))


@dataclass(frozen=True, eq=False)
class JacoModel:
    """Named access to the compiled model: addresses, poses, objects, FK and collision checks."""

    model: mujoco.MjModel
    qpos_adr: np.ndarray = field(init=False, repr=False)
    """qpos addresses of joint_1..7."""
    dof_adr: np.ndarray = field(init=False, repr=False)
    """qvel/dof addresses of joint_1..7."""
    finger_qpos_adr: np.ndarray = field(init=False, repr=False)
    link_body_ids: np.ndarray = field(init=False, repr=False)
    arm_geom: np.ndarray = field(init=False, repr=False)
    """Mask over geoms: True for geoms of the arm, hand and fingers."""
    furniture_geom_ids: np.ndarray = field(init=False, repr=False)
    table_geom_ids: np.ndarray = field(init=False, repr=False)
    mocap_ids: dict[str, int] = field(init=False, repr=False)
    _scratch: mujoco.MjData = field(init=False, repr=False, compare=False)

    @classmethod
    def create(cls, scene: Scene = DEFAULT_SCENE) -> "JacoModel":
        return cls(load_model(scene))

    def __post_init__(self) -> None:
        m = self.model
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        jids = [name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINT_NAMES]
        fids = [name(mujoco.mjtObj.mjOBJ_JOINT, f"{f}_joint") for f in FINGER_NAMES]
        if min(jids + fids) < 0:
            raise ValueError("model: missing arm or finger joints (not built by ferl.world.mjcf?)")
        arm_body = np.zeros(m.nbody, dtype=bool)
        for b in ARM_BODIES:
            arm_body[name(mujoco.mjtObj.mjOBJ_BODY, b)] = True
        furniture = np.array([name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in FURNITURE])
        table = np.array([name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in TABLE_GEOMS])
        fields = {
            "qpos_adr": m.jnt_qposadr[jids].copy(),
            "dof_adr": m.jnt_dofadr[jids].copy(),
            "finger_qpos_adr": m.jnt_qposadr[fids].copy(),
            "link_body_ids": np.array([name(mujoco.mjtObj.mjOBJ_BODY, b) for b in LINK_NAMES]),
            "arm_geom": arm_body[m.geom_bodyid],
            "furniture_geom_ids": furniture,
            "table_geom_ids": table,
            "mocap_ids": {b: int(m.body_mocapid[name(mujoco.mjtObj.mjOBJ_BODY, b)]) for b in OBJECT_BODIES},
        }
        for k, v in fields.items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "_scratch", mujoco.MjData(m))

    # --- state ---------------------------------------------------------------------------------
    def make_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def set_configuration(self, data: mujoco.MjData, q: np.ndarray, fingers: np.ndarray | float = 0.0,
                          *, hold: bool = True) -> None:
        """Put the arm at ``q`` (7,) and fingers at ``fingers``, at rest; with ``hold`` also command it."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"q: expected shape (7,), got {q.shape}")
        fingers = np.broadcast_to(np.asarray(fingers, dtype=np.float64), (len(FINGER_NAMES),))
        data.qpos[self.qpos_adr] = q
        data.qpos[self.finger_qpos_adr] = fingers
        data.qvel[:] = 0.0
        if hold:
            data.ctrl[:N_JOINTS] = q
            data.ctrl[N_JOINTS:] = fingers

    def configuration(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self.qpos_adr].copy()

    def link_poses(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (7, 3, 3) and origins (7, 3) of bodies link_1..7 (after kinematics)."""
        ids = self.link_body_ids
        return data.xmat[ids].reshape(N_JOINTS, 3, 3).copy(), data.xpos[ids].copy()

    def set_objects(self, data: mujoco.MjData, scene: Scene, *, also_model: bool = False) -> None:
        """Move the mocap object bodies to ``scene``'s objects (and the model defaults if asked)."""
        for body, p in object_positions(scene).items():
            data.mocap_pos[self.mocap_ids[body]] = p
            if also_model:
                self.model.body_pos[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, body)] = p

    # --- kinematics ----------------------------------------------------------------------------
    def mj_fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo FK: link rotations (..., 7, 3, 3) and origins (..., 7, 3) via ``mj_kinematics``."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1] != N_JOINTS:
            raise ValueError(f"q: expected last dimension 7, got shape {q.shape}")
        flat = q.reshape(-1, N_JOINTS)
        rot = np.empty((len(flat), N_JOINTS, 3, 3))
        pos = np.empty((len(flat), N_JOINTS, 3))
        d = self._scratch
        for i, qi in enumerate(flat):
            d.qpos[self.qpos_adr] = qi
            mujoco.mj_kinematics(self.model, d)
            rot[i], pos[i] = self.link_poses(d)
        return rot.reshape(q.shape[:-1] + (N_JOINTS, 3, 3)), pos.reshape(q.shape[:-1] + (N_JOINTS, 3))

    # --- collisions ----------------------------------------------------------------------------
    def _contact_geoms(self, data: mujoco.MjData) -> np.ndarray:
        """(ncon, 2) geom ids of the penetrating contacts in ``data``."""
        n = data.ncon
        if n == 0:
            return np.zeros((0, 2), dtype=int)
        geom = np.asarray(data.contact.geom[:n])
        return geom[np.asarray(data.contact.dist[:n]) < 0.0]

    def self_collision(self, data: mujoco.MjData) -> bool:
        """True when two arm/hand geoms of non-adjacent bodies touch (needs collision detection run)."""
        g = self._contact_geoms(data)
        return bool(np.any(self.arm_geom[g].all(axis=1)))

    def self_collision_pairs(self, data: mujoco.MjData) -> list[tuple[str, str]]:
        """Body names of every self-collision contact."""
        g = self._contact_geoms(data)
        g = g[self.arm_geom[g].all(axis=1)]
        b = self.model.geom_bodyid[g]
        return [(self.model.body(int(i)).name, self.model.body(int(j)).name) for i, j in b]

    def furniture_contacts(self, data: mujoco.MjData) -> set[str]:
        """Names of the furniture geoms (mount, table, legs, cabinet, floor) an arm geom touches."""
        g = self._contact_geoms(data)
        arm = self.arm_geom[g]
        other = np.where(arm[:, 0], g[:, 1], g[:, 0])[arm.any(axis=1) & ~arm.all(axis=1)]
        return {self.model.geom(int(i)).name for i in other if i in self.furniture_geom_ids}

    def table_collision(self, data: mujoco.MjData) -> bool:
        """True when an arm geom touches the table top, its legs or the robot mount."""
        return bool(self.furniture_contacts(data) & set(TABLE_GEOMS))

    def collide(self, q: np.ndarray, fingers: np.ndarray | float = 0.0) -> mujoco.MjData:
        """Scratch data with the arm at ``q`` after kinematics and collision detection."""
        d = self._scratch
        self.set_configuration(d, q, fingers, hold=False)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)
        return d

    def in_self_collision(self, q: np.ndarray) -> np.ndarray:
        """Self-collision flag per configuration of ``q`` (..., 7), fingers open."""
        q = np.asarray(q, dtype=np.float64)
        flat = q.reshape(-1, N_JOINTS)
        out = np.array([self.self_collision(self.collide(qi)) for qi in flat], dtype=bool)
        return out.reshape(q.shape[:-1])
