# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The MuJoCo engine against the package's model: accelerations, friction, payload, overrides."""

from __future__ import annotations

from pathlib import Path
import sys

from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params, ArmParams
from arm2dof_mpc.errors import ConfigError
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / 'urdf' / 'arm2dof.urdf'
SKIP = 'MuJoCo is an optional extra (pip install "arm2dof_mpc[mujoco]"): not installed'


@pytest.fixture(scope='module')
def engine_cls():
    """MujocoEngine; the tests that need MuJoCo skip without it."""
    pytest.importorskip('mujoco', reason=SKIP)
    from arm2dof_mpc.sim.mujoco_engine import MujocoEngine

    return MujocoEngine


@pytest.fixture(scope='module')
def engine(engine_cls):
    """Return the engine of the package's URDF as it is."""
    return engine_cls(URDF)


def write_urdf(tmp_path: Path, *, joint_type: str = 'revolute', axis: str = '0 0 1',
               dynamics=(('0.05', '0.1'), ('0.02', '0.15')), root: str = 'world',
               elbow: str = '0 -1.0 0', tip: bool = True, inertial2: bool = True,
               names=('joint1', 'joint2'), extra: str = '') -> Path:
    """Write a two-link URDF like the package's (Table I) with the given variations."""
    def dyn(i: int) -> str:
        if dynamics is None:
            return ''
        damping, friction = dynamics[i]
        return f'<dynamics damping="{damping}" friction="{friction}"/>'

    def link(name: str, with_inertial: bool = True) -> str:
        inertial = ('<inertial><origin xyz="0 -0.5 0"/><mass value="1.0"/>'
                    '<inertia ixx="0.0833333333" ixy="0" ixz="0" iyy="0.0003125" iyz="0" '
                    'izz="0.0833333333"/></inertial>') if with_inertial else ''
        geometry = ('<collision><origin xyz="0 -0.5 0" rpy="1.5707963268 0 0"/><geometry>'
                    '<mesh filename="package://nowhere/link.stl"/></geometry></collision>')
        return f'<link name="{name}">{inertial}{geometry}</link>'

    tip_xml = ('<joint name="tip_joint" type="fixed"><parent link="link2"/><child link="tip"/>'
               '<origin xyz="0 -1.0 0"/></joint><link name="tip"/>') if tip else ''
    text = f"""<?xml version="1.0"?>
<robot name="fixture">
  <link name="{root}"/>
  <joint name="{names[0]}" type="{joint_type}">
    <parent link="{root}"/><child link="link1"/><origin xyz="0 0 0.3"/>
    <axis xyz="{axis}"/><limit lower="-1" upper="1" effort="10" velocity="2.5"/>{dyn(0)}
  </joint>
  {link('link1')}
  <joint name="{names[1]}" type="{joint_type}">
    <parent link="link1"/><child link="link2"/><origin xyz="{elbow}"/>
    <axis xyz="{axis}"/><limit lower="-1" upper="1" effort="10" velocity="2.5"/>{dyn(1)}
  </joint>
  {link('link2', inertial2)}
  {tip_xml}
  {extra}
</robot>
"""
    path = tmp_path / 'arm.urdf'
    path.write_text(text)
    return path


def random_cases(n: int, seed: int, speed: float = 10.0, min_speed: float = 0.0):
    """Yield n random states (angles several turns, speeds of either sign) and torques."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        w = rng.uniform(min_speed, speed, 2) * rng.choice([-1.0, 1.0], 2)
        yield np.r_[rng.uniform(-3 * np.pi, 3 * np.pi, 2), w], rng.uniform(-10, 10, 2)


def test_accelerations_match_the_model(engine):
    """On the package's URDF MuJoCo's joint accelerations are the model's (Table I)."""
    worst = 0.0
    for x, u in random_cases(500, seed=1):
        qdd = engine.accelerations(x, u)
        worst = max(worst, float(np.max(np.abs(qdd - model.forward_dynamics(x, u)[2:]))))
    assert worst <= 1e-6
    arm = engine.arm
    for name in ('m1', 'm2', 'l1', 'l2', 'lc1', 'lc2', 'g', 'I1', 'I2'):
        assert getattr(arm, name) == pytest.approx(getattr(ArmParams(), name), abs=1e-9), name


def test_integrate_is_the_rk4_plant(engine):
    """Integrated over a swing, MuJoCo's RK4 at 1 ms is the package's RK4 at 1 ms."""
    x_mj = x_rk = np.zeros(4)
    for k in range(20):   # 2 s of a torque held per 0.1 s sample
        u = np.array([6.0 * np.sin(1.7 * k * 0.1) + 2.0, 4.0 * np.cos(2.9 * k * 0.1)])
        x_mj = engine.integrate(x_mj, u, 0.1)
        for _ in range(100):
            x_rk = model.rk4_step(x_rk, u, 1e-3, engine.arm)
    assert np.max(np.abs(x_rk[2:])) > 3.0   # it did swing
    np.testing.assert_allclose(x_mj, x_rk, atol=1e-9)
    # a duration that is no multiple of the step: ceil(duration / timestep) equal steps
    x = np.array([0.3, -0.2, 1.0, -2.0])
    u = np.array([1.0, -0.5])
    x_rk = x
    for _ in range(38):
        x_rk = model.rk4_step(x_rk, u, 0.0375 / 38, engine.arm)
    np.testing.assert_allclose(engine.integrate(x, u, 0.0375), x_rk, atol=1e-12)
    np.testing.assert_array_equal(engine.integrate(x, u, 0.0), x)


def test_energy_is_conserved_without_friction(engine):
    """With zero torque and no friction the total energy stays put over 10 s."""
    x = np.array([2.0, -1.0, 1.5, 3.0])
    e0 = model.energy(x, engine.arm)
    drift = 0.0
    for _ in range(100):
        x = engine.integrate(x, np.zeros(2), 0.1)
        drift = max(drift, abs(model.energy(x, engine.arm) - e0))
    assert drift <= 1e-6 * (abs(e0) + 20.0)   # 20 J: the potential energy's range


def test_joint_limits_do_not_stop_the_arm(engine):
    """The URDF's +-2 pi limits are ignored: the arm winds on through several turns."""
    x = np.array([6.0, 0.0, 8.0, 0.0])   # 0.28 rad below the URDF's upper limit, at 8 rad/s
    for _ in range(10):
        x = engine.integrate(x, np.array([10.0, 0.0]), 0.1)
    assert x[0] > 4 * np.pi


def test_urdf_damping_and_friction_plus_the_arguments(engine_cls, tmp_path):
    """<dynamics damping friction> and the arguments act as -b omega and -c sign(omega)."""
    urdf = write_urdf(tmp_path)   # damping 0.05, 0.02; friction 0.1, 0.15
    b, c = np.array([0.1, 0.2]), np.array([0.3, 0.5])
    eng = engine_cls(urdf, viscous=b, coulomb=c)
    np.testing.assert_allclose(eng.urdf_damping, [0.05, 0.02])
    np.testing.assert_allclose(eng.urdf_friction, [0.1, 0.15])
    b_all, c_all = b + eng.urdf_damping, c + eng.urdf_friction
    np.testing.assert_allclose(eng.model.dof_damping, b_all)
    np.testing.assert_allclose(eng.model.dof_frictionloss, c_all)
    # MuJoCo's frictionloss is a soft constraint: the force is exactly c against the motion
    # once |omega| exceeds about |free acceleration| * (time constant 2 ms) / 2, i.e. about
    # 0.2 rad/s for the accelerations these states reach (|qdd| up to ~200 rad/s^2); from
    # 0.25 rad/s on only the solver's convergence separates it from the ideal model
    worst = 0.0
    for x, u in random_cases(500, seed=2, speed=8.0, min_speed=0.25):
        w = x[2:]
        ideal = model.forward_dynamics(x, u - b_all * w - c_all * np.sign(w), eng.arm)[2:]
        worst = max(worst, float(np.max(np.abs(eng.accelerations(x, u) - ideal))))
    assert worst <= 1e-6
    # viscous damping alone is exact at any speed
    visc = engine_cls(URDF, viscous=b)
    for x, u in random_cases(100, seed=3, speed=0.3):
        ideal = model.forward_dynamics(x, u - b * x[2:], visc.arm)[2:]
        np.testing.assert_allclose(visc.accelerations(x, u), ideal, atol=1e-9)


def test_friction_holds_the_arm_at_rest(engine_cls):
    """At rest, a torque below the Coulomb level barely moves the joint (static friction)."""
    eng = engine_cls(URDF, {'g': 0.0}, coulomb=(0.3, 0.5))   # no gravity to hold it
    free = engine_cls(URDF, {'g': 0.0})
    u = np.array([0.2, 0.3])
    x = eng.integrate(np.zeros(4), u, 1.0)
    x_free = free.integrate(np.zeros(4), u, 1.0)
    assert np.max(np.abs(x_free[:2])) > 0.1
    assert np.max(np.abs(x[:2])) < 1e-3 * np.max(np.abs(x_free[:2]))


def test_integrate_depends_on_its_arguments_only(engine_cls):
    """The same call gives the same state whatever ran before (solver warm start reset)."""
    eng = engine_cls(URDF, viscous=0.1, coulomb=0.2)
    x, u = np.array([1.0, 0.5, 0.05, -0.02]), np.array([3.0, -1.0])
    first = eng.integrate(x, u, 0.1)
    eng.integrate(np.array([-2.0, 1.0, 4.0, 3.0]), np.array([-9.0, 9.0]), 0.3)
    np.testing.assert_array_equal(eng.integrate(x, u, 0.1), first)


OVERRIDES = [
    ({'m2': 0.8}, 0.0), ({'m2': 1.2}, 0.0), ({'m1': 0.8}, 0.0), ({'m1': 1.2}, 0.0),
    ({'l2': 0.8, 'lc2': 0.4}, 0.0), ({'l2': 1.2, 'lc2': 0.6}, 0.0), ({'l1': 1.2}, 0.0),
    ({'lc1': 0.4}, 0.0), ({'lc2': 0.55}, 0.0), ({'g': 9.7}, 0.0), ({}, 0.2), ({}, 0.5),
    ({'m2': 0.8, 'l2': 1.2, 'lc2': 0.6, 'l1': 0.9, 'g': 9.0}, 0.2),
    ({'I1': 0.3, 'I2': 0.45}, 0.0), ({'m2': 1.2, 'lc2': 0.55, 'I2': 0.5}, 0.2)]


@pytest.mark.parametrize('overrides,payload', OVERRIDES)
def test_overrides_and_payload_match_the_model(engine_cls, overrides, payload):
    """Overrides and a tip payload give the package model of the equivalent arm."""
    eng = engine_cls(URDF, overrides, payload=payload)
    # the package's RK4 plant given the same plant.* values
    expected = ArmParams(**overrides).with_payload(payload)
    for name in ('m1', 'm2', 'l1', 'l2', 'lc1', 'lc2', 'g', 'I1', 'I2'):
        assert getattr(eng.arm, name) == pytest.approx(getattr(expected, name), abs=1e-8), name
    for x, u in random_cases(100, seed=4):
        np.testing.assert_allclose(eng.accelerations(x, u),
                                   model.forward_dynamics(x, u, expected)[2:], atol=1e-6)


def test_fixture_variants_load(engine_cls, tmp_path):
    """Continuous joints, a root link not named world, meshes that do not exist: all fine."""
    eng = engine_cls(write_urdf(tmp_path, joint_type='continuous', root='base_link',
                                dynamics=None))
    for x, u in random_cases(50, seed=5):
        np.testing.assert_allclose(eng.accelerations(x, u),
                                   model.forward_dynamics(x, u)[2:], atol=1e-6)
    np.testing.assert_array_equal(eng.damping, [0.0, 0.0])


@pytest.mark.parametrize('variant,message', [
    ({'names': ('shoulder', 'joint2')}, 'no joint named joint1'),
    ({'joint_type': 'prismatic'}, 'must be revolute or continuous'),
    ({'axis': '0 0 -1'}, r'turns about .* the package convention is \+z'),
    ({'elbow': '1.0 0 0'}, 'joint2 .* must lie straight below joint1'),
    ({'tip': False}, 'needs one fixed child link'),
    ({'inertial2': False}, 'link link2 has no <inertial>'),
    ({'dynamics': (('-0.1', '0'), ('0', '0'))}, 'joint joint1 <dynamics damping>'),
    ({'extra': '<link name="l3"/><joint name="j3" type="revolute"><parent link="link2"/>'
               '<child link="l3"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" '
               'effort="1" velocity="1"/></joint>'}, 'j3 are not fixed'),
])
def test_bad_urdf_is_named(engine_cls, tmp_path, variant, message):
    """A URDF that breaks the conventions gives a ConfigError naming the file and the problem."""
    path = write_urdf(tmp_path, **variant)
    with pytest.raises(ConfigError, match=message) as info:
        engine_cls(path)
    assert str(path) in str(info.value)


def test_bad_files_and_values_are_named(engine_cls, tmp_path):
    """A missing file, a non-URDF, a bad override or argument: one clear message each."""
    with pytest.raises(ConfigError, match='no such file'):
        engine_cls(tmp_path / 'missing.urdf')
    (tmp_path / 'bad.urdf').write_text('<robot><link name="a">')
    with pytest.raises(ConfigError, match='not a readable XML file'):
        engine_cls(tmp_path / 'bad.urdf')
    (tmp_path / 'other.xml').write_text('<mujoco/>')
    with pytest.raises(ConfigError, match=r'not a URDF \(root element <mujoco>'):
        engine_cls(tmp_path / 'other.xml')
    ghost = tmp_path / 'ghost.urdf'   # what MuJoCo's importer rejects comes with its reason
    ghost.write_text(URDF.read_text().replace('<parent link="world"/>', '<parent link="gh"/>'))
    with pytest.raises(ConfigError, match=f'plant_urdf {ghost}: MuJoCo cannot read it: .+'):
        engine_cls(ghost)
    flat = tmp_path / 'flat.urdf'   # izz > ixx + iyy: no physical body
    flat.write_text(URDF.read_text().replace('izz="0.0833333333"', 'izz="0.9"', 1))
    with pytest.raises(ConfigError, match=f'plant_urdf {flat}: MuJoCo cannot build the arm: .+'):
        engine_cls(flat)
    with pytest.raises(ConfigError, match="override 'tau_max': unknown; allowed: m1, m2"):
        engine_cls(URDF, {'tau_max': 5.0})
    with pytest.raises(ConfigError, match='plant.m2 = -1'):
        engine_cls(URDF, {'m2': -1.0})
    with pytest.raises(ConfigError, match='centre of mass cannot lie that far out'):
        engine_cls(URDF, {'lc1': 0.9})   # I1 = 1/3 about the pivot < m1 lc1^2
    with pytest.raises(ConfigError, match='viscous'):
        engine_cls(URDF, viscous=(-0.1, 0.0))
    with pytest.raises(ConfigError, match='coulomb'):
        engine_cls(URDF, coulomb=(0.1, 0.2, 0.3))
    with pytest.raises(ConfigError, match='payload'):
        engine_cls(URDF, payload=float('nan'))


def test_missing_mujoco_says_how_to_install(monkeypatch):
    """Without MuJoCo the engine says it is an optional extra and how to install it."""
    from arm2dof_mpc.sim.mujoco_engine import MujocoEngine

    monkeypatch.setitem(sys.modules, 'mujoco', None)   # import mujoco -> ImportError
    with pytest.raises(ConfigError, match='optional extra') as info:
        MujocoEngine(URDF)
    assert 'arm2dof_mpc[mujoco]' in str(info.value)
    assert 'python3-mujoco-pip' in str(info.value)


def test_default_urdf_is_the_package_one():
    """default_urdf() finds urdf/arm2dof.urdf, in a checkout or an install's share folder."""
    from arm2dof_mpc.sim.mujoco_engine import default_urdf

    path = default_urdf()
    assert path.name == 'arm2dof.urdf'
    assert path.read_text() == URDF.read_text()


def test_a_known_friction_is_on_the_package_urdfs_arm(engine_cls):
    """Known friction acts in the MuJoCo plant too, plant.* on top; a user's URDF keeps its own."""
    from arm2dof_mpc.config import Settings
    from arm2dof_mpc.sim.plant import make_plant

    s = Settings(plant_engine='mujoco').replace(
        viscous_friction=[0.1, 0.2], coulomb_friction=[0.3, 0.0],
        **{'plant.viscous_friction': [0.05, 0.05]})
    eng = make_plant(s).engine
    np.testing.assert_allclose(eng.damping - eng.urdf_damping, [0.15, 0.25])
    np.testing.assert_allclose(eng.friction - eng.urdf_friction, [0.3, 0.0])
    own = make_plant(s.replace(plant_urdf=str(URDF))).engine
    np.testing.assert_allclose(own.damping - own.urdf_damping, [0.05, 0.05])


def test_a_known_payload_is_on_the_package_urdfs_arm(engine_cls):
    """A known payload loads the MuJoCo plant too: its arm is the controller's."""
    from arm2dof_mpc.config import Settings
    from arm2dof_mpc.sim.plant import make_plant

    s = Settings(plant_engine='mujoco').replace(payload=0.2)
    eng = make_plant(s).engine
    arm = arm_params(s.arm)
    for name in ('m2', 'lc2', 'I2'):
        assert getattr(eng.arm, name) == pytest.approx(getattr(arm, name), abs=1e-8), name
    for x, u in random_cases(20, seed=5):
        np.testing.assert_allclose(eng.accelerations(x, u),
                                   model.forward_dynamics(x, u, arm)[2:], atol=1e-6)
