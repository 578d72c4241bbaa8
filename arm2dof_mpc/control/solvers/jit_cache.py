# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Just-in-time compiled CasADi functions, cached on disk so that the compiler runs once.

CasADi compiles a function's generated C code with the machine's C compiler (`jit`); with
`jit_serialize = 'embed'` the compiled binary is part of the function's serialisation, so a
solver serialised once loads in about 0.1 s instead of compiling again (about 20 s for the
N = 20 IPOPT problem with -O1). The cache file name is a hash of everything that defines the
function: the symbolic problem, the options, the CasADi version and the compiler flags.

Without a C compiler on PATH the functions already in the cache still load compiled; the
others run interpreted, with one warning line on stderr per process.

Cache folder: $ARM2DOF_MPC_CACHE, else $XDG_CACHE_HOME/arm2dof_mpc/jit, else
~/.cache/arm2dof_mpc/jit.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
import shutil
import sys
import tempfile
from typing import Callable

from arm2dof_mpc.errors import ConfigError
import casadi as ca

__all__ = ['cache_dir', 'compiler', 'jit_options', 'cached', 'nlpsol', 'function']

_WARNED = False     # the no-compiler warning went out (once per process)
FLAGS = ['-O1']     # -O2 compiled twice as long (45 s against 23 s) for no faster solves


def cache_dir() -> Path:
    """Folder of the compiled functions."""
    env = os.environ.get('ARM2DOF_MPC_CACHE')
    if env:
        return Path(env)
    base = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(base) / 'arm2dof_mpc' / 'jit'


def compiler() -> str:
    """Return the C compiler on PATH, or raise a ConfigError that says what is missing."""
    for name in ('gcc', 'cc', 'clang'):
        path = shutil.which(name)
        if path:
            return path
    raise ConfigError('jit = true needs a C compiler (gcc, cc or clang) on PATH; none found. '
                      'Install one (e.g. apt-get install gcc) or set jit: false')


def _interpreted_warning() -> None:
    """Say once per process that jit runs interpreted for want of a C compiler."""
    global _WARNED
    if not _WARNED:
        _WARNED = True
        sys.stderr.write('arm2dof_mpc: warning: jit = true but no C compiler (gcc, cc or clang) '
                         'on PATH: the functions not compiled before run interpreted (slower; '
                         'install gcc, or set jit: false to silence this)\n')
        sys.stderr.flush()


def jit_options(directory: str | None = None) -> dict:
    """Return the options that compile a function and embed the binary in its serialisation."""
    cc = compiler()
    jo: dict = {'flags': list(FLAGS), 'verbose': False, 'compiler': cc}
    if directory is not None:
        jo['directory'] = directory + os.sep
    return {'jit': True, 'compiler': 'shell', 'jit_options': jo, 'jit_serialize': 'embed'}


def cached(name: str, key: str, build: Callable[[dict], ca.Function]) -> ca.Function:
    """Load the function `name` for `key` from the cache, or build(jit options) and store it."""
    digest = hashlib.sha256('\n'.join([key, ca.__version__, ' '.join(FLAGS)]).encode())
    folder = cache_dir()
    path = folder / f'{name}-{digest.hexdigest()[:20]}.casadi'
    if path.is_file():
        try:
            return ca.Function.load(str(path))
        except RuntimeError:
            path.unlink(missing_ok=True)     # truncated or from another build: compile again
    try:
        compiler()
    except ConfigError:       # no compiler: interpreted, one warning line
        _interpreted_warning()
        return build({})
    # CasADi writes its C file and library here and removes them with the function
    work = folder / 'build'
    work.mkdir(parents=True, exist_ok=True)
    fn = build(jit_options(str(work)))
    fd, part = tempfile.mkstemp(prefix=path.stem, suffix='.part', dir=folder)
    os.close(fd)
    try:
        fn.save(part)
        os.replace(part, path)        # atomic: a concurrent reader sees all or nothing
    finally:
        Path(part).unlink(missing_ok=True)
    return fn


def nlpsol(name: str, plugin: str, nlp: dict, opts: dict) -> ca.Function:
    """ca.nlpsol with every derivative function compiled, through the cache."""
    expr = ca.Function('nlp', [nlp['x'], nlp['p']], [nlp['f'], nlp['g']])
    key = '\n'.join([plugin, name, repr(sorted(opts.items())), expr.serialize()])
    return cached(name, key, lambda jit: ca.nlpsol(name, plugin, nlp, {**opts, **jit}))


def function(fn: ca.Function) -> ca.Function:
    """Return a compiled copy of an SX or MX function, through the cache."""
    def build(jit: dict) -> ca.Function:
        args = fn.mx_in() if fn.is_a('MXFunction') else fn.sx_in()
        return ca.Function(fn.name(), args, fn.call(args), fn.name_in(), fn.name_out(), jit)
    return cached(fn.name(), fn.serialize(), build)
