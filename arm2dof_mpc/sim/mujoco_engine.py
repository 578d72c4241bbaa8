# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The true arm simulated by MuJoCo from a URDF: an independent physics engine for the plant.

MuJoCo is an optional extra (`pip install "arm2dof_mpc[mujoco]"`, rosdep key
`python3-mujoco-pip`); it is imported here only, so the package works without it.

What is taken from the URDF (read with MuJoCo's own URDF importer): the links' `<inertial>`
(mass, centre of mass, inertia tensor), the joints' frames and axes, and the joints'
`<dynamics damping="b" friction="c"/>` as viscous damping (MuJoCo `dof_damping`, a torque
-b omega) and Coulomb friction (`dof_frictionloss`: -c sign(omega) while the joint moves, a
soft constraint that holds the joint at rest while the torque on it is below c). The
`<visual>` and `<collision>` geometry is dropped before the import (no contacts are simulated,
and mesh files need not be found); joint limits (`<limit lower upper>`) are ignored: the arm
may wind several turns; `<limit effort velocity>` are the controller's business, not the
plant's.

Conventions (doc/design.md) that the URDF must follow, checked at load: two revolute or
continuous joints named `joint1` (shoulder) and `joint2` (elbow, a child of joint1's link),
both about +z at zero angles, the arm hanging straight down along -y at zero angles, every
other joint fixed; a fixed child link of link 2 (`tip`, or the only one) marks the tip. Then
joint1 = theta1 (from the negative y axis, counter-clockwise) and joint2 = theta2 (relative
to link 1). Gravity acts along -y of the URDF's frame (y up).

Integration: MuJoCo's RK4 at `timestep` (1 ms, the plant's `plant_dt`), the torques applied
as generalised forces (`qfrc_applied`) and held over the interval. Each call starts from the
given state (the solver's warm start reset), so the result depends on its arguments only.
"""

from __future__ import annotations

from collections.abc import Mapping
import math
from pathlib import Path
import sys
from typing import Any
import xml.etree.ElementTree as ET

from arm2dof_mpc.control.model import ArmParams, NU, NX
from arm2dof_mpc.errors import ConfigError
import numpy as np

__all__ = ['MujocoEngine', 'default_urdf', 'OVERRIDE_KEYS', 'INSTALL_HINT']

OVERRIDE_KEYS = ('m1', 'm2', 'l1', 'l2', 'lc1', 'lc2', 'g', 'I1', 'I2')
INSTALL_HINT = ('MuJoCo is an optional extra of arm2dof_mpc: pip install "arm2dof_mpc[mujoco]" '
                '(or pip install mujoco; ROS: rosdep key python3-mujoco-pip)')
G_DEFAULT = 9.81      # [m/s^2] when overrides has no 'g'
GEOMETRY_TOL = 1e-6   # [m] how far a joint or the tip may sit off the -y line at zero angles
AXIS_TOL = 1e-6       # how far a joint axis may be from +z (unit vector components)
# MuJoCo's frictionloss is a soft constraint: the force is c (against the motion) only where
# |omega| exceeds about |free acceleration| * timeconst / 2; below, it acts as a stiff damper
# (static friction). MuJoCo's default time constant (20 ms) let it fall short of c at up to
# ~1 rad/s in a swing; 2 timesteps (the smallest stable one) brings that band to ~0.2 rad/s.
FRICTION_TIMECONST = 2.0   # [timesteps]
URDF_NAME = 'arm2dof.urdf'
PACKAGE = 'arm2dof_mpc'


def default_urdf() -> Path:
    """
    Path of the package's URDF (urdf/arm2dof.urdf), from a source checkout or an install.

    Looks in the checkout this module belongs to, then in `share/arm2dof_mpc/urdf` under
    each folder above the module (a colcon install space) and under `sys.prefix` (pip).
    """
    here = Path(__file__).resolve()
    candidates = [here.parents[2] / 'urdf' / URDF_NAME]
    share = Path('share') / PACKAGE / 'urdf' / URDF_NAME
    candidates += [parent / share for parent in here.parents]
    candidates.append(Path(sys.prefix) / share)
    for path in candidates:
        if path.is_file():
            return path
    raise ConfigError(f'the package URDF {URDF_NAME} was found neither in the source checkout '
                      f'nor under share/{PACKAGE}/urdf of an install; give plant_urdf')


def _import_mujoco() -> Any:
    try:
        import mujoco
    except ImportError as exc:
        raise ConfigError(f'plant_engine mujoco: cannot import mujoco ({exc}). {INSTALL_HINT}'
                          ) from exc
    return mujoco


def _message(exc: BaseException) -> str:
    """Return MuJoCo's error text on one line (its cause first, then where in the file)."""
    return '; '.join(t.strip() for t in str(exc).splitlines() if t.strip()) or repr(exc)


def _float(value: Any, what: str, minimum: float = 0.0, strict: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f'{what} = {value!r}: must be a number') from None
    if not math.isfinite(v) or v < minimum or (strict and v == minimum):
        rel = '>' if strict else '>='
        raise ConfigError(f'{what} = {value!r}: must be a finite number {rel} {minimum:g}')
    return v


def _pair(value: Any, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=object).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, NU)
    if arr.size != NU:
        raise ConfigError(f'{what} = {value!r}: must be one number or one per joint ({NU})')
    return np.array([_float(v, f'{what}[{i}]') for i, v in enumerate(arr)])


class _Urdf:
    """The parts of a URDF the engine checks itself (names, types, dynamics tags, tip)."""

    MOVING = ('revolute', 'continuous')

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.is_file():
            raise ConfigError(f'plant_urdf {path}: no such file')
        try:
            self.root = ET.parse(path).getroot()
        except (ET.ParseError, OSError) as exc:
            raise ConfigError(f'plant_urdf {path}: not a readable XML file ({exc})') from None
        if self.root.tag != 'robot':
            raise ConfigError(f'plant_urdf {path}: not a URDF (root element <{self.root.tag}>, '
                              'expected <robot>)')
        self.joints = {j.get('name'): j for j in self.root.findall('joint')}
        moving = [name for name, j in self.joints.items() if j.get('type') != 'fixed']
        for name in ('joint1', 'joint2'):
            j = self.joints.get(name)
            if j is None:
                raise ConfigError(f'plant_urdf {path}: no joint named {name} (the arm needs two '
                                  f'revolute or continuous joints joint1, joint2; it has '
                                  f'{", ".join(map(str, self.joints)) or "none"})')
            if j.get('type') not in self.MOVING:
                raise ConfigError(f'plant_urdf {path}: joint {name} is {j.get("type")!r}; it '
                                  'must be revolute or continuous')
        extra = [name for name in moving if name not in ('joint1', 'joint2')]
        if extra:
            raise ConfigError(f'plant_urdf {path}: joint(s) {", ".join(extra)} are not fixed; '
                              'only joint1 and joint2 may move')
        self.link1 = self._link_of('joint1', 'child')
        self.link2 = self._link_of('joint2', 'child')
        if self._link_of('joint2', 'parent') != self.link1:
            raise ConfigError(f"plant_urdf {path}: joint2 must connect joint1's child link "
                              f'{self.link1} to link 2')
        for link in (self.link1, self.link2):
            self._check_inertial(link)
        self.tip = self._find_tip()
        self.damping = np.array([self._dynamics(n, 'damping') for n in ('joint1', 'joint2')])
        self.friction = np.array([self._dynamics(n, 'friction') for n in ('joint1', 'joint2')])

    def _link_of(self, joint: str, role: str) -> str:
        elem = self.joints[joint].find(role)
        if elem is None or not elem.get('link'):
            raise ConfigError(f'plant_urdf {self.path}: joint {joint} has no <{role} link=...>')
        return elem.get('link')

    def _check_inertial(self, name: str) -> None:
        links = [e for e in self.root.findall('link') if e.get('name') == name]
        inertial = links[0].find('inertial') if links else None
        mass = inertial.find('mass') if inertial is not None else None
        if mass is None:
            raise ConfigError(f'plant_urdf {self.path}: link {name} has no <inertial> with a '
                              '<mass>: the engine needs its mass and inertia')
        _float(mass.get('value'), f'plant_urdf {self.path}: link {name} mass', strict=True)

    def _find_tip(self) -> str | None:
        fixed = [j.find('child').get('link') for j in self.joints.values()
                 if j.get('type') == 'fixed' and j.find('parent') is not None
                 and j.find('parent').get('link') == self.link2 and j.find('child') is not None]
        if 'tip' in fixed:
            return 'tip'
        return fixed[0] if len(fixed) == 1 else None

    def _dynamics(self, joint: str, attr: str) -> float:
        dyn = self.joints[joint].find('dynamics')
        value = dyn.get(attr) if dyn is not None else None
        if value is None:
            return 0.0
        return _float(value, f'plant_urdf {self.path}: joint {joint} <dynamics {attr}>')

    def without_geometry(self) -> str:
        """Return the URDF text without <visual>, <collision> (no meshes to find, no contacts)."""
        root = ET.fromstring(ET.tostring(self.root))
        for link in root.findall('link'):
            for tag in ('visual', 'collision'):
                for elem in link.findall(tag):
                    link.remove(elem)
        return ET.tostring(root, encoding='unicode')


class MujocoEngine:
    """
    The true arm simulated by MuJoCo from a URDF.

    `overrides` (plant-only values that replace the URDF's; each key optional, the package
    default URDF is Table I, i.e. the same arm as `ArmParams()`):

    - `m1`, `m2` [kg]: the link's mass; its inertia scales in proportion (a uniform rod).
    - `lc1`, `lc2` [m]: moves the link's centre of mass along the link (-y at zero angles,
      any offset across the link kept) to lc from its joint; the link's moment of inertia
      about its joint axis is kept (as `ArmParams` keeps `I_i = m_i l_i^2 / 3` when only lc
      changes), so the inertia about the centre of mass becomes I_i - m_i lc_i^2.
    - `l1` [m]: moves joint2 (the elbow, with link 2) to l1 from joint1 along link 1; `l2` [m]:
      moves the tip (where `payload` sits) to l2 from the elbow. Each also scales its link's
      moment of inertia about its joint with the square of the length (a uniform rod of that
      length: the URDF's own `I = m l^2 / 3` becomes `m l'^2 / 3`); neither moves a centre of
      mass.
    - `g` [m/s^2]: gravity along -y (default 9.81).
    - `I1`, `I2` [kg m^2]: the link's moment of inertia about its joint axis, set outright
      (instead of the scaling below; the centre of mass as above).

    A link's moment of inertia about its joint therefore becomes I_urdf (m'/m) (l'/l)^2,
    exactly the package model's `m l^2 / 3` on the package URDF, so an override here and the
    same `plant.*` value in the package's RK4 plant simulate the same arm. The overrides act
    on the link's own `<inertial>`; other bodies fixed to it (and the payload) come on top.

    `viscous`, `coulomb` (one value or one per joint; [N m s/rad], [N m]) add to the URDF's
    `<dynamics damping friction>`. `payload` [kg]: a point mass at the tip. `timestep` [s]:
    the largest integration step (MuJoCo RK4).
    """

    def __init__(self, urdf: str | Path, overrides: Mapping[str, float] | None = None, *,
                 viscous=(0.0, 0.0), coulomb=(0.0, 0.0), payload: float = 0.0,
                 timestep: float = 1e-3) -> None:
        mujoco = _import_mujoco()
        self._mj = mujoco
        self.urdf = Path(urdf)
        self.overrides = self._check_overrides(overrides)
        self.payload = _float(payload, 'payload')
        self.timestep = _float(timestep, 'timestep', strict=True)
        self._urdf = _Urdf(self.urdf)
        self.urdf_damping = self._urdf.damping.copy()    # [N m s/rad] from <dynamics damping>
        self.urdf_friction = self._urdf.friction.copy()  # [N m] from <dynamics friction>
        self.damping = self.urdf_damping + _pair(viscous, 'viscous')
        self.friction = self.urdf_friction + _pair(coulomb, 'coulomb')
        self.g = self.overrides.get('g', G_DEFAULT)
        spec = self._spec()
        zero = self._zero_pose(self._compile(spec))
        self._check_conventions(zero)
        self._apply_overrides(spec, zero)
        if self.payload > 0:
            self._body(spec, self._urdf.tip).add_body(
                name='arm2dof_payload', pos=[0.0, 0.0, 0.0], mass=self.payload,
                inertia=[0.0, 0.0, 0.0], explicitinertial=True)
        self.model = self._compile(spec)
        self._data = mujoco.MjData(self.model)
        self._dofs = [int(self.model.jnt_dofadr[self._joint_id(n)]) for n in ('joint1', 'joint2')]
        self._qpos = [int(self.model.jnt_qposadr[self._joint_id(n)]) for n in ('joint1', 'joint2')]
        self.arm = self._equivalent_arm()

    # ---- loading ----

    @staticmethod
    def _check_overrides(overrides: Mapping[str, float] | None) -> dict[str, float]:
        out = {}
        for key, value in dict(overrides or {}).items():
            if key not in OVERRIDE_KEYS:
                raise ConfigError(f'MuJoCo plant override {key!r}: unknown; allowed: '
                                  f'{", ".join(OVERRIDE_KEYS)}')
            if value is None:
                continue
            out[key] = _float(value, f'plant.{key}', strict=key != 'g')
        return out

    def _spec(self) -> Any:
        mj = self._mj
        try:
            spec = mj.MjSpec.from_string(self._urdf.without_geometry())
        except ValueError as exc:
            raise ConfigError(f'plant_urdf {self.urdf}: MuJoCo cannot read it: {_message(exc)}'
                              ) from None
        spec.compiler.fusestatic = False   # keep the tip as its own (massless) body
        spec.option.gravity = [0.0, -self.g, 0.0]
        spec.option.timestep = self.timestep
        spec.option.integrator = mj.mjtIntegrator.mjINT_RK4
        # no contacts (the arm's objects are the controller's constraints, not bodies); no
        # silent reset to the initial pose should the state become non-finite
        spec.option.disableflags |= int(mj.mjtDisableBit.mjDSBL_CONTACT)
        spec.option.disableflags |= int(mj.mjtDisableBit.mjDSBL_AUTORESET)
        for i, name in enumerate(('joint1', 'joint2')):
            joint = spec.joint(name)
            joint.limited = mj.mjtLimited.mjLIMITED_FALSE
            joint.frictionloss = float(self.friction[i])
            joint.solref_friction = [FRICTION_TIMECONST * self.timestep, 1.0]
            if np.ndim(joint.damping):   # MuJoCo >= 4: damping is a vector, [0] the linear one
                damping = np.array(joint.damping, float)
                damping[0] = self.damping[i]
                joint.damping = damping
            else:
                joint.damping = float(self.damping[i])
        return spec

    def _compile(self, spec: Any) -> Any:
        try:
            return spec.compile()
        except ValueError as exc:
            raise ConfigError(f'plant_urdf {self.urdf}: MuJoCo cannot build the arm: '
                              f'{_message(exc)}') from None

    def _body(self, spec: Any, name: str) -> Any:
        body = spec.body(name)
        if body is None:
            raise ConfigError(f'plant_urdf {self.urdf}: MuJoCo has no body {name}')
        return body

    def _joint_id(self, name: str, model: Any = None) -> int:
        return int(self._mj.mj_name2id(model if model is not None else self.model,
                                       self._mj.mjtObj.mjOBJ_JOINT, name))

    def _zero_pose(self, model: Any) -> dict:
        """Frames, anchors, axes and link inertias of a compiled model at zero angles."""
        mj = self._mj
        data = mj.MjData(model)
        mj.mj_kinematics(model, data)
        j1, j2 = self._joint_id('joint1', model), self._joint_id('joint2', model)

        def body_id(name: str) -> int:
            return int(mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, name))

        out = {'anchor': [data.xanchor[j1].copy(), data.xanchor[j2].copy()],
               'axis': [data.xaxis[j1].copy(), data.xaxis[j2].copy()],
               'links': [], 'model': model, 'data': data, 'body_id': body_id}
        for link in (self._urdf.link1, self._urdf.link2):
            b = body_id(link)
            rot_i = data.ximat[b].reshape(3, 3)
            out['links'].append({
                'name': link, 'id': b, 'mass': float(model.body_mass[b]),
                'com': data.xipos[b].copy(),
                'inertia': rot_i @ np.diag(model.body_inertia[b]) @ rot_i.T,  # world, about com
                'xpos': data.xpos[b].copy(), 'xmat': data.xmat[b].reshape(3, 3).copy()})
        if self._urdf.tip is not None:
            out['tip'] = data.xpos[body_id(self._urdf.tip)].copy()
        return out

    def _check_conventions(self, zero: dict) -> None:
        where = f'plant_urdf {self.urdf}'
        for name, axis in zip(('joint1', 'joint2'), zero['axis']):
            if np.max(np.abs(axis - [0.0, 0.0, 1.0])) > AXIS_TOL:
                raise ConfigError(f'{where}: {name} turns about {np.round(axis, 6).tolist()} at '
                                  'zero angles; the package convention is +z (counter-clockwise '
                                  'in the x-y plane, y up)')
        a1, a2 = zero['anchor']
        if abs(a2[0] - a1[0]) > GEOMETRY_TOL or a2[1] >= a1[1]:
            raise ConfigError(f'{where}: at zero angles joint2 (the elbow) must lie straight '
                              f'below joint1 (along -y); it is {np.round(a2 - a1, 6).tolist()} '
                              'from it')
        if self._urdf.tip is None:
            raise ConfigError(f'{where}: link {self._urdf.link2} needs one fixed child link '
                              '(e.g. <link name="tip"/>) at the end of link 2: the tip, for l2 '
                              'and the payload')
        t = zero['tip']
        if abs(t[0] - a2[0]) > GEOMETRY_TOL or t[1] >= a2[1]:
            raise ConfigError(f'{where}: at zero angles the tip ({self._urdf.tip}) must lie '
                              f'straight below joint2 (along -y); it is '
                              f'{np.round(t - a2, 6).tolist()} from it')

    def _apply_overrides(self, spec: Any, zero: dict) -> None:
        """Masses, centres of mass, lengths and inertias as documented in the class."""
        o = self.overrides
        a1, a2 = zero['anchor']
        lengths = [a1[1] - a2[1], a2[1] - zero['tip'][1]]
        model = zero['model']
        # ---- lengths: move the elbow (link 2 and what hangs on it) and the tip along -y ----
        moves = (('l1', self._urdf.link2, lengths[0]), ('l2', self._urdf.tip, lengths[1]))
        for key, child, length in moves:
            if key in o:
                cid = zero['body_id'](child)
                parent = int(model.body_parentid[cid])
                rot_parent = zero['data'].xmat[parent].reshape(3, 3)
                shift = np.array([0.0, -(o[key] - length), 0.0])   # world, at zero angles
                body = self._body(spec, child)
                body.pos = np.asarray(body.pos, float) + rot_parent.T @ shift
        # ---- link inertials ----
        for i, link in enumerate(zero['links']):
            keys = (f'm{i + 1}', f'l{i + 1}', f'lc{i + 1}', f'I{i + 1}')
            if not any(k in o for k in keys):
                continue
            m, com, inertia = link['mass'], link['com'], link['inertia']
            r = com - zero['anchor'][i]                         # joint -> com, world
            pivot = inertia[2, 2] + m * (r[0] ** 2 + r[1] ** 2)   # about the joint axis
            m_new = o.get(keys[0], m)
            length_ratio = o.get(keys[1], lengths[i]) / lengths[i]
            r_new = np.array([r[0], -o.get(keys[2], -r[1]), r[2]])
            pivot_new = o.get(keys[3], pivot * (m_new / m) * length_ratio ** 2)
            izz = pivot_new - m_new * (r_new[0] ** 2 + r_new[1] ** 2)
            if izz <= 1e-9 * max(pivot_new, 1e-12):
                raise ConfigError(
                    f"plant.{keys[2]} = {-r_new[1]:g} with the link's moment of inertia "
                    f'{pivot_new:.4g} kg m^2 about its joint (plant.{keys[0]} = {m_new:g}): '
                    f'the centre of mass cannot lie that far out (needs {keys[2]} < '
                    f'{math.sqrt(pivot_new / m_new - r_new[0] ** 2):.4g} m)')
            inertia_new = _with_zz(inertia * (m_new / m), izz)
            rot = link['xmat']                                   # body frame in world
            body = self._body(spec, link['name'])
            body.mass = m_new
            body.ipos = rot.T @ (zero['anchor'][i] + r_new - link['xpos'])
            j = rot.T @ inertia_new @ rot
            body.fullinertia = [j[0, 0], j[1, 1], j[2, 2], j[0, 1], j[0, 2], j[1, 2]]
            body.explicitinertial = True

    def _equivalent_arm(self) -> ArmParams:
        """Return the package model's parameters of everything that moves (payload included)."""
        m, mj = self.model, self._mj
        data = mj.MjData(m)
        mj.mj_kinematics(m, data)
        anchors = [data.xanchor[self._joint_id(n)] for n in ('joint1', 'joint2')]
        tip = data.xpos[mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, self._urdf.tip)]
        lengths = [anchors[0][1] - anchors[1][1], anchors[1][1] - tip[1]]
        values = {}
        for i, link in enumerate((self._urdf.link1, self._urdf.link2)):
            b = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, link)
            group = [k for k in range(m.nbody) if m.body_weldid[k] == b]
            mass = sum(float(m.body_mass[k]) for k in group)
            pivot = 0.0
            moment = np.zeros(3)
            for k in group:
                rot = data.ximat[k].reshape(3, 3)
                r = data.xipos[k] - anchors[i]
                zz = (rot @ np.diag(m.body_inertia[k]) @ rot.T)[2, 2]
                pivot += zz + m.body_mass[k] * (r[0] ** 2 + r[1] ** 2)
                moment += m.body_mass[k] * r
            values.update({f'm{i + 1}': mass, f'lc{i + 1}': float(-moment[1] / mass),
                           f'l{i + 1}': float(lengths[i]), f'I{i + 1}': float(pivot)})
        return ArmParams(g=self.g, **values)

    # ---- simulation ----

    def _load(self, x, tau) -> None:
        mj, d = self._mj, self._data
        x = np.asarray(x, float).reshape(NX)
        tau = np.asarray(tau, float).reshape(NU)
        mj.mj_resetData(self.model, d)
        d.qpos[self._qpos] = x[:2]
        d.qvel[self._dofs] = x[2:]
        d.qfrc_applied[self._dofs] = tau

    def _state(self) -> np.ndarray:
        d = self._data
        return np.concatenate([d.qpos[self._qpos], d.qvel[self._dofs]])

    def integrate(self, x, tau, duration: float) -> np.ndarray:
        """State after `duration` s from x = [theta1, theta2, omega1, omega2] under torques tau."""
        if duration <= 0:
            return np.asarray(x, float).reshape(NX).copy()
        n = max(1, math.ceil(duration / self.timestep - 1e-9))
        self.model.opt.timestep = duration / n
        self._load(x, tau)
        self._mj.mj_step(self.model, self._data, nstep=n)
        out = self._state()
        if not np.all(np.isfinite(out)):
            raise FloatingPointError(f'MuJoCo plant state became non-finite from x = '
                                     f'{np.asarray(x).tolist()}, tau = {np.asarray(tau).tolist()}')
        return out

    def accelerations(self, x, tau) -> np.ndarray:
        """Return the joint accelerations [rad/s^2], shape (2,), at x under torques tau."""
        self._load(x, tau)
        self._mj.mj_forward(self.model, self._data)
        return self._data.qacc[self._dofs].copy()

    def __repr__(self) -> str:
        """Say which file, which extras."""
        return (f'MujocoEngine({str(self.urdf)!r}, overrides={self.overrides}, '
                f'damping={self.damping.tolist()}, friction={self.friction.tolist()}, '
                f'payload={self.payload}, timestep={self.timestep})')


def _with_zz(inertia: np.ndarray, izz: float) -> np.ndarray:
    """
    Return a physical inertia tensor (world axes) with the given zz entry, near `inertia`.

    Planar motion about z sees only zz; the other entries only have to stay a valid tensor
    (the triangle inequality MuJoCo checks). A smaller zz scales the whole tensor; a larger
    one adds a ring about z (zz + d, xx and yy + d/2), both of them physical.
    """
    zz = inertia[2, 2]
    if izz <= zz:
        return inertia * (izz / zz)
    return inertia + (izz - zz) * 0.5 * (np.eye(3) + np.diag([0.0, 0.0, 1.0]))
