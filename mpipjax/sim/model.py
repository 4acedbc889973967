"""The simulated walker: MyoLeg26 turned into a transtibial amputee with ``mujoco.MjSpec``.

The anatomical model comes from the installed ``myo-sim`` package (``myo_sim.load_spec("myolegs26")``:
the 26-muscle gait2392-lineage legs plus a passive torso scaffold, 78.1 kg); nothing from it is copied
into this repository. :func:`build_spec` edits it in memory:

* **World frame.** The whole body is turned so that the walker faces world ``+x``; ``+z`` is up and
  the model's right side is world ``-y``. Every sagittal joint (root pitch, hips, knees, ankles, mtp)
  rotates about the lateral axis pointing to the model's right (world ``-y``, OpenSim ``+z``), so
  hip flexion, knee extension and ankle dorsiflexion are positive and a positive root pitch is a
  backward lean of the pelvis and torso. MyoLeg keeps OpenSim's ranges: knee ``[-2.531, 0]``
  (flexion negative), ankle ``[-1.134, 0.349]`` (dorsiflexion positive).
* **Planar root** (``planar=True``): the free joint is replaced by ``root_x`` (slide along ``+x``),
  ``root_z`` (slide along ``+z``) and ``root_pitch`` (hinge about ``-y`` at the pelvis origin). The
  slides carry ``ref`` values so that ``qpos[root_x]``, ``qpos[root_z]`` are the world position of
  the pelvis origin. Hip adduction and rotation are removed; the knee's coupled translations and the
  moving via points of the muscle paths (equality-coupled slide joints) stay, as in MyoLeg.
  ``planar=False`` keeps the free joint and all hip degrees of freedom (the 3D variant).
* **Amputee** (``variant="amputee"``): on the prosthesis side the muscles whose tendons reach a body
  below the knee's shank (found from the tendon paths: gastrocnemius, soleus, tibialis anterior,
  EDL, FDL) are deleted with their via-point bodies and couplings, the talus / calcaneus / toes are
  deleted, the shank becomes ``pros_tibia_r`` (osim-rl: 1.854 kg, the anatomical shank's centre of
  mass, inertia scaled by mass) and a rigid ``pros_foot_r`` (0.426 kg) hangs from the hinge
  ``ankle_angle_r`` at the anatomical ankle. The ankle torque is the osim-rl spring

  .. math:: \\tau = -k\\,(\\theta - \\theta_{ref}) - b\\,\\dot\\theta,

  a MuJoCo position actuator (``kp = k``, ``kv = b``) evaluated at the physics rate, whose
  ``ctrl`` is the offset ``theta_ref`` (the control), ``ctrlrange = offset_bounds``; with a
  ``torque_limit`` (a powered prosthesis' motor) its torque is clipped to ``forcerange =
  [-torque_limit, torque_limit]``, unlimited otherwise. The
  intact variant keeps both anatomical legs.
* **Contacts.** Two spheres per foot (heel and toe, on the heel / metatarsal-head touch sites of
  MyoLeg, bottoms level with theirs) against a floor plane; every other geom (bone meshes, torso
  primitives) is visual only; margins are zero; MyoLeg's mesh contact pairs and its sensors
  (touch and joint-limit-force sensors, which MJX does not support) are deleted. Sphere-sphere
  contacts are filtered out by contype/conaffinity so MJX sees exactly 4 contacts (one per sphere).
  With ``foot_width > 0`` (the 3D model's mediolateral support) each heel and toe contact is a
  capsule across the foot instead, touching the floor at both ends (8 contacts).

Open it in the MuJoCo viewer with::

    python -m mpipjax.sim.view --variant amputee        # or --variant intact, --save model.xml

Physics timestep: 2 ms by default (``ModelConfig.timestep``); the published reflex parameter sets
ran at 1 kHz physics, so walker tuning may want ``timestep=0.001``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import mujoco
import numpy as np

__all__ = [
  "ModelConfig",
  "ModelLayout",
  "build_spec",
  "build_model",
  "layout",
  "initial_state",
  "save_xml",
  "SIDES",
  "PAPER_MUSCLE_GROUPS",
]

SIDES = ("r", "l")

#: The paper's six muscle groups (prosthetic side) mapped to MyoLeg26 actuator name stems.
PAPER_MUSCLE_GROUPS: dict[str, tuple[str, ...]] = {
  "hamstrings": ("hamstrings",),
  "bifemsh": ("bifemsh",),
  "vasti": ("vasti",),
  "rectfem": ("rectfem",),
  "iliopsoas": ("iliopsoas",),
  "glutmax": ("glutmax",),
}

_VARIANTS = ("amputee", "intact")
_ROOT_JOINTS = ("root_x", "root_z", "root_pitch")
# Rotation turning MyoLeg (faces world -y) to face world +x: +90 deg about z.
_FACE_PLUS_X = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
# The lateral (right-pointing) axis in world coordinates once turned: all sagittal hinges use it.
_LATERAL_RIGHT = np.array([0.0, -1.0, 0.0])
# Contact-sphere collision bits: spheres (2) collide with the floor (1) only, never with each other.
_SPHERE_CONTYPE, _SPHERE_CONAFFINITY = 2, 1
_FLOOR_CONTYPE, _FLOOR_CONAFFINITY = 1, 2
_TOUCH_SITE_RADIUS = 0.01  # MyoLeg's heel/toe "btm" sites are spheres of this radius


@dataclass(frozen=True)
class ModelConfig:
  """Static settings of the walker model (each changes the compiled model).

  Attributes:
    variant: ``"amputee"`` (transtibial prosthesis on ``prosthesis_side``) or ``"intact"``.
    prosthesis_side: ``"r"`` or ``"l"``; ignored for the intact variant.
    planar: sagittal-plane model (root x, z, pitch; hip flexion, knee, ankle, mtp) if True,
      3D free root and all hip dofs if False.
    timestep: physics step (s). The published reflex parameter sets ran at 1 kHz.
    ankle_stiffness: prosthesis spring ``k`` (N·m/rad); osim-rl's 225 was set for its 72 kg
      model (``config.WorldConfig.spring_stiffness`` sets another).
    ankle_damping: prosthesis damping ``b`` (N·m·s/rad).
    offset_bounds: ``(lo, hi)`` bounds of the spring offset ``theta_ref`` (rad), the control.
    torque_limit: peak prosthesis torque (N·m), the actuator's ``forcerange``; None: unlimited.
    prosthetic_shank_mass: mass of ``pros_tibia_r`` (kg), osim-rl 1.854.
    prosthetic_foot_mass: mass of ``pros_foot_r`` (kg), osim-rl 0.426.
    contact_radius: radius of the heel/toe contact spheres (m).
    hip_rotation: the 3D model's hip rotation joints (MyoLeg's); False removes them, leaving
      flexion and adduction at each hip, as the paper's 14-degree-of-freedom osim-rl model
      (``gait14dof22musc_pros``) and Song & Geyer's 3D walker have (no muscle of the 13 per leg
      is a hip rotator). Ignored by the planar model, which has neither.
    foot_width: 0 for point-like heel and toe contacts (spheres: the planar model's); > 0 (m)
      makes each a capsule of that length across the foot (its two ends touch: mediolateral
      support for the 3D model; an adult heel is ~0.06-0.07 m wide, the forefoot ~0.09-0.1 m).
    friction: sliding friction coefficient of foot-floor contacts.
    torsional_friction: 0 (the planar model's): point contacts (``condim`` 3) that resist no
      twist about the floor's normal; > 0 (m): ``condim`` 4 with this torsional coefficient, the
      torque a contact resists per newton of normal force. A rigid foot without a subtalar joint
      lands on one end of a capsule (it tilts with the adducted leg), and a single point pivots
      freely: the 3D walker's stance foot spun 0.4 rad a step. A real heel pad resists twist over
      its patch: ``2/3 mu a`` for a uniformly loaded disc of radius ``a`` (0.03 m at mu = 1,
      a = 4.5 cm).
    impratio: MuJoCo's ratio of frictional to normal constraint impedance (``opt.impratio``),
      >= 1. At MuJoCo's default 1 the soft friction of a loaded contact creeps: measured on the
      latest 3D set, loaded heel and toe contact points slide at a median 3.9-6.9 cm/s (p90
      7-17.5) with shear a median 0.12-0.27 of the normal force, and the stance foot pivots at a
      median 0.5-1.4 rad/s; the planar walker's at 1.2-2.7 cm/s. Larger values make friction
      harder (less creep) without stiffening the normal direction; walker sets hold only for the
      value they were tuned on.
    solver_iterations: constraint solver iterations (Newton). Few suffice for 4 sphere
      contacts and keep batched MJX steps uniform.
    ls_iterations: line-search iterations of the solver.
    coupled_armature: armature (kg or kg·m²) of the equality-coupled dofs (knee translations,
      moving via points). MyoLeg's 1e-5 with 1 g via-point bodies and near-rigid couplings is
      too ill-conditioned for MJX's float32 solver: a falling walker diverged from MuJoCo (C,
      float64) after ~0.4 s and spun up; with 1e-3 and ``via_point_mass = 0.01`` the two agree.
    via_point_mass: mass (kg) of MyoLeg's moving via-point bodies (1 g in MyoLeg; 10 bodies,
      +0.09 kg in all at 0.01), inertia scaled with it.
    visual_meshes: keep the bone meshes as visual-only geoms (viewer); False drops them
      (smaller model, faster ``mjx.put_model``; dynamics are identical).
  """

  variant: str = "amputee"
  prosthesis_side: str = "r"
  planar: bool = True
  timestep: float = 0.002
  ankle_stiffness: float = 225.0
  ankle_damping: float = 1.0
  offset_bounds: tuple[float, float] = (-0.2, 0.2)
  torque_limit: float | None = None
  prosthetic_shank_mass: float = 1.854
  prosthetic_foot_mass: float = 0.426
  contact_radius: float = 0.02
  foot_width: float = 0.0
  hip_rotation: bool = True
  friction: float = 1.0
  torsional_friction: float = 0.0
  impratio: float = 1.0
  solver_iterations: int = 8
  ls_iterations: int = 8
  coupled_armature: float = 1e-3
  via_point_mass: float = 0.01
  visual_meshes: bool = True

  def __post_init__(self):
    if self.variant not in _VARIANTS:
      raise ValueError(f"ModelConfig.variant must be one of {_VARIANTS}, got {self.variant!r}")
    if self.prosthesis_side not in SIDES:
      raise ValueError(
        f"ModelConfig.prosthesis_side must be one of {SIDES}, got {self.prosthesis_side!r}"
      )
    if not isinstance(self.planar, bool):
      raise ValueError(f"ModelConfig.planar must be a bool, got {self.planar!r}")
    if not isinstance(self.hip_rotation, bool):
      raise ValueError(f"ModelConfig.hip_rotation must be a bool, got {self.hip_rotation!r}")
    if not (np.isfinite(self.timestep) and 0.0 < self.timestep <= 0.01):
      raise ValueError(
        f"ModelConfig.timestep must be a finite number in (0, 0.01] s, got {self.timestep!r}"
      )
    for name in ("ankle_stiffness", "ankle_damping"):
      v = getattr(self, name)
      if not (np.isfinite(v) and v >= 0.0):
        raise ValueError(f"ModelConfig.{name} must be a finite number >= 0, got {v!r}")
    ob = self.offset_bounds
    if (
      not isinstance(ob, (tuple, list))
      or len(ob) != 2
      or not all(np.isfinite(x) for x in ob)
      or not ob[0] < ob[1]
      or not (-1.134 <= ob[0] and ob[1] <= 0.349)
    ):
      raise ValueError(
        "ModelConfig.offset_bounds must be a pair (lo, hi) of finite angles with lo < hi "
        f"inside the ankle range [-1.134, 0.349] rad, got {ob!r}"
      )
    tl = self.torque_limit
    if tl is not None and not (
      isinstance(tl, (int, float, np.number)) and np.isfinite(tl) and tl > 0.0
    ):
      raise ValueError(f"ModelConfig.torque_limit must be None or a finite number > 0, got {tl!r}")
    for name in ("prosthetic_shank_mass", "prosthetic_foot_mass", "contact_radius", "friction"):
      v = getattr(self, name)
      if not (np.isfinite(v) and v > 0.0):
        raise ValueError(f"ModelConfig.{name} must be a finite number > 0, got {v!r}")
    if self.contact_radius > 0.05:
      raise ValueError(f"ModelConfig.contact_radius must be <= 0.05 m, got {self.contact_radius!r}")
    if not (np.isfinite(self.foot_width) and 0.0 <= self.foot_width <= 0.15):
      raise ValueError(f"ModelConfig.foot_width must be in [0, 0.15] m, got {self.foot_width!r}")
    if not (np.isfinite(self.torsional_friction) and 0.0 <= self.torsional_friction <= 0.1):
      raise ValueError(
        f"ModelConfig.torsional_friction must be in [0, 0.1] m, got {self.torsional_friction!r}"
      )
    if not (isinstance(self.impratio, (int, float)) and 1.0 <= self.impratio <= 100.0):
      raise ValueError(f"ModelConfig.impratio must be a number in [1, 100], got {self.impratio!r}")
    for name in ("coupled_armature", "via_point_mass"):
      v = getattr(self, name)
      if not (np.isfinite(v) and 0.0 < v <= 0.1):
        raise ValueError(f"ModelConfig.{name} must be a finite number in (0, 0.1], got {v!r}")
    for name in ("solver_iterations", "ls_iterations"):
      v = getattr(self, name)
      if not (isinstance(v, int) and v >= 1):
        raise ValueError(f"ModelConfig.{name} must be an int >= 1, got {v!r}")
    if not isinstance(self.visual_meshes, bool):
      raise ValueError(f"ModelConfig.visual_meshes must be a bool, got {self.visual_meshes!r}")

  @property
  def amputee(self) -> bool:
    """True for the amputee variant."""
    return self.variant == "amputee"


class ModelLayout(NamedTuple):
  """Integer indices into a compiled walker model (all ``int`` or tuples of ``int``).

  Per-side tuples are ordered ``(r, l)`` as :data:`SIDES`. ``-1`` marks "absent".

  Attributes:
    root_x_qpos, root_z_qpos, root_pitch_qpos: qpos addresses of the planar root (for the 3D
      variant: the free joint's x and z position; pitch ``-1``, use body orientations).
    root_x_dof, root_z_dof, root_pitch_dof: qvel addresses of the same (3D: x, z linear
      velocity of the free joint; pitch ``-1``).
    hip_qpos, knee_qpos, ankle_qpos, mtp_qpos: qpos address of hip flexion, knee angle, ankle
      angle, mtp angle per side (mtp ``-1`` on the prosthetic side).
    hip_dof, knee_dof, ankle_dof, mtp_dof: the matching qvel addresses.
    hip_jnt, knee_jnt, ankle_jnt: joint ids per side.
    pelvis_body, torso_body: body ids.
    femur_body, tibia_body, foot_body, toes_body: per side; on the prosthetic side
      ``tibia_body`` is ``pros_tibia_r``, ``foot_body`` is ``pros_foot_r``, ``toes_body`` -1;
      on an anatomical side ``foot_body`` is ``calcn``.
    talus_body: per side (``-1`` on the prosthetic side).
    heel_geom, toe_geom: contact sphere geom ids per side.
    muscle_ids: per side, actuator ids of the muscles of that leg (model order).
    muscle_names: per side, their names.
    group_ids: per side, a tuple over :data:`PAPER_MUSCLE_GROUPS` of actuator-id tuples.
    prosthesis_actuator: actuator id of the ankle spring (``-1`` for the intact variant).
    prosthesis_side: index into :data:`SIDES` of the prosthetic side (``-1`` intact).
    total_mass: total model mass (kg).
    nu: number of actuators; ``muscle_ctrl`` gives the ctrl indices of all muscles.
    muscle_ctrl: actuator ids of all muscles in model order (the human controller's output
      order: ``ctrl[muscle_ctrl] = excitations``).
  """

  root_x_qpos: int
  root_z_qpos: int
  root_pitch_qpos: int
  root_x_dof: int
  root_z_dof: int
  root_pitch_dof: int
  hip_qpos: tuple[int, int]
  knee_qpos: tuple[int, int]
  ankle_qpos: tuple[int, int]
  mtp_qpos: tuple[int, int]
  hip_dof: tuple[int, int]
  knee_dof: tuple[int, int]
  ankle_dof: tuple[int, int]
  mtp_dof: tuple[int, int]
  hip_jnt: tuple[int, int]
  knee_jnt: tuple[int, int]
  ankle_jnt: tuple[int, int]
  pelvis_body: int
  torso_body: int
  femur_body: tuple[int, int]
  tibia_body: tuple[int, int]
  talus_body: tuple[int, int]
  foot_body: tuple[int, int]
  toes_body: tuple[int, int]
  heel_geom: tuple[int, int]
  toe_geom: tuple[int, int]
  muscle_ids: tuple[tuple[int, ...], tuple[int, ...]]
  muscle_names: tuple[tuple[str, ...], tuple[str, ...]]
  group_ids: tuple[tuple[tuple[int, ...], ...], tuple[tuple[int, ...], ...]]
  prosthesis_actuator: int
  prosthesis_side: int
  total_mass: float
  nu: int
  muscle_ctrl: tuple[int, ...]


# --------------------------------------------------------------------------------------------
# building


def _subtree_names(body) -> set[str]:
  names = {body.name}
  for child in body.bodies:
    names |= _subtree_names(child)
  return names


EMPTY_PREFIX = "empty prefix"  # MuJoCo: "Attaching a spec with an empty prefix may prevent ..."


@contextlib.contextmanager
def quiet_empty_prefix():
  """Silence MuJoCo's "Attaching a spec with an empty prefix ..." while the MyoLeg model is
  loaded and compiled: harmless here (:func:`save_xml` names the nested defaults it warns
  about), and printed twice per model, by the C library on file descriptor 2 and as a Python
  warning. Only lines naming it are dropped; anything else written to fd 2 is passed on."""
  sys.stderr.flush()
  saved = os.dup(2)
  with tempfile.TemporaryFile() as tmp:
    os.dup2(tmp.fileno(), 2)
    try:
      with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=f".*{EMPTY_PREFIX}.*")
        yield
    finally:
      os.dup2(saved, 2)
      os.close(saved)
      tmp.seek(0)
      text = tmp.read().decode(errors="replace")
      kept = [ln for ln in text.splitlines() if ln.strip() and EMPTY_PREFIX not in ln]
      if kept:
        sys.stderr.write("\n".join(kept) + "\n")


def _load_myolegs26() -> mujoco.MjSpec:
  """The installed MyoLeg26 (legs + passive torso) as an editable spec."""
  import myo_sim  # imported here so that importing mpipjax.sim needs no model files

  with quiet_empty_prefix():
    return myo_sim.load_spec("myolegs26")


def _tendon_bodies(spec: mujoco.MjSpec) -> dict[str, set[str]]:
  """Tendon name -> names of the bodies its path sites sit on."""
  site_body = {s.name: s.parent.name for s in spec.sites}
  xml_paths: dict[str, set[str]] = {}
  for tendon in spec.tendons:
    bodies = set()
    for wrap in tendon.path:
      target = wrap.target
      name = getattr(target, "name", None)
      if name in site_body:
        bodies.add(site_body[name])
    xml_paths[tendon.name] = bodies
  return xml_paths


def _delete_tendon_muscles(spec: mujoco.MjSpec, removed_bodies: set[str]) -> list[str]:
  """Delete the muscles (and tendons) whose path reaches a body in ``removed_bodies``.

  Also deletes their moving via-point bodies (bodies named after the tendon that carry only
  equality-coupled slide joints) and those couplings. Returns the deleted actuator names.
  """
  tb = _tendon_bodies(spec)
  doomed_tendons = {t for t, bodies in tb.items() if bodies & removed_bodies}
  deleted = []
  for act in list(spec.actuators):
    if act.target in doomed_tendons:
      deleted.append(act.name)
      spec.delete(act)
  # via-point bodies of the doomed tendons, e.g. "gastroc_r_med_gas_r-P2"
  via_bodies = set()
  for t in doomed_tendons:
    for b in tb[t]:
      if b.startswith(t.replace("_tendon", "")) and "-P" in b:
        via_bodies.add(b)
  via_joints = set()
  for b in via_bodies:
    via_joints |= {j.name for j in spec.body(b).joints}
  for eq in list(spec.equalities):
    if eq.name1 in via_joints or eq.name2 in via_joints:
      spec.delete(eq)
  for b in via_bodies:
    spec.delete(spec.body(b))
  doomed_sites = set()
  for tendon in list(spec.tendons):
    if tendon.name in doomed_tendons:
      for wrap in tendon.path:
        name = getattr(wrap.target, "name", None)
        if name:
          doomed_sites.add(name)
      spec.delete(tendon)
  for site in list(spec.sites):
    if site.name in doomed_sites:
      spec.delete(site)
  return deleted


def _touch_points(spec: mujoco.MjSpec, side: str) -> tuple[np.ndarray, np.ndarray]:
  """Heel and toe touch-site centres of one anatomical foot in the calcaneus frame."""
  heel = np.array(spec.site(f"{side}_heel_btm").pos, dtype=float)
  toe = np.array(spec.site(f"{side}_toe_btm").pos, dtype=float)
  return heel, toe


# The 3D walking world's contact and joint settings (the frontal tuning stages walk them; a
# committed 3D walker set records them): capsule heel and toe contacts 8 cm across the foot,
# torsional friction of a heel pad, no hip rotation.
WALKING_3D: dict[str, Any] = dict(
  planar=False, hip_rotation=False, foot_width=0.08, torsional_friction=0.03
)


def _add_sphere(body, name: str, site_pos: np.ndarray, config: ModelConfig, rgba) -> None:
  # Foot frames have +y up at zero ankle angle: lift the centre so the sphere's bottom is level
  # with the bottom of MyoLeg's touch site.
  pos = np.asarray(site_pos, float) + np.array(
    [0.0, config.contact_radius - _TOUCH_SITE_RADIUS, 0.0]
  )
  g = body.add_geom()
  g.name = name
  if config.foot_width > 0.0:  # a capsule across the foot (its axis: the foot frame's lateral z)
    g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
    g.size = [config.contact_radius, 0.5 * config.foot_width, 0.0]
  else:
    g.type = mujoco.mjtGeom.mjGEOM_SPHERE
    g.size = [config.contact_radius, 0.0, 0.0]
  g.pos = pos
  g.contype = _SPHERE_CONTYPE
  g.conaffinity = _SPHERE_CONAFFINITY
  # condim and friction combine as the max of foot and floor: the foot geoms set the torsion.
  g.condim = 4 if config.torsional_friction > 0.0 else 3
  g.friction = [config.friction, config.torsional_friction or 0.005, 0.0001]
  g.margin = 0.0
  g.gap = 0.0
  g.mass = 0.0  # massless: body inertias are set explicitly
  g.density = 0.0
  g.rgba = rgba
  g.group = 2


def _make_prosthesis(spec: mujoco.MjSpec, config: ModelConfig, side: str) -> None:
  """Replace the shank and foot of ``side`` by the prosthetic shank + spring-ankle foot."""
  tibia = spec.body(f"tibia_{side}")
  talus = spec.body(f"talus_{side}")
  calcn = spec.body(f"calcn_{side}")
  ankle = spec.joint(f"ankle_angle_{side}")
  ankle_pos = np.array(talus.pos, float)
  ankle_range = np.array(ankle.range, float)
  calcn_pos = np.array(calcn.pos, float)  # calcaneus origin in the talus (= ankle) frame
  heel_site, toe_site = _touch_points(spec, side)
  heel_site = heel_site + calcn_pos
  toe_site = toe_site + calcn_pos

  removed = _subtree_names(talus)
  deleted = _delete_tendon_muscles(spec, removed)
  # Any tendon still reaching the removed bodies would make compilation fail.
  assert not any(b & removed for b in _tendon_bodies(spec).values()), deleted
  spec.delete(talus)

  # Shank -> prosthetic shank (socket + pylon): same centre of mass, inertia scaled by mass.
  scale = config.prosthetic_shank_mass / float(tibia.mass)
  tibia.name = f"pros_tibia_{side}"
  tibia.mass = config.prosthetic_shank_mass
  tibia.inertia = np.array(tibia.inertia, float) * scale
  for g in list(tibia.geoms):
    if g.type == mujoco.mjtGeom.mjGEOM_MESH:
      spec.delete(g)
  for fromto, radius, rgba in (
    ((0.0, -0.02, 0.0, 0.0, -0.20, 0.0), 0.045, [0.85, 0.75, 0.6, 1.0]),  # residual limb, socket
    ((0.0, -0.20, 0.0, *ankle_pos), 0.015, [0.4, 0.4, 0.45, 1.0]),  # pylon
  ):
    g = tibia.add_geom()
    g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
    g.fromto = fromto
    g.size = [radius, 0.0, 0.0]
    g.contype = g.conaffinity = 0
    g.margin = 0.0
    g.mass = 0.0
    g.density = 0.0
    g.rgba = rgba
    g.group = 1

  foot = tibia.add_body()
  foot.name = f"pros_foot_{side}"
  foot.pos = ankle_pos
  # Rigid foot spanning heel to toe sphere: COM between them, box inertia.
  length = float(toe_site[0] - heel_site[0]) + 2 * config.contact_radius
  height, width = 0.05, 0.09
  m = config.prosthetic_foot_mass
  foot.mass = m
  foot.ipos = [
    0.5 * (heel_site[0] + toe_site[0]),
    0.5 * (heel_site[1] + toe_site[1]) + 0.01,
    heel_site[2],
  ]
  foot.inertia = [
    m / 12.0 * (height**2 + width**2),
    m / 12.0 * (length**2 + width**2),
    m / 12.0 * (length**2 + height**2),
  ]
  foot.explicitinertial = True
  j = foot.add_joint()
  j.name = f"ankle_angle_{side}"
  j.type = mujoco.mjtJoint.mjJNT_HINGE
  j.axis = [0.0, 0.0, 1.0]
  j.range = ankle_range
  j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
  j.damping = [0.0, 0.0, 0.0]  # all damping is the actuator's kv
  j.armature = 1e-4
  vis = foot.add_geom()
  vis.type = mujoco.mjtGeom.mjGEOM_BOX
  vis.pos = [foot.ipos[0], foot.ipos[1], foot.ipos[2]]
  vis.size = [0.5 * length, 0.5 * height, 0.5 * width]
  vis.contype = vis.conaffinity = 0
  vis.margin = 0.0
  vis.mass = 0.0
  vis.density = 0.0
  vis.rgba = [0.3, 0.3, 0.35, 1.0]
  vis.group = 1
  _add_sphere(foot, f"heel_{side}", heel_site, config, [0.9, 0.2, 0.2, 0.6])
  _add_sphere(foot, f"toe_{side}", toe_site, config, [0.2, 0.2, 0.9, 0.6])

  act = spec.add_actuator()
  act.name = f"prosthesis_ankle_{side}"
  act.trntype = mujoco.mjtTrn.mjTRN_JOINT
  act.target = j.name
  act.set_to_position(kp=config.ankle_stiffness, kv=config.ankle_damping)
  act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
  act.ctrlrange = list(config.offset_bounds)
  if config.torque_limit is None:
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_FALSE
  else:
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-float(config.torque_limit), float(config.torque_limit)]


def build_spec(config: ModelConfig = ModelConfig()) -> mujoco.MjSpec:
  """Build the walker as an editable ``MjSpec`` (see the module docstring for what it does).

  Args:
    config: model settings.

  Returns:
    An uncompiled spec; add elements to it (e.g. a continuation spring) and ``compile()``.
  """
  if not isinstance(config, ModelConfig):
    raise ValueError(f"config must be a ModelConfig, got {type(config).__name__}")
  spec = _load_myolegs26()
  spec.modelname = f"mpipjax_{config.variant}{'_planar' if config.planar else '_3d'}"

  # Things MJX cannot take or we do not want: sensors, mesh contact pairs, excludes, keyframes.
  for coll in (spec.sensors, spec.pairs, spec.excludes, spec.keys):
    for el in list(coll):
      spec.delete(el)

  # Scene: drop MyoSuite's scene geoms (floor mesh/plane, pedestal) and add a plain floor.
  for g in list(spec.worldbody.geoms):
    spec.delete(g)
  tex = spec.add_texture()
  tex.name = "mpip_grid"
  tex.type = mujoco.mjtTexture.mjTEXTURE_2D
  tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
  tex.rgb1 = [0.25, 0.3, 0.35]
  tex.rgb2 = [0.35, 0.4, 0.45]
  tex.width = tex.height = 256
  mat = spec.add_material()
  mat.name = "mpip_floor"
  mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "mpip_grid"
  mat.texrepeat = [8, 8]
  floor = spec.worldbody.add_geom()
  floor.name = "floor"
  floor.type = mujoco.mjtGeom.mjGEOM_PLANE
  floor.size = [0.0, 0.0, 0.05]  # infinite plane
  floor.material = "mpip_floor"
  floor.contype = _FLOOR_CONTYPE
  floor.conaffinity = _FLOOR_CONAFFINITY
  floor.condim = 3
  floor.friction = [config.friction, 0.005, 0.0001]
  floor.margin = 0.0

  # Every body geom is visual only, zero margin.
  for g in list(spec.geoms):
    if g.name == "floor":
      continue
    if g.type == mujoco.mjtGeom.mjGEOM_MESH and not config.visual_meshes:
      spec.delete(g)
      continue
    g.contype = 0
    g.conaffinity = 0
    g.margin = 0.0
    g.gap = 0.0

  pros = config.prosthesis_side if config.amputee else None
  for side in SIDES:
    if side == pros:
      _make_prosthesis(spec, config, side)
    else:
      heel, toe = _touch_points(spec, side)
      calcn = spec.body(f"calcn_{side}")
      _add_sphere(calcn, f"heel_{side}", heel, config, [0.9, 0.2, 0.2, 0.6])
      _add_sphere(calcn, f"toe_{side}", toe, config, [0.2, 0.2, 0.9, 0.6])
    if config.planar:
      for dof in ("hip_adduction", "hip_rotation"):
        spec.delete(spec.joint(f"{dof}_{side}"))
    elif not config.hip_rotation:
      spec.delete(spec.joint(f"hip_rotation_{side}"))

  # Conditioning for float32 MJX (see ModelConfig.coupled_armature).
  for eq in spec.equalities:
    if eq.type == mujoco.mjtEq.mjEQ_JOINT:
      spec.joint(eq.name1).armature = config.coupled_armature
  for body in spec.bodies:
    if "-P" in body.name and 0.0 < body.mass <= 0.0011:
      scale = config.via_point_mass / body.mass
      body.mass = config.via_point_mass
      body.inertia = np.array(body.inertia, float) * scale

  # Root: face +x; planar slides/hinge or the free joint.
  root = spec.body("Full Body")
  root_pos = np.array(root.pos, float)
  root.quat = _FACE_PLUS_X
  for j in list(root.joints):
    spec.delete(j)
  if config.planar:
    for name, jtype, axis, ref in (
      ("root_x", mujoco.mjtJoint.mjJNT_SLIDE, [1.0, 0.0, 0.0], root_pos[0]),
      ("root_z", mujoco.mjtJoint.mjJNT_SLIDE, [0.0, 0.0, 1.0], root_pos[2]),
      ("root_pitch", mujoco.mjtJoint.mjJNT_HINGE, list(_LATERAL_RIGHT), 0.0),
    ):
      j = root.add_joint()
      j.name = name
      j.type = jtype
      # joint axes are in the body frame: undo the body's +90 deg turn about z
      j.axis = _rotate_inv(_FACE_PLUS_X, np.array(axis))
      j.pos = [0.0, 0.0, 0.0]  # the pelvis origin coincides with the root body's
      j.ref = ref
      j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
      j.damping = [0.0, 0.0, 0.0]
      j.armature = 0.0
  else:
    fj = root.add_freejoint()
    fj.name = "root"

  opt = spec.option
  opt.timestep = config.timestep
  opt.iterations = config.solver_iterations
  opt.ls_iterations = config.ls_iterations
  opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
  opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
  opt.impratio = float(config.impratio)
  return spec


def _rotate_inv(quat: np.ndarray, v: np.ndarray) -> list[float]:
  out = np.zeros(3)
  qinv = np.array([quat[0], -quat[1], -quat[2], -quat[3]])
  mujoco.mju_rotVecQuat(out, v, qinv)
  out[np.abs(out) < 1e-12] = 0.0
  return list(out)


def build_model(config: ModelConfig = ModelConfig()) -> mujoco.MjModel:
  """Compile :func:`build_spec` (``config``) into an ``MjModel``."""
  spec = build_spec(config)
  with quiet_empty_prefix():
    return spec.compile()


def save_xml(config: ModelConfig, path: str) -> str:
  """Write the model as MJCF (``spec.to_xml()``) to ``path`` and return the XML text.

  Mesh files are referenced by absolute path into the installed ``myo_sim`` package.
  """
  spec = build_spec(config)
  with quiet_empty_prefix():
    spec.compile()
    xml = _name_nested_defaults(spec.to_xml())
  with open(path, "w") as f:
    f.write(xml)
  return xml


def _name_nested_defaults(xml: str) -> str:
  """Give the attached legs' unnamed default class a name, so that the XML reloads.

  ``MjSpec.attach`` with an empty prefix leaves a nested ``<default>`` without ``class``, which
  MJCF rejects. The outermost ``<default>`` stays unnamed (it is ``main``).
  """
  head, sep, rest = xml.partition("<default>")
  n = 0

  def fix(text: str) -> str:
    nonlocal n
    while "<default>" in text:
      n += 1
      text = text.replace("<default>", f'<default class="mpip_unnamed_{n}">', 1)
    return text

  return head + sep + fix(rest)


# --------------------------------------------------------------------------------------------
# indices


def _id(model: mujoco.MjModel, objtype, name: str) -> int:
  return int(mujoco.mj_name2id(model, objtype, name))


def layout(model: mujoco.MjModel, config: ModelConfig = ModelConfig()) -> ModelLayout:
  """Indices the controllers and sensors need (see :class:`ModelLayout`).

  Args:
    model: a model built by :func:`build_model` with ``config``.
    config: its configuration.

  Raises:
    ValueError: if ``model`` does not match ``config`` (a missing element).
  """
  J, B, G, A = (
    mujoco.mjtObj.mjOBJ_JOINT,
    mujoco.mjtObj.mjOBJ_BODY,
    mujoco.mjtObj.mjOBJ_GEOM,
    mujoco.mjtObj.mjOBJ_ACTUATOR,
  )

  def need(objtype, name):
    i = _id(model, objtype, name)
    if i < 0:
      raise ValueError(
        f"model has no {mujoco.mju_type2Str(objtype)} {name!r}: was it built with {config}?"
      )
    return i

  def opt_id(objtype, name):
    return _id(model, objtype, name)

  pros = config.prosthesis_side if config.amputee else None
  if config.planar:
    jx, jz, jp = (need(J, n) for n in _ROOT_JOINTS)
    root = (
      int(model.jnt_qposadr[jx]),
      int(model.jnt_qposadr[jz]),
      int(model.jnt_qposadr[jp]),
      int(model.jnt_dofadr[jx]),
      int(model.jnt_dofadr[jz]),
      int(model.jnt_dofadr[jp]),
    )
  else:
    jr = need(J, "root")
    q0, d0 = int(model.jnt_qposadr[jr]), int(model.jnt_dofadr[jr])
    root = (q0, q0 + 2, -1, d0, d0 + 2, -1)

  per: dict[str, list] = {
    k: []
    for k in (
      "hip_qpos",
      "knee_qpos",
      "ankle_qpos",
      "mtp_qpos",
      "hip_dof",
      "knee_dof",
      "ankle_dof",
      "mtp_dof",
      "hip_jnt",
      "knee_jnt",
      "ankle_jnt",
      "femur_body",
      "tibia_body",
      "talus_body",
      "foot_body",
      "toes_body",
      "heel_geom",
      "toe_geom",
      "muscle_ids",
      "muscle_names",
      "group_ids",
    )
  }
  muscles_all = [
    i for i in range(model.nu) if model.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_MUSCLE
  ]
  for side in SIDES:
    jh, jk, ja = (need(J, f"{n}_{side}") for n in ("hip_flexion", "knee_angle", "ankle_angle"))
    jm = opt_id(J, f"mtp_angle_{side}")
    for key, j in (("hip", jh), ("knee", jk), ("ankle", ja), ("mtp", jm)):
      per[f"{key}_qpos"].append(int(model.jnt_qposadr[j]) if j >= 0 else -1)
      per[f"{key}_dof"].append(int(model.jnt_dofadr[j]) if j >= 0 else -1)
    per["hip_jnt"].append(jh)
    per["knee_jnt"].append(jk)
    per["ankle_jnt"].append(ja)
    per["femur_body"].append(need(B, f"femur_{side}"))
    if side == pros:
      per["tibia_body"].append(need(B, f"pros_tibia_{side}"))
      per["talus_body"].append(-1)
      per["foot_body"].append(need(B, f"pros_foot_{side}"))
      per["toes_body"].append(-1)
    else:
      per["tibia_body"].append(need(B, f"tibia_{side}"))
      per["talus_body"].append(need(B, f"talus_{side}"))
      per["foot_body"].append(need(B, f"calcn_{side}"))
      per["toes_body"].append(opt_id(B, f"toes_{side}"))
    per["heel_geom"].append(need(G, f"heel_{side}"))
    per["toe_geom"].append(need(G, f"toe_{side}"))
    ids = tuple(i for i in muscles_all if model.actuator(i).name.endswith(f"_{side}"))
    per["muscle_ids"].append(ids)
    per["muscle_names"].append(tuple(model.actuator(i).name for i in ids))
    groups = []
    for stems in PAPER_MUSCLE_GROUPS.values():
      groups.append(tuple(need(A, f"{s}_{side}") for s in stems))
    per["group_ids"].append(tuple(groups))

  pa = need(A, f"prosthesis_ankle_{pros}") if pros else -1
  return ModelLayout(
    *root,
    **cast(dict[str, Any], {k: tuple(v) for k, v in per.items()}),  # the per-side fields
    pelvis_body=need(B, "pelvis"),
    torso_body=need(B, "torso"),
    prosthesis_actuator=pa,
    prosthesis_side=SIDES.index(pros) if pros else -1,
    total_mass=float(np.sum(model.body_mass)),
    nu=int(model.nu),
    muscle_ctrl=tuple(muscles_all),
  )


# --------------------------------------------------------------------------------------------
# initial state


def initial_state(
  model: mujoco.MjModel,
  config: ModelConfig = ModelConfig(),
  joints: Mapping[str, float] | None = None,
  velocities: Mapping[str, float] | None = None,
  forward_speed: float = 0.0,
  ground_clearance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
  """A standing / walking-ready ``(qpos, qvel)``, with the lowest foot sphere on the floor.

  Starts from ``qpos0`` (upright, straight legs), applies ``joints`` (joint name -> angle in
  rad or slide position in m; e.g. ``{"hip_flexion_r": 0.3, "knee_angle_l": -0.2}``), solves the
  knee's coupled translations and moving via points for consistency with the equality
  constraints, and then (unless ``root_z`` is given) sets the pelvis height so that the
  lowest contact sphere just touches the floor plus ``ground_clearance``.

  Args:
    model: a model from :func:`build_model`.
    config: its configuration.
    joints: joint-position overrides by joint name (the 3D model's free root takes
      ``root_pitch`` too: its orientation turned about the lateral axis, as the planar hinge).
    velocities: joint-velocity overrides by joint name (rad/s or m/s).
    forward_speed: initial ``root_x`` velocity (m/s) if ``root_x`` is not in ``velocities``.
    ground_clearance: gap between the lowest sphere and the floor (m), >= 0.

  Returns:
    ``(qpos, qvel)`` NumPy arrays of shapes ``(nq,)``, ``(nv,)``.

  Raises:
    ValueError: on an unknown joint name or a non-finite value.
  """
  joints = dict(joints or {})
  velocities = dict(velocities or {})
  if not (np.isfinite(ground_clearance) and ground_clearance >= 0):
    raise ValueError(f"ground_clearance must be a finite number >= 0, got {ground_clearance!r}")
  qpos = np.array(model.qpos0, dtype=float)
  qvel = np.zeros(model.nv)
  free = model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
  if free and "root_pitch" in joints:  # the 3D model: pitch the free root's orientation
    pitch = joints.pop("root_pitch")
    if not np.isfinite(pitch):
      raise ValueError(f"joints: value of 'root_pitch' must be finite, got {pitch!r}")
    turn = np.zeros(4)  # about the lateral axis (world -y), as the planar root_pitch hinge
    mujoco.mju_axisAngle2Quat(turn, np.array([0.0, -1.0, 0.0]), float(pitch))
    a = model.jnt_qposadr[0] + 3
    mujoco.mju_mulQuat(qpos[a : a + 4], turn, np.array(model.qpos0[a : a + 4]))
  for arg, mapping in (("joints", joints), ("velocities", velocities)):
    for name, value in mapping.items():
      j = _id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
      if j < 0:
        names = [model.joint(i).name for i in range(model.njnt)]
        raise ValueError(f"{arg}: unknown joint {name!r}; joints are {names}")
      if model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL):
        raise ValueError(f"{arg}: joint {name!r} is not a hinge or slide joint")
      if not np.isfinite(value):
        raise ValueError(f"{arg}: value of {name!r} must be finite, got {value!r}")
      if arg == "joints":
        qpos[model.jnt_qposadr[j]] = value
      else:
        qvel[model.jnt_dofadr[j]] = value
  if "root_x" not in velocities:
    lay = layout(model, config)
    qvel[lay.root_x_dof] = forward_speed

  # Coupled dofs (knee translations, moving via points): qpos[j1] = poly(qpos[j2] - qpos0[j2]).
  for e in range(model.neq):
    if model.eq_type[e] != mujoco.mjtEq.mjEQ_JOINT or model.eq_obj2id[e] < 0:
      continue
    j1, j2 = model.eq_obj1id[e], model.eq_obj2id[e]
    a1, a2 = model.jnt_qposadr[j1], model.jnt_qposadr[j2]
    d1, d2 = model.jnt_dofadr[j1], model.jnt_dofadr[j2]
    c = model.eq_data[e, :5]
    x = qpos[a2] - model.qpos0[a2]
    qpos[a1] = model.qpos0[a1] + c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3 + c[4] * x**4
    qvel[d1] = (c[1] + 2 * c[2] * x + 3 * c[3] * x**2 + 4 * c[4] * x**3) * qvel[d2]

  if "root_z" not in joints:
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    lay = layout(model, config)
    geoms = list(lay.heel_geom) + list(lay.toe_geom)
    lowest = min(data.geom_xpos[g][2] - model.geom_size[g][0] for g in geoms)
    zq = lay.root_z_qpos
    qpos[zq] += ground_clearance - lowest
  return qpos, qvel


def _replace(config: ModelConfig, **kw) -> ModelConfig:
  return dataclasses.replace(config, **kw)
