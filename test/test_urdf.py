# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""urdf/arm2dof.urdf against ArmParams and the limits: joints, axes, lengths, masses, inertias."""

from __future__ import annotations

import math
from pathlib import Path
import runpy
import xml.etree.ElementTree as ET

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
import numpy as np
import pytest
import setuptools

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / 'urdf' / 'arm2dof.urdf'


@pytest.fixture(scope='module')
def robot() -> ET.Element:
    """Parse the URDF once."""
    return ET.parse(URDF).getroot()


def _vec(elem: ET.Element | None, attr: str) -> np.ndarray:
    if elem is None or elem.get(attr) is None:
        return np.zeros(3)
    return np.array([float(v) for v in elem.get(attr).split()])


def _joint(robot: ET.Element, name: str) -> ET.Element:
    found = [j for j in robot.findall('joint') if j.get('name') == name]
    assert len(found) == 1, f'joint {name} appears {len(found)} times'
    return found[0]


def _link(robot: ET.Element, name: str) -> ET.Element:
    found = [link for link in robot.findall('link') if link.get('name') == name]
    assert len(found) == 1, f'link {name} appears {len(found)} times'
    return found[0]


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_joints_and_tree(robot):
    """Two revolute joints about +z (world -> link1 -> link2) and a fixed tip frame."""
    p = model.ArmParams()
    s = Settings()
    assert robot.get('name') == 'arm2dof'
    revolute = [j.get('name') for j in robot.findall('joint') if j.get('type') == 'revolute']
    assert revolute == ['joint1', 'joint2']
    chain = {j.get('name'): (j.find('parent').get('link'), j.find('child').get('link'))
             for j in robot.findall('joint')}
    assert chain == {'joint1': ('world', 'link1'), 'joint2': ('link1', 'link2'),
                     'tip_joint': ('link2', 'tip')}
    assert _joint(robot, 'tip_joint').get('type') == 'fixed'
    for name in ('joint1', 'joint2'):
        j = _joint(robot, name)
        assert np.allclose(_vec(j.find('axis'), 'xyz'), [0, 0, 1])
        assert np.allclose(_vec(j.find('origin'), 'rpy'), 0.0)
        limit = j.find('limit')
        assert float(limit.get('effort')) == pytest.approx(s.problem.tau_max)
        assert float(limit.get('velocity')) == pytest.approx(s.problem.omega_max)
    assert np.allclose(_vec(_joint(robot, 'joint1').find('origin'), 'xyz'), 0.0)
    assert np.allclose(_vec(_joint(robot, 'joint2').find('origin'), 'xyz'), [0, -p.l1, 0])
    assert np.allclose(_vec(_joint(robot, 'tip_joint').find('origin'), 'xyz'), [0, -p.l2, 0])


@pytest.mark.parametrize('link, m, lc, length, inertia', [
    ('link1', 'm1', 'lc1', 'l1', 'I1'), ('link2', 'm2', 'lc2', 'l2', 'I2')])
def test_links_match_table_one(robot, link, m, lc, length, inertia):
    """Mass, centre of mass, izz (pivot inertia minus m lc^2) and the drawn length."""
    p = model.ArmParams()
    elem = _link(robot, link)
    inertial = elem.find('inertial')
    assert float(inertial.find('mass').get('value')) == pytest.approx(getattr(p, m))
    assert np.allclose(_vec(inertial.find('origin'), 'xyz'), [0, -getattr(p, lc), 0])
    tensor = {k: float(v) for k, v in inertial.find('inertia').attrib.items()}
    izz_com = getattr(p, inertia) - getattr(p, m) * getattr(p, lc) ** 2
    assert tensor['izz'] == pytest.approx(izz_com, rel=1e-8)
    assert izz_com == pytest.approx(getattr(p, m) * getattr(p, length) ** 2 / 12.0)
    assert tensor['ixy'] == tensor['ixz'] == tensor['iyz'] == 0.0
    ixx, iyy, izz = tensor['ixx'], tensor['iyy'], tensor['izz']
    assert min(ixx, iyy, izz) > 0 and ixx + iyy >= izz and iyy + izz >= ixx  # physical
    for tag in ('visual', 'collision'):
        cyl = elem.find(f'{tag}/geometry/cylinder')
        assert float(cyl.get('length')) == pytest.approx(getattr(p, length))
        assert np.allclose(_vec(elem.find(f'{tag}/origin'), 'xyz'),
                           [0, -getattr(p, length) / 2, 0])


@pytest.mark.parametrize('q', [(0.0, 0.0), (math.pi, 0.0), (0.7, -1.3), (-2.0, 2.5)])
def test_forward_kinematics_match_the_model(robot, q):
    """Compose the URDF transforms: elbow and tip where model.elbow / model.tip put them."""
    p = model.ArmParams()
    o1 = _vec(_joint(robot, 'joint1').find('origin'), 'xyz')
    o2 = _vec(_joint(robot, 'joint2').find('origin'), 'xyz')
    o3 = _vec(_joint(robot, 'tip_joint').find('origin'), 'xyz')
    r1 = _rot_z(q[0])
    r2 = r1 @ _rot_z(q[1])
    elbow = o1 + r1 @ o2
    tip = elbow + r2 @ o3
    assert np.allclose(elbow[:2], model.elbow(q[0], p), atol=1e-9)
    assert np.allclose(tip[:2], model.tip(q[0], q[1], p), atol=1e-9)
    assert elbow[2] == tip[2] == 0.0


def test_installed_under_share(monkeypatch):
    """setup.py installs the URDF into share/arm2dof_mpc/urdf (ros2 pkg prefix finds it)."""
    captured = {}
    monkeypatch.setattr(setuptools, 'setup', lambda **kw: captured.update(kw))
    monkeypatch.chdir(ROOT)
    runpy.run_path(str(ROOT / 'setup.py'))
    assert ('share/arm2dof_mpc/urdf', ['urdf/arm2dof.urdf']) in captured['data_files']
