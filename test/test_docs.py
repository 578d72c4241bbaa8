# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The README parameter reference is what `python -m arm2dof_tools.readme` makes of the code."""

from __future__ import annotations

from arm2dof_mpc.config import param_specs, Settings
from arm2dof_mpc.ros.live_params import RUNTIME_PARAMETERS
from arm2dof_tools import readme as docs
import pytest


def test_readme_table_is_up_to_date():
    """The marked section equals the table rendered from param_specs() (run make docs)."""
    text = docs.README.read_text()
    assert docs.update_readme(text) == text, 'README.md out of date: run make docs'
    assert docs.main(['--check']) == 0


def test_readme_rows_match_param_specs():
    """One row per parameter with its default, unit, range, declaring nodes, run-time nodes."""
    rows = docs.readme_parameter_rows(docs.README.read_text())
    specs = param_specs()
    assert list(rows) == list(specs)
    defaults = Settings().to_dict()
    for name, spec in specs.items():
        row = rows[name]
        assert row['unit'] == spec.unit and row['allowed'] == spec.allowed().replace('|', '\\|')
        assert row['declared by'] == docs.NODE_COLUMN[spec.used_by], name
        assert row['default'].strip('`') == docs._fmt_default(defaults[name])
        runtime = {r for r in ('sim', 'mpc') if name in RUNTIME_PARAMETERS[r]}
        assert set(row['settable at run time'].split(', ')) - {'-'} == runtime, name


def test_check_fails_on_a_stale_readme(tmp_path, capsys):
    """`--check` exits 1 when someone edited the table by hand; a rewrite fixes it."""
    readme = tmp_path / 'README.md'
    readme.write_text(docs.README.read_text().replace('| `m1` | `1.0` |', '| `m1` | `2.0` |'))
    assert docs.main(['--readme', str(readme), '--check']) == 1
    assert docs.main(['--readme', str(readme)]) == 0
    assert docs.main(['--readme', str(readme), '--check']) == 0
    with pytest.raises(ValueError, match='markers'):
        docs.update_readme('no table here')


def test_config_files_are_up_to_date():
    """config/*.yaml are what `python -m arm2dof_tools.configs` makes of Settings."""
    from arm2dof_tools import configs

    assert configs.main(['--check']) == 0, 'run python -m arm2dof_tools.configs'


def test_readme_speaks_to_users():
    """First screen: what, prerequisites, the two commands; no development history."""
    text = docs.README.read_text()
    first = '\n'.join(text.splitlines()[:40])
    for needed in ('Prerequisites', 'Python 3.11 or 3.12', 'make demo', 'make test',
                   '.venv/bin/activate'):
        assert needed in first, needed
    for history in ('this session', 'previous session', 'last session', 'before RescuedSolver',
                    'DESIGN.md'):
        assert history not in text, history


def test_readme_commands_and_links_exist():
    """Every benchmark script, config file and doc/ page the README names exists."""
    import re

    root = docs.README.parent
    text = docs.README.read_text()
    named = set(re.findall(r'(benchmarks/\w+\.py|config/\w+\.yaml|doc/[\w.]+)', text))
    assert any(n.startswith('benchmarks/') for n in named)
    missing = sorted(n for n in named if not (root / n).exists())
    assert not missing, missing
    for page in ('doc/design.md', 'doc/performance.md'):
        assert page in named
        assert not re.search(r'DESIGN\.md|this session', (root / page).read_text()), page
    cited = [str(p) for p in (root / 'arm2dof_mpc').rglob('*.py') if 'DESIGN.md' in p.read_text()]
    assert not cited, f'the code cites an absent DESIGN.md (doc/design.md is the design): {cited}'
