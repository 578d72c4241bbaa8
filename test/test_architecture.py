# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The module map of doc/design.md holds: layers, no import cycle, no ROS in the control core."""

from __future__ import annotations

import ast
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'arm2dof_mpc'
DESIGN = ROOT / 'doc' / 'design.md'

# which layer may import which (the top-level modules config, errors, topics, model: anyone)
LAYERS = {
    'control': {'control'},
    'sim': {'control', 'sim'},
    'runs': {'control', 'sim', 'runs'},
    'ros': {'control', 'sim', 'runs', 'ros'},
    'commands': {'control', 'sim', 'runs', 'ros', 'commands'},
}
TOP = {'arm2dof_mpc', 'arm2dof_mpc.config', 'arm2dof_mpc.errors', 'arm2dof_mpc.topics',
       'arm2dof_mpc.model', 'arm2dof_mpc.paper'}
# ... except the model itself, for model.py (its public alias) alone
FOUNDATION = {'arm2dof_mpc.control.model'}
FOUNDATION_USERS = {'arm2dof_mpc.model'}
# the subsystems of control/ (doc/design.md): which others each may import; the arm model
# (control/model.py) is everyone's, the simulated plant (sim/) may import nothing else of it
SUBSYSTEMS = {
    'model': set(),
    'problem': {'model'},
    'solvers': {'model', 'problem'},
    'estimation': {'model', 'solvers'},
    'feedback': {'model', 'problem', 'solvers'},
    'open_loop': {'model', 'problem', 'solvers'},
    'mpc': {'model', 'problem', 'solvers', 'estimation', 'feedback'},
    'loop': {'model', 'problem', 'solvers', 'estimation', 'feedback', 'mpc'},
}
SIM_MAY_IMPORT = {'model'}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(ROOT).with_suffix('').parts
        name = '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)
        out[name] = path
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Package modules imported anywhere in a file (function-level imports included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f'{node.module}.{a.name}' for a in node.names]
        else:
            continue
        found.update(n for n in names if n in modules and n.startswith('arm2dof_mpc'))
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, modules) - {name} for name, path in modules.items()}


def _layer(name: str) -> str | None:
    parts = name.split('.')
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and name not in TOP) else None


def test_no_import_cycle():
    """No module of the package imports (directly or not) a module that imports it."""
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f'import cycles: {cycles}'


def test_layers_import_only_downwards():
    """Layers import downwards only (control, runs, ros, commands); top level: the model only."""
    bad = []
    for name, deps in _graph().items():
        layer = _layer(name)
        allowed = LAYERS.get(layer, set()) if layer else set()
        for dep in deps:
            dep_layer = _layer(dep)
            if dep_layer is not None and dep_layer not in allowed and not (
                    name in FOUNDATION_USERS and dep in FOUNDATION):
                bad.append(f'{name} -> {dep}')
    assert not bad, bad


def _subsystem(name: str) -> str | None:
    """Return the control subsystem of a module (`arm2dof_mpc.control.mpc.variants`: mpc)."""
    parts = name.split('.')
    return parts[2] if len(parts) > 2 and parts[1] == 'control' else None


def test_control_subsystems_import_only_downwards():
    """Each control subsystem imports only those below it (doc/design.md); sim: the model."""
    bad = []
    for name, deps in _graph().items():
        if name.startswith('arm2dof_mpc.sim'):
            allowed, own = SIM_MAY_IMPORT, None
        elif (own := _subsystem(name)) is not None:
            allowed = SUBSYSTEMS[own]
        else:
            continue
        for dep in deps:
            sub = _subsystem(dep)
            if sub is not None and sub != own and sub not in allowed:
                bad.append(f'{name} -> {dep}')
    assert set(SUBSYSTEMS) == {_subsystem(n) for n in _modules() if _subsystem(n)}
    assert not bad, bad


@pytest.mark.parametrize('layer', ['control', 'sim', 'runs'])
def test_layer_imports_without_rclpy(layer):
    """Every module of the control core (and of the run files) imports without rclpy."""
    names = sorted(n for n in _modules() if _layer(n) == layer) + sorted(TOP)
    code = ('import sys\n' + ''.join(f'import {n}\n' for n in names)
            + "ros = sorted(m for m in sys.modules if m.split('.')[0] in "
              "('rclpy', 'rcl_interfaces', 'rosidl_parser'))\n"
              'print(ros)\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]', out.stdout


def test_design_document_maps_every_module():
    """Each package module is named in the module map of doc/design.md."""
    text = DESIGN.read_text()
    missing = [name for name, path in _modules().items()
               if path.name != '__init__.py' and f'`{path.relative_to(PACKAGE)}`' not in text]
    assert not missing, f'add to the module map of {DESIGN.name}: {missing}'


def test_installed_package_has_no_development_tooling(tmp_path):
    """What setup.py installs holds the package (nodes, commands), not the harness or tests."""
    subprocess.run([sys.executable, 'setup.py', '-q', 'build', '--build-base', str(tmp_path / 'b'),
                    'build_py', '--build-lib', str(tmp_path / 'lib')], check=True, timeout=300,
                   capture_output=True, cwd=ROOT)
    names = [str(p.relative_to(tmp_path / 'lib')) for p in (tmp_path / 'lib').rglob('*.py')]
    assert 'arm2dof_mpc/ros/mpc_node.py' in names
    assert 'arm2dof_mpc/commands/cli.py' in names
    assert not [n for n in names if not n.startswith('arm2dof_mpc/')], names


# ---------------------------------------------------------------------------
# one home each: the problem's parameter layout, plant construction; function size
# ---------------------------------------------------------------------------

LAYOUT_HOME = 'arm2dof_mpc/control/problem/parameters.py'
LAYOUT_OWNER = 'arm2dof_mpc/control/problem/transcription.py'  # builds the one layout
PLANT_FACTORY = 'arm2dof_mpc/sim/plant.py'
PLANT_CLASSES = ('SimulatedArm',)                 # nowhere but in the factory
ENGINE_CLASSES = ('Rk4Engine', 'MujocoEngine')    # in the package: only in the factory too
MAX_FUNCTION_LINES = 60


def _sources() -> dict[str, str]:
    """Return the sources of the package, benchmarks and tooling (tests build parts freely)."""
    out = {}
    for folder in ('arm2dof_mpc', 'benchmarks', 'arm2dof_tools'):
        for path in sorted((ROOT / folder).rglob('*.py')):
            out[str(path.relative_to(ROOT))] = path.read_text()
    return out


def _called(node: ast.AST) -> str | None:
    """Return the name a call calls (`f(...)`, `mod.f(...)`), else None."""
    if isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Name):
            return f.id
        return f.attr if isinstance(f, ast.Attribute) else None
    return None


def layout_violations(name: str, source: str) -> list[str]:
    """Places in one file that define the NLP's parameter layout outside its home module."""
    from arm2dof_mpc.control.problem.parameters import FIELDS

    if name == LAYOUT_HOME:
        return []
    bad = []
    for node in ast.walk(ast.parse(source)):
        called = _called(node)
        if called == 'sym' and node.args and isinstance(node.args[0], ast.Constant) \
                and node.args[0].value in FIELDS:
            bad.append(f'{name}:{node.lineno}: a symbol of the parameter {node.args[0].value!r}')
        if called == 'ParameterLayout' and name != LAYOUT_OWNER:
            bad.append(f'{name}:{node.lineno}: a ParameterLayout of its own')
        targets = (node.targets if isinstance(node, ast.Assign) else
                   [node.target] if isinstance(node, (ast.AnnAssign, ast.AugAssign)) else [])
        for t in targets:
            tname = t.attr if isinstance(t, ast.Attribute) else getattr(t, 'id', None)
            if tname in ('p_index', 'p_sym', 'FIELDS'):
                bad.append(f'{name}:{node.lineno}: defines {tname}')
    return bad


def plant_violations(name: str, source: str) -> list[str]:
    """Places in one file that construct a plant (or, in the package, an engine) elsewhere."""
    if name == PLANT_FACTORY:
        return []
    banned = PLANT_CLASSES + (ENGINE_CLASSES if name.startswith('arm2dof_mpc/') else ())
    return [f'{name}:{node.lineno}: {_called(node)}(...) outside make_plant'
            for node in ast.walk(ast.parse(source)) if _called(node) in banned]


def test_parameter_layout_lives_in_one_module():
    """Only problem/parameters.py lays out the NLP's parameters (transcription.py builds one)."""
    bad = [v for name, src in _sources().items() for v in layout_violations(name, src)]
    assert not bad, bad
    # the check itself finds the ways the layout was once defined elsewhere
    assert layout_violations('x.py', "Q = ca.SX.sym('Q', 4, 4)")
    assert layout_violations('x.py', 'self.p_index = {}')
    assert layout_violations('x.py', 'lay = ParameterLayout(20, 2, 6)')


def test_plants_are_built_by_the_factory():
    """Check that SimulatedArm (and the package's engines) are built by sim/plant.py only."""
    bad = [v for name, src in _sources().items() for v in plant_violations(name, src)]
    assert not bad, bad
    assert plant_violations('x.py', 'p = SimulatedArm(engine, x0, 10.0, std)')
    assert plant_violations('arm2dof_mpc/runs/x.py', 'e = plant.Rk4Engine(arm)')
    assert not plant_violations('benchmarks/x.py', 'e = Rk4Engine(arm)')  # engine benchmarks


def test_no_function_is_longer_than_60_lines():
    """Every function and method of the package fits in 60 lines."""
    long = []
    for path in sorted(PACKAGE.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f'{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n}')
    assert not long, long


# ---------------------------------------------------------------------------
# one owner per setting: read through its group, each default declared once
# ---------------------------------------------------------------------------

def test_settings_are_read_through_their_group():
    """A flat read (`s.horizon`) fails and says where the field lives; the group read works."""
    from arm2dof_mpc.config import Settings

    s = Settings(horizon=30)
    assert s.problem.horizon == 30 and s.get('horizon') == 30
    with pytest.raises(AttributeError, match=r'settings\.problem\.horizon'):
        s.horizon  # noqa: B018
    with pytest.raises(AttributeError, match=r"settings\.get\('plant\.m2'\)"):
        s.plant_m2  # noqa: B018


def _norm(v):
    if isinstance(v, (list, tuple)):
        return tuple(float(x) for x in v)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v


def repeated_defaults(name: str, source: str, defaults: dict) -> list[str]:
    """Dataclass fields of a file whose literal default repeats a parameter's default."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.ClassDef)
                and any('dataclass' in ast.unparse(d) for d in node.decorator_list)):
            continue
        for st in node.body:
            if not (isinstance(st, ast.AnnAssign) and st.value is not None
                    and isinstance(st.target, ast.Name)):
                continue
            try:
                v = _norm(ast.literal_eval(st.value))
            except ValueError:
                continue   # not a literal (a constant of the table, a factory)
            if v is None or v is False or v == 0.0:
                continue   # 'off' defaults say nothing of the table
            last = st.target.id.split('_')[-1]
            for param, d in defaults.items():
                if param.split('.')[-1].split('_')[-1] == last and _norm(d) == v:
                    bad.append(f'{name}:{st.lineno} {node.name}.{st.target.id} = {v!r} '
                               f'repeats the default of {param}')
    return bad


def test_no_settings_default_is_declared_twice():
    """No dataclass outside config.py repeats a default of the parameter table."""
    from arm2dof_mpc.config import Settings

    defaults = Settings().to_dict()
    bad = [v for path in sorted(PACKAGE.rglob('*.py')) if path.name != 'config.py'
           for v in repeated_defaults(str(path.relative_to(ROOT)), path.read_text(), defaults)]
    assert not bad, bad
    # the check finds the ways a default was once repeated
    assert repeated_defaults('x.py', '@dataclass\nclass L:\n    trip_speed: float = 5.0\n',
                             defaults)
    assert not repeated_defaults('x.py', '@dataclass\nclass L:\n    trip_speed: float\n',
                                 defaults)


def test_config_imports_no_layer():
    """config.py (the parameter table) imports no layer of the package: nothing but the top."""
    deps = _graph()['arm2dof_mpc.config']
    assert deps <= TOP, deps


def test_the_control_loop_takes_any_estimator_of_the_protocol():
    """The loop is typed with the Estimator protocol, which the package's EKF implements."""
    import typing

    from arm2dof_mpc.config import Settings
    from arm2dof_mpc.control.estimation.estimate import Estimator
    from arm2dof_mpc.control.estimation.estimator import StateEstimator
    from arm2dof_mpc.control.loop import control_loop

    hints = typing.get_type_hints(control_loop.ControlLoop.__init__,
                                  vars(control_loop))
    assert hints['estimator'] == Estimator | None
    est = StateEstimator.from_settings(Settings())
    assert isinstance(est, Estimator)
    # every member the protocol names is one the EKF has (not only some of them)
    members = [n for n in vars(Estimator) if not n.startswith('_')] + list(
        Estimator.__annotations__)
    assert members and all(hasattr(est, n) for n in members), members
