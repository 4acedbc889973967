"""Named sensor channels of the walker, as pure JAX functions of one simulator state.

Every channel is a scalar in SI units. Directions: world ``+x`` forward, ``+z`` up, the model's
right is world ``-y``; "sagittal" angles and moments are about the right-pointing lateral axis
(world ``-y``), the axis of every sagittal joint (see :mod:`mpipjax.sim.model`), so they are
positive in the direction of hip flexion / knee extension / ankle dorsiflexion.

Observed (what the device and the paper's smart shoes measure):

* ``heel_force_{r,l}``, ``toe_force_{r,l}`` (N): normal contact force of the heel / toe sphere,
  ``>= 0``.
* ``thigh_angle_{r,l}`` (rad): sagittal angle of the femur from the downward vertical, positive
  with the knee ahead of the hip (= root pitch + hip flexion in the planar model).
* ``thigh_velocity_{r,l}`` (rad/s): its rate, the femur's world angular velocity about the
  lateral axis.
* ``prosthesis_ankle_angle`` (rad), ``prosthesis_ankle_velocity`` (rad/s): the prosthetic ankle
  hinge (dorsiflexion positive). For the intact model: the anatomical ankle of
  ``config.prosthesis_side``.

Control: ``prosthesis_offset`` (rad): the commanded spring offset ``theta_ref`` (``ctrl``); 0 for
the intact model.

Latent (no device measures them):

* ``knee_reaction_vertical_{s}`` (N): the **intersegmental** knee force, i.e. the total force the
  thigh side exerts on the shank subtree (``cfrc_int`` of the shank after
  ``rne_postconstraint``), which is what inverse dynamics from GRF and kinematics estimates.
  Reported compressive-positive: ``-F_z``. Quiet standing on both legs: the weight above that
  knee's shank. This is the quantity the metrics' "vertical knee impulse" integrates.
* ``knee_reaction_ap_{s}`` (N): its world ``x`` component (``+``: the thigh pushes the shank forward).
* ``knee_reaction_axial_{s}`` (N): its component along the shank's long axis, compressive positive.
* ``knee_contact_vertical_{s}``, ``knee_contact_axial_{s}`` (N): the **bone-on-bone** estimate,
  ``F_contact = F_intersegmental - sum_m T_m u_m`` where ``T_m >= 0`` is the tension of muscle
  ``m`` crossing the knee and ``u_m`` the unit vector from its first attachment on the shank side
  toward the previous path point (the muscles pull the shank toward the thigh, so the contact
  carries the intersegmental compression plus the muscle pull). Compressive positive.
* ``knee_moment_{s}`` (N·m): sagittal moment of the thigh side on the shank about the knee joint
  anchor (the net muscle + passive + limit moment; ``+``: extending).
* ``ankle_torque_{s}`` (N·m): net actuator torque at the ankle hinge (``qfrc_actuator``: the
  muscles, or on the prosthetic side the spring), dorsiflexing positive.
* ``prosthesis_torque`` (N·m): the spring torque ``-k (theta - theta_ref) - b thetadot``
  (``actuator_force``); 0 for the intact model.
* ``grf_x_{s}``, ``grf_z_{s}`` (N): ground reaction force on each foot (sum of its spheres).
* ``cop_x_{s}`` (m): world ``x`` of the foot's centre of pressure (normal-force-weighted contact
  points); with no load the midpoint between its heel and toe spheres.
* ``force_<muscle>`` (N): each muscle's tension ``-actuator_force`` (``>= 0`` pulling; MuJoCo
  muscles report negative force).
* ``group_<name>_{s}`` (N): the paper's six groups (hamstrings, biceps femoris short head, vasti,
  rectus femoris, iliopsoas, gluteus maximus), summed tensions, both sides.
* ``pelvis_x`` (m), ``pelvis_z`` (m), ``pelvis_vx`` (m/s): pelvis origin position and forward
  velocity (for speed and fall metrics).
* ``ankle_angle_{s}`` (rad): each ankle hinge's angle (dorsiflexion positive; on the prosthetic
  side the same as ``prosthesis_ankle_angle``): the intact ankle of the symmetry cost.

Frontal plane (3D model only, ``planar=False``; :mod:`mpipjax.biomech.knee_frontal` defines the
conventions):

* ``knee_adduction_moment_{s}`` (N·m): the external knee adduction moment, varus positive, from
  the intersegmental moment (what inverse dynamics estimates; the medial knee impulse integrates
  it).
* ``knee_contact_adduction_moment_{s}`` (N·m): the part of it the joint contact resists (the
  moments of the muscles crossing the knee, along their lines of action at the shank, removed).
* ``knee_contact_medial_{s}``, ``knee_contact_lateral_{s}`` (N): the two-compartment split of
  ``knee_contact_axial_{s}`` by that moment over a 40 mm intercondylar distance; they sum to it.
* ``grf_y_{s}`` (N), ``cop_y_{s}`` (m): the ground reaction force's world ``y`` component and the
  centre of pressure's ``y`` (the force plates' frontal-plane part).

Use :func:`channels` for the ordered ``(name, group, unit)`` triples (the same triple as
``mpipjax.data.Channel``), :func:`read_mjx` / :func:`read_mujoco` for all channels, and
:func:`observed_mjx` for the cheap observed + control subset (no ``rne_postconstraint``) that
controllers call every tick.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpipjax.biomech import knee_frontal
from mpipjax.sim.model import PAPER_MUSCLE_GROUPS, SIDES, ModelConfig, ModelLayout, layout

__all__ = [
  "SensorLayout",
  "SensorInputs",
  "sensor_layout",
  "channels",
  "channel_index",
  "inputs_from_mjx",
  "inputs_from_mujoco",
  "inputs_from_mujoco_states",
  "compute",
  "compute_observed",
  "read_mjx",
  "read_mujoco",
  "observed_mjx",
  "observed_mujoco",
  "joint_structure_force_mujoco",
  "OBSERVED",
]

_LATERAL = np.array([0.0, -1.0, 0.0])  # right-pointing lateral axis in the world


class SensorLayout(NamedTuple):
  """Static indices for the sensors (build with :func:`sensor_layout`).

  Attributes:
    base: the model's :class:`~mpipjax.sim.model.ModelLayout`.
    spheres: contact-sphere geom ids ``(heel_r, toe_r, heel_l, toe_l)``.
    knee_muscles: per side, ``((actuator, proximal_site, distal_site), ...)`` of the muscles
      whose path crosses from the thigh side into the shank subtree.
    root_body: the tree root body whose subtree COM is the origin of the com-based frames.
    channel_names: all channel names in output order.
    n_observed: the first ``n_observed`` channels are observed + control.
    intact: True for the intact model (no prosthesis actuator).
    planar: True for the sagittal-plane model (no frontal-plane knee channels).
  """

  base: ModelLayout
  spheres: tuple[int, int, int, int]
  knee_muscles: tuple[tuple[tuple[int, int, int], ...], tuple[tuple[int, int, int], ...]]
  root_body: int
  channel_names: tuple[str, ...]
  n_observed: int
  intact: bool
  planar: bool = True


class SensorInputs(NamedTuple):
  """The simulator arrays the channels are computed from (one state, after forward dynamics
  and ``rne_postconstraint``). Built from MJX by :func:`inputs_from_mjx` and from MuJoCo by
  :func:`inputs_from_mujoco` (NumPy arrays); the channel math (:func:`compute`) is shared.

  Attributes:
    qpos, qvel, ctrl: ``(nq,)``, ``(nv,)``, ``(nu,)``.
    xmat: ``(nbody, 3, 3)`` body orientations; xanchor ``(njnt, 3)``; subtree_com ``(nbody, 3)``.
    cvel, cfrc_int: ``(nbody, 6)`` com-based velocity and interaction force (rot/torque first).
    actuator_force: ``(nu,)``; qfrc_actuator: ``(nv,)``; site_xpos: ``(nsite, 3)``.
    sphere_force: ``(4, 3)`` world-frame contact force on each sphere (heel_r, toe_r, heel_l, toe_l).
    sphere_normal: ``(4,)`` normal force magnitude of each sphere.
    sphere_point: ``(4, 3)`` contact point (sphere bottom when not in contact).
  """

  qpos: jnp.ndarray | np.ndarray
  qvel: jnp.ndarray | np.ndarray
  ctrl: jnp.ndarray | np.ndarray
  xmat: jnp.ndarray | np.ndarray
  xanchor: jnp.ndarray | np.ndarray
  subtree_com: jnp.ndarray | np.ndarray
  cvel: jnp.ndarray | np.ndarray
  cfrc_int: jnp.ndarray | np.ndarray
  actuator_force: jnp.ndarray | np.ndarray
  qfrc_actuator: jnp.ndarray | np.ndarray
  site_xpos: jnp.ndarray | np.ndarray
  sphere_force: jnp.ndarray | np.ndarray
  sphere_normal: jnp.ndarray | np.ndarray
  sphere_point: jnp.ndarray | np.ndarray


OBSERVED = (
  ("heel_force_r", "observed", "N"),
  ("toe_force_r", "observed", "N"),
  ("heel_force_l", "observed", "N"),
  ("toe_force_l", "observed", "N"),
  ("thigh_angle_r", "observed", "rad"),
  ("thigh_angle_l", "observed", "rad"),
  ("thigh_velocity_r", "observed", "rad/s"),
  ("thigh_velocity_l", "observed", "rad/s"),
  ("prosthesis_ankle_angle", "observed", "rad"),
  ("prosthesis_ankle_velocity", "observed", "rad/s"),
  ("prosthesis_offset", "control", "rad"),
)


def _latent(lay: ModelLayout, planar: bool = True) -> tuple[tuple[str, str, str], ...]:
  out = []
  for s in SIDES:
    out += [
      (f"knee_reaction_vertical_{s}", "latent", "N"),
      (f"knee_reaction_ap_{s}", "latent", "N"),
      (f"knee_reaction_axial_{s}", "latent", "N"),
      (f"knee_contact_vertical_{s}", "latent", "N"),
      (f"knee_contact_axial_{s}", "latent", "N"),
      (f"knee_moment_{s}", "latent", "N*m"),
      (f"ankle_torque_{s}", "latent", "N*m"),
      (f"grf_x_{s}", "latent", "N"),
      (f"grf_z_{s}", "latent", "N"),
      (f"cop_x_{s}", "latent", "m"),
    ]
  out.append(("prosthesis_torque", "latent", "N*m"))
  for si in range(2):
    for name in lay.muscle_names[si]:
      out.append((f"force_{name}", "latent", "N"))
  for s in SIDES:
    for g in PAPER_MUSCLE_GROUPS:
      out.append((f"group_{g}_{s}", "latent", "N"))
  out += [("pelvis_x", "latent", "m"), ("pelvis_z", "latent", "m"), ("pelvis_vx", "latent", "m/s")]
  out += [(f"ankle_angle_{s}", "latent", "rad") for s in SIDES]
  if not planar:
    for s in SIDES:
      out += [
        (f"knee_adduction_moment_{s}", "latent", "N*m"),
        (f"knee_contact_adduction_moment_{s}", "latent", "N*m"),
        (f"knee_contact_medial_{s}", "latent", "N"),
        (f"knee_contact_lateral_{s}", "latent", "N"),
        (f"grf_y_{s}", "latent", "N"),
        (f"cop_y_{s}", "latent", "m"),
      ]
  return tuple(out)


def channels(slay: SensorLayout) -> tuple[tuple[str, str, str], ...]:
  """All channels as ordered ``(name, group, unit)`` triples (observed, control, latent)."""
  return OBSERVED + _latent(slay.base, slay.planar)


def channel_index(slay: SensorLayout, names) -> np.ndarray:
  """Integer positions of ``names`` in the channel vector.

  Raises:
    ValueError: if a name is not a channel.
  """
  if isinstance(names, str):
    names = (names,)
  pos = {n: i for i, n in enumerate(slay.channel_names)}
  bad = [n for n in names if n not in pos]
  if bad:
    raise ValueError(f"names: unknown channels {bad}; channels are {list(slay.channel_names)}")
  return np.array([pos[n] for n in names], dtype=np.int32)


def _subtree(model: mujoco.MjModel, root: int) -> set[int]:
  out = {root}
  for b in range(root + 1, model.nbody):
    if int(model.body_parentid[b]) in out:
      out.add(b)
  return out


def _knee_muscles(model: mujoco.MjModel, lay: ModelLayout, side: int):
  shank = _subtree(model, lay.tibia_body[side])
  out = []
  for a in lay.muscle_ids[0] + lay.muscle_ids[1]:
    if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_TENDON:
      continue
    t = model.actuator_trnid[a, 0]
    adr, num = model.tendon_adr[t], model.tendon_num[t]
    sites = [
      int(model.wrap_objid[w])
      for w in range(adr, adr + num)
      if model.wrap_type[w] == mujoco.mjtWrap.mjWRAP_SITE
    ]
    inside = [int(model.site_bodyid[s]) in shank for s in sites]
    for k in range(len(sites) - 1):
      if inside[k] != inside[k + 1]:
        prox, dist = (sites[k], sites[k + 1]) if inside[k + 1] else (sites[k + 1], sites[k])
        out.append((int(a), prox, dist))
  return tuple(out)


def sensor_layout(model: mujoco.MjModel, config: ModelConfig = ModelConfig()) -> SensorLayout:
  """Static sensor indices for ``model`` built with ``config``."""
  lay = layout(model, config)
  spheres = (lay.heel_geom[0], lay.toe_geom[0], lay.heel_geom[1], lay.toe_geom[1])
  names = tuple(c[0] for c in OBSERVED + _latent(lay, config.planar))
  return SensorLayout(
    base=lay,
    spheres=spheres,
    knee_muscles=(_knee_muscles(model, lay, 0), _knee_muscles(model, lay, 1)),
    root_body=int(model.body_rootid[lay.pelvis_body]),
    channel_names=names,
    n_observed=len(OBSERVED),
    intact=lay.prosthesis_actuator < 0,
    planar=config.planar,
  )


# ------------------------------------------------------------------------------------------
# simulator -> SensorInputs


def _sphere_arrays(geom, frame, pos, force_cf, spheres, bottoms, xp=jnp):
  """Per-sphere force (world), normal force and contact point from per-contact arrays.

  ``force_cf``: ``(..., ncon, 3)`` contact-frame force (normal, tangent 1, tangent 2) that geom1
  exerts on geom2; ``frame``: ``(..., ncon, 3, 3)`` rows = normal, tangents; ``geom``
  ``(..., ncon, 2)`` (-1 pads a batch's unused contact slots). A sphere without contact gets zero
  force and its bottom point ``bottoms[..., k, :]``. Leading axes batch (one state, or many).
  """
  world = xp.einsum("...ci,...cij->...cj", force_cf, frame)
  out_f, out_n, out_p = [], [], []
  for k, g in enumerate(spheres):
    on2 = (geom[..., 1] == g).astype(world.dtype)
    on1 = (geom[..., 0] == g).astype(world.dtype)
    f = xp.sum(world * (on2 - on1)[..., None], axis=-2)  # the force on the sphere
    w = force_cf[..., 0] * (on1 + on2)
    n = xp.sum(w, axis=-1)
    centre = xp.sum(pos * w[..., None], axis=-2) / xp.maximum(n, 1e-9)[..., None]
    p = xp.where((n > 1e-9)[..., None], centre, bottoms[..., k, :])
    out_f.append(f)
    out_n.append(n)
    out_p.append(p)
  return xp.stack(out_f, axis=-2), xp.stack(out_n, axis=-1), xp.stack(out_p, axis=-2)


def _sphere_drop(geom_size, spheres, xp=jnp):
  """`(S, 3)`: from each contact sphere's centre down to its bottom, `(0, 0, radius)`."""
  return xp.array([0.0, 0.0, 1.0]) * geom_size[xp.asarray(spheres), 0][:, None]


def _sphere_bottoms(geom_xpos, geom_size, spheres, xp=jnp):
  return geom_xpos[xp.asarray(spheres)] - _sphere_drop(geom_size, spheres, xp)


def inputs_from_mjx(m, d, slay: SensorLayout, postconstraint: bool = True) -> SensorInputs:
  """Gather :class:`SensorInputs` from an MJX state after ``mjx.forward``.

  Args:
    m: ``mjx.Model``; d: ``mjx.Data`` (forward dynamics done, not yet integrated).
    slay: sensor layout.
    postconstraint: run ``mjx.rne_postconstraint`` for ``cfrc_int`` (needed by the latent
      knee channels); False leaves ``cfrc_int`` zero (observed channels only).
  """
  from mujoco import mjx
  from mujoco.mjx._src import support  # contact_force: MJX 3.17 keeps contacts in Data._impl

  impl = d._impl
  con = impl.contact
  ncon = con.geom.shape[0]
  if ncon:
    force_cf = jnp.stack([support.contact_force(m, d, c, False)[:3] for c in range(ncon)])
  else:
    force_cf = jnp.zeros((0, 3))
  bottoms = _sphere_bottoms(d.geom_xpos, m.geom_size, slay.spheres)
  sf, sn, sp = _sphere_arrays(con.geom, con.frame, con.pos, force_cf, slay.spheres, bottoms)
  if postconstraint:
    cfrc_int = mjx.rne_postconstraint(m, d)._impl.cfrc_int
  else:
    cfrc_int = jnp.zeros((d.xpos.shape[0], 6))
  return SensorInputs(
    qpos=d.qpos,
    qvel=d.qvel,
    ctrl=d.ctrl,
    xmat=d.xmat,
    xanchor=d.xanchor,
    subtree_com=d.subtree_com,
    cvel=d.cvel,
    cfrc_int=cfrc_int,
    actuator_force=d.actuator_force,
    qfrc_actuator=d.qfrc_actuator,
    site_xpos=d.site_xpos,
    sphere_force=sf,
    sphere_normal=sn,
    sphere_point=sp,
  )


# the MjData fields a SensorInputs copies as they are (cfrc_int and the spheres are derived)
_MUJOCO_FIELDS = (
  "qpos",
  "qvel",
  "ctrl",
  "xmat",
  "xanchor",
  "subtree_com",
  "cvel",
  "actuator_force",
  "qfrc_actuator",
  "site_xpos",
)


# what compute_observed reads of them
_OBSERVED_FIELDS = ("qpos", "qvel", "ctrl", "xmat", "cvel")


def _intersegmental_cfrc_int(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
  """``cfrc_int`` with the muscles' forces counted (see :func:`inputs_from_mujoco`)."""
  saved = np.array(d.actuator_force)
  try:
    d.actuator_force[:] = 0.0
    mujoco.mj_rnePostConstraint(m, d)
    return np.array(d.cfrc_int)
  finally:
    d.actuator_force[:] = saved


def inputs_from_mujoco(m: mujoco.MjModel, d: mujoco.MjData, slay: SensorLayout) -> SensorInputs:
  """Gather :class:`SensorInputs` (NumPy) from plain MuJoCo after ``mj_forward`` (or the forward
  part of a step); runs ``mj_rnePostConstraint`` itself.

  MuJoCo (C) 3.17 applies spatial-tendon actuator forces as body forces in
  ``mj_rnePostConstraint``, so its ``cfrc_int`` excludes the muscles (a joint-structure force),
  while MJX's ``rne_postconstraint`` counts only contacts and connect/weld equalities (its
  ``cfrc_int`` is the intersegmental force, muscles included). To give both backends the same
  meaning, ``cfrc_int`` here is computed with ``actuator_force`` zeroed during
  ``mj_rnePostConstraint`` (accelerations ``qacc`` are unchanged; the forces are restored), i.e.
  the intersegmental force. Use :func:`joint_structure_force_mujoco` for MuJoCo's own
  muscle-excluding value. :func:`inputs_from_mujoco_states` reads many states at once.
  """
  x = _MujocoGather(m, d, slay, 1)
  x.read(d, 0)
  return jax.tree.map(lambda a: a[0], x.inputs())


def inputs_from_mujoco_states(
  m: mujoco.MjModel,
  d: mujoco.MjData,
  slay: SensorLayout,
  states: np.ndarray,
  ctrls: np.ndarray,
  spec: int = mujoco.mjtState.mjSTATE_FULLPHYSICS,
  observed_only: bool = False,
) -> SensorInputs:
  """:class:`SensorInputs` of many physics states (``(N, nstate)`` of ``spec``, ctrl ``(N, nu)``),
  each set on ``d`` in turn and forwarded (``mj_forward``; the solver warm-starts from the
  previous one), with a leading axis ``N`` on every array (NumPy).

  ``observed_only``: gather only what :func:`compute_observed` reads (the contacts, ``qpos``,
  ``qvel``, ``ctrl``, ``xmat``, ``cvel``); the other fields, ``cfrc_int`` included (no
  ``mj_rnePostConstraint``), stay zero. The forward passes, and so the observed channels, are
  the same.

  As :func:`inputs_from_mujoco` one state at a time, but only MuJoCo's calls and array copies run
  per state; the spheres' forces are gathered over the whole batch at once.
  """
  states, ctrls = np.asarray(states), np.asarray(ctrls)
  if states.ndim != 2 or ctrls.shape != (len(states), m.nu):
    raise ValueError(
      f"states, ctrls: expected (N, nstate) and (N, {m.nu}), got {states.shape} and {ctrls.shape}"
    )
  x = _MujocoGather(m, d, slay, len(states), observed_only)
  for i in range(len(states)):
    mujoco.mj_setState(m, d, states[i], spec)
    d.ctrl[:] = ctrls[i]
    mujoco.mj_forward(m, d)
    x.read(d, i)
  return x.inputs()


class _MujocoGather:
  """Buffers for ``n`` states' :class:`SensorInputs`, filled by :meth:`read` after a forward."""

  def __init__(
    self,
    m: mujoco.MjModel,
    d: mujoco.MjData,
    slay: SensorLayout,
    n: int,
    observed_only: bool = False,
  ):
    self.m, self.slay, self.n = m, slay, n
    self.fields = {k: np.zeros((n,) + getattr(d, k).shape) for k in _MUJOCO_FIELDS}
    self.observed_only = observed_only
    self._read = _OBSERVED_FIELDS if observed_only else _MUJOCO_FIELDS
    self.cfrc_int = np.zeros((n, m.nbody, 6))
    self.bottoms = np.zeros((n, len(slay.spheres), 3))
    self.contacts: list = []  # per state: (geom (c, 2), frame (c, 9), pos (c, 3), force (c, 3))
    self._f6 = np.zeros(6)
    self._spheres = np.asarray(slay.spheres, np.int64)
    self._drop = _sphere_drop(
      m.geom_size, self._spheres, np
    )  # ``_sphere_bottoms``, the model's part

  def read(self, d: mujoco.MjData, i: int) -> None:
    m = self.m
    if not self.observed_only:
      self.cfrc_int[i] = _intersegmental_cfrc_int(m, d)
    fields = self.fields
    for k in self._read:
      fields[k][i] = getattr(d, k)
    np.subtract(d.geom_xpos[self._spheres], self._drop, out=self.bottoms[i])
    ncon = d.ncon
    force = np.zeros((ncon, 3))
    for c in range(ncon):
      mujoco.mj_contactForce(m, d, c, self._f6)
      force[c] = self._f6[:3]
    con = d.contact
    self.contacts.append(
      (np.array(con.geom[:ncon]), np.array(con.frame[:ncon]), np.array(con.pos[:ncon]), force)
    )

  def inputs(self) -> SensorInputs:
    if len(self.contacts) != self.n:
      raise ValueError(f"inputs: {len(self.contacts)} of {self.n} states read")
    c_max = max([len(c[3]) for c in self.contacts] + [1])
    geom = np.full((self.n, c_max, 2), -1, np.int64)
    frame = np.zeros((self.n, c_max, 3, 3))
    pos = np.zeros((self.n, c_max, 3))
    force = np.zeros((self.n, c_max, 3))
    for i, (g, fr, p, f) in enumerate(self.contacts):
      k = len(f)
      geom[i, :k], frame[i, :k], pos[i, :k], force[i, :k] = g, fr.reshape(k, 3, 3), p, f
    sf, sn, sp = _sphere_arrays(geom, frame, pos, force, self.slay.spheres, self.bottoms, xp=np)
    fl = self.fields
    return SensorInputs(
      qpos=fl["qpos"],
      qvel=fl["qvel"],
      ctrl=fl["ctrl"],
      xmat=fl["xmat"].reshape(self.n, -1, 3, 3),
      xanchor=fl["xanchor"],
      subtree_com=fl["subtree_com"],
      cvel=fl["cvel"],
      cfrc_int=self.cfrc_int,
      actuator_force=fl["actuator_force"],
      qfrc_actuator=fl["qfrc_actuator"],
      site_xpos=fl["site_xpos"],
      sphere_force=sf,
      sphere_normal=sn,
      sphere_point=sp,
    )


# ------------------------------------------------------------------------------------------
# channel math


def compute_observed(x: SensorInputs, slay: SensorLayout) -> jnp.ndarray:
  """Observed + control channels, shape ``(n_observed,)`` in :data:`OBSERVED` order."""
  lay = slay.base
  lat = jnp.asarray(_LATERAL)
  thigh_angle, thigh_vel = [], []
  for s in range(2):
    fem = lay.femur_body[s]
    down = -x.xmat[fem][:, 1]  # femur's +y points from the knee to the hip
    thigh_angle.append(jnp.arctan2(down[0], -down[2]))
    thigh_vel.append(jnp.dot(x.cvel[fem][:3], lat))
  ps = lay.prosthesis_side if lay.prosthesis_side >= 0 else 0
  ankle_q = x.qpos[lay.ankle_qpos[ps]]
  ankle_v = x.qvel[lay.ankle_dof[ps]]
  offset = x.ctrl[lay.prosthesis_actuator] if lay.prosthesis_actuator >= 0 else jnp.zeros(())
  return jnp.stack(
    [
      x.sphere_normal[0],
      x.sphere_normal[1],
      x.sphere_normal[2],
      x.sphere_normal[3],
      thigh_angle[0],
      thigh_angle[1],
      thigh_vel[0],
      thigh_vel[1],
      ankle_q,
      ankle_v,
      offset,
    ]
  )


def compute(x: SensorInputs, slay: SensorLayout) -> jnp.ndarray:
  """All channels, shape ``(len(slay.channel_names),)`` (see the module docstring for the math).

  The knee force at anchor ``p`` from the com-based ``cfrc_int = [tau_c, f]`` about the subtree
  COM ``c``: ``f`` unchanged, ``tau_p = tau_c - (p - c) x f``.
  """
  lay = slay.base
  lat = jnp.asarray(_LATERAL)
  c = x.subtree_com[slay.root_body]
  tension = -x.actuator_force
  latent, frontal = [], []
  for s in range(2):
    tib = lay.tibia_body[s]
    p = x.xanchor[lay.knee_jnt[s]]
    tau_c, f = x.cfrc_int[tib][:3], x.cfrc_int[tib][3:]
    tau_p = tau_c - jnp.cross(p - c, f)
    axis = x.xmat[tib][:, 1]  # shank long axis, pointing up toward the knee
    pull, pull_moment = jnp.zeros(3), jnp.zeros(3)
    for a, prox, dist in slay.knee_muscles[s]:
      u = x.site_xpos[prox] - x.site_xpos[dist]
      u = u / jnp.maximum(jnp.linalg.norm(u), 1e-9)
      pull = pull + tension[a] * u
      pull_moment = pull_moment + jnp.cross(x.site_xpos[dist] - p, tension[a] * u)
    contact = f - pull
    feet = (2 * s, 2 * s + 1)
    grf = x.sphere_force[feet[0]] + x.sphere_force[feet[1]]
    n = x.sphere_normal[feet[0]] + x.sphere_normal[feet[1]]
    mid = 0.5 * (x.sphere_point[feet[0]] + x.sphere_point[feet[1]])
    cop = jnp.where(
      n > 1e-9,
      (
        x.sphere_normal[feet[0]] * x.sphere_point[feet[0]]
        + x.sphere_normal[feet[1]] * x.sphere_point[feet[1]]
      )
      / jnp.maximum(n, 1e-9),
      mid,
    )
    if not slay.planar:
      kam = knee_frontal.adduction_moment(tau_p, x.xmat[tib], s, xp=jnp)
      kam_c = knee_frontal.adduction_moment(tau_p - pull_moment, x.xmat[tib], s, xp=jnp)
      med, lat_f = knee_frontal.split(-jnp.dot(contact, axis), kam_c, xp=jnp)
      frontal += [kam, kam_c, med, lat_f, grf[1], cop[1]]
    latent += [
      -f[2],
      f[0],
      -jnp.dot(f, axis),
      -contact[2],
      -jnp.dot(contact, axis),
      jnp.dot(tau_p, lat),
      x.qfrc_actuator[lay.ankle_dof[s]],
      grf[0],
      grf[2],
      cop[0],
    ]
  latent.append(
    x.actuator_force[lay.prosthesis_actuator] if lay.prosthesis_actuator >= 0 else jnp.zeros(())
  )
  muscle_ids = np.array(lay.muscle_ids[0] + lay.muscle_ids[1], dtype=np.int32)
  forces = tension[muscle_ids]
  groups = []
  for s in range(2):
    for ids in lay.group_ids[s]:
      groups.append(jnp.sum(tension[np.array(ids, dtype=np.int32)]))
  pelvis = [x.qpos[lay.root_x_qpos], x.qpos[lay.root_z_qpos], x.qvel[lay.root_x_dof]]
  ankles = [x.qpos[lay.ankle_qpos[s]] for s in range(2)]
  return jnp.concatenate(
    [
      compute_observed(x, slay),
      jnp.stack(latent),
      forces,
      jnp.stack(groups),
      jnp.stack(pelvis),
      jnp.stack(ankles),
    ]
    + ([] if slay.planar else [jnp.stack(frontal)])
  )


def read_mjx(m, d, slay: SensorLayout) -> jnp.ndarray:
  """All channels from an MJX state after ``mjx.forward`` (pure, jittable, vmappable)."""
  return compute(inputs_from_mjx(m, d, slay, postconstraint=True), slay)


def observed_mjx(m, d, slay: SensorLayout) -> jnp.ndarray:
  """Observed + control channels from an MJX state (no ``rne_postconstraint``)."""
  return compute_observed(inputs_from_mjx(m, d, slay, postconstraint=False), slay)


_compute_jit = jax.jit(compute, static_argnums=1)
_compute_observed_jit = jax.jit(compute_observed, static_argnums=1)


def read_mujoco(m: mujoco.MjModel, d: mujoco.MjData, slay: SensorLayout) -> np.ndarray:
  """All channels (NumPy) from plain MuJoCo after ``mj_forward`` (the channel math is jitted
  once per layout; ``SensorLayout`` is hashable)."""
  return np.asarray(_compute_jit(inputs_from_mujoco(m, d, slay), slay))


def observed_mujoco(m: mujoco.MjModel, d: mujoco.MjData, slay: SensorLayout) -> np.ndarray:
  """Observed + control channels (NumPy) from plain MuJoCo after ``mj_forward``."""
  return np.asarray(_compute_observed_jit(inputs_from_mujoco(m, d, slay), slay))


def joint_structure_force_mujoco(
  m: mujoco.MjModel, d: mujoco.MjData, slay: SensorLayout
) -> np.ndarray:
  """MuJoCo's own knee force excluding muscles: world force ``(2, 3)`` (r, l) that the thigh
  exerts on the shank through the joint, from C ``mj_rnePostConstraint`` (which applies tendon
  forces on bodies). The independent reference for ``knee_contact_*``."""
  mujoco.mj_rnePostConstraint(m, d)
  return np.stack([np.array(d.cfrc_int[slay.base.tibia_body[s], 3:]) for s in range(2)])
