# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Every source file names the copyright holder and the licence; package.xml and LICENSE agree.

(The ament_copyright linter has no PyPI wheel; this checks the same two header lines.)
"""

from pathlib import Path
import re
import xml.etree.ElementTree as ET

ROOT = Path(__file__).resolve().parents[1]
HEADER = ('# Copyright 2026 The arm2dof_mpc authors', '# SPDX-License-Identifier: Apache-2.0')
SOURCE_DIRS = ('arm2dof_mpc', 'test', 'benchmarks', 'tools')


def _sources() -> list[Path]:
    files = [ROOT / 'setup.py']
    for folder in SOURCE_DIRS:
        files += sorted((ROOT / folder).rglob('*.py'))
    return [f for f in files if '__pycache__' not in f.parts]


def test_every_source_file_has_the_header():
    """Start each Python file with the copyright and SPDX lines (after an optional shebang)."""
    missing = []
    for path in _sources():
        lines = path.read_text().splitlines()
        if lines and lines[0].startswith('#!'):
            lines = lines[1:]
        if tuple(lines[:2]) != HEADER:
            missing.append(str(path.relative_to(ROOT)))
    assert not missing, 'no copyright/licence header: ' + ', '.join(missing)


def test_license_declared_and_shipped():
    """Declare Apache-2.0 in package.xml and setup.py, and ship its text in LICENSE."""
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert [e.text for e in root.findall('license')] == ['Apache-2.0']
    assert re.search(r"license='Apache-2.0'", (ROOT / 'setup.py').read_text())
    text = (ROOT / 'LICENSE').read_text()
    assert 'Apache License' in text and 'Version 2.0, January 2004' in text
    assert 'TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION' in text
    assert 'Copyright 2026 The arm2dof_mpc authors' in text
