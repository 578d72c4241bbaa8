# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
MuJoCo as the plant's engine against the package's own RK4 plant: accuracy and speed.

A swing driven by a torque profile held over 0.1 s samples (the controller's zero-order hold)
for `--duration` s from hanging, no friction: the package's plant (RK4 at plant_dt = 1 ms,
`sim/plant.py`), the MuJoCo engine (`sim/mujoco_engine.py`) with each integrator at
1 ms, both against a reference (the package's RK4 at 1/20 of the step). Then the wall time
per simulated second of each, in 0.1 s calls as the plant makes them. Figures, not a test.
Usage: python benchmarks/bench_mujoco_engine.py [--duration 5] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
import time

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import ArmParams
from arm2dof_mpc.sim.plant import make_plant, Rk4Engine
import numpy as np

SAMPLE = 0.1   # [s] the controller's sample time (torque held)
STEP = 1e-3    # [s] plant_dt


PROFILES = {'hard': 1.0, 'moderate': 0.4}   # torque scale of the swing
_scale = [1.0]


def torques(t: float) -> np.ndarray:
    """Return a swing: large, changing torques on both joints (within 10 N m)."""
    return _scale[0] * np.array([8.0 * np.sin(2.1 * t) + 2.0, 6.0 * np.cos(3.3 * t)])


def run_rk4_plant(arm: ArmParams, n: int) -> tuple[np.ndarray, float]:
    """Run the package's RK4 plant (the model `arm`) over n samples: states, wall time [s]."""
    if arm == ArmParams():
        plant = make_plant(Settings(plant_dt=STEP), noise=False)
    else:   # the URDF's values as MuJoCo loaded them: the RK4 engine alone
        return run_engine(Rk4Engine(arm, STEP), n)
    xs = [plant.x.copy()]
    start = time.perf_counter()
    for k in range(n):
        plant.set_torque(torques(k * SAMPLE))
        xs.append(plant.advance(SAMPLE).copy())
    return np.array(xs), time.perf_counter() - start


def run_engine(engine, n: int) -> tuple[np.ndarray, float]:
    """Run an engine (MuJoCo, RK4) over n samples: states and wall time [s]."""
    x = np.zeros(4)
    xs = [x]
    start = time.perf_counter()
    for k in range(n):
        x = engine.integrate(x, torques(k * SAMPLE), SAMPLE)
        xs.append(x)
    return np.array(xs), time.perf_counter() - start


def reference(arm: ArmParams, n: int, sub: int = 20) -> np.ndarray:
    """Integrate with the package's RK4 at STEP / sub: the reference trajectory."""
    x = np.zeros(4)
    xs = [x]
    for k in range(n):
        u = torques(k * SAMPLE)
        for _ in range(round(SAMPLE / STEP) * sub):
            x = model.rk4_step(x, u, STEP / sub, arm)
        xs.append(x)
    return np.array(xs)


def errors(a: np.ndarray, b: np.ndarray) -> str:
    """Largest angle and speed differences."""
    d = np.abs(a - b)
    return f'angles {np.max(d[:, :2]):9.2e} rad   speeds {np.max(d[:, 2:]):9.2e} rad/s'


def main() -> int:
    """Print the accuracy and speed tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--duration', type=float, default=5.0)
    parser.add_argument('--repeats', type=int, default=5)
    args = parser.parse_args()
    try:
        import mujoco
        from arm2dof_mpc.sim.mujoco_engine import default_urdf, MujocoEngine
    except ImportError as exc:
        print(f'MuJoCo not installed ({exc}): nothing to measure')
        return 0
    arm = ArmParams()
    n = round(args.duration / SAMPLE)
    engines = {}
    for name in ('RK4', 'EULER', 'IMPLICITFAST'):
        e = MujocoEngine(default_urdf(), timestep=STEP)
        e.model.opt.integrator = getattr(mujoco.mjtIntegrator, f'mjINT_{name}')
        engines[f'MuJoCo {name} 1 ms'] = e
    loaded = engines['MuJoCo RK4 1 ms'].arm   # the URDF's values as MuJoCo read them
    print(f'# MuJoCo {mujoco.__version__}; the URDF as loaded: '
          f'I1 - 1/3 = {loaded.I1 - 1 / 3:.1e}, I2 - 1/3 = {loaded.I2 - 1 / 3:.1e} kg m^2 '
          '(10 digits in the file)')
    for profile, scale in PROFILES.items():
        _scale[0] = scale
        ref = reference(arm, n)
        rk4, _ = run_rk4_plant(arm, n)
        rk4_loaded, _ = run_rk4_plant(loaded, n)
        print(f'## {profile} swing, {args.duration:g} s from hanging, no friction, largest '
              f'|omega| {np.max(np.abs(ref[:, 2:])):.1f} rad/s')
        print(f'{"package RK4 plant 1 ms":<24} vs reference         {errors(rk4, ref)}')
        for name, e in engines.items():
            xs, _ = run_engine(e, n)
            print(f'{name:<24} vs reference         {errors(xs, ref)}')
            print(f'{name:<24} vs RK4 plant         {errors(xs, rk4)}')
            if 'RK4' in name:
                print(f'{name:<24} vs RK4 plant, loaded {errors(xs, rk4_loaded)}')
    print(f'# wall time per simulated second (median of {args.repeats}, 0.1 s calls)')
    rows = {'package RK4 plant 1 ms': lambda: run_rk4_plant(arm, n)[1]}
    rows.update({name: (lambda e=e: run_engine(e, n)[1]) for name, e in engines.items()})
    for name, fn in rows.items():
        times = [fn() for _ in range(args.repeats)]
        per_s = float(np.median(times)) / args.duration
        print(f'{name:<23} {1e3 * per_s:7.2f} ms per s   {1e3 * per_s * SAMPLE:6.3f} ms per '
              f'{SAMPLE:g} s sample')
    return 0


if __name__ == '__main__':
    sys.exit(main())
