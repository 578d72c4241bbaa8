# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""ament_python package setup for arm2dof_mpc."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'arm2dof_mpc'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'arm2dof_tools', 'arm2dof_tools.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/urdf', glob('urdf/*.urdf')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='arm2dof_mpc maintainers',
    maintainer_email='arm2dof-mpc@example.com',
    description=('Nonlinear MPC swing-up of a two-link arm past two round objects '
                 '(CasADi + IPOPT).'),
    license='Apache-2.0',
    # colcon test runs pytest when setup.py names it as a test dependency (else unittest);
    # mujoco: the optional plant engine (plant_engine: mujoco, sim/mujoco_engine.py),
    # oldest version tested 3.14.0 (requirements.txt pins what `make venv` installs)
    extras_require={'test': ['pytest'], 'mujoco': ['mujoco>=3.14']},
    entry_points={
        'console_scripts': [
            'sim_node = arm2dof_mpc.ros.sim_node:main',
            'mpc_node = arm2dof_mpc.ros.mpc_node:main',
            'arm2dof = arm2dof_mpc.commands.cli:main',
        ],
    },
)
