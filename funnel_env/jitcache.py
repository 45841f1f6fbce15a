"""Compiled kernels cached on disk, for kernels that call functions of other files.

numba's own cache (``njit(cache=True)``) keys a compiled function on its source file alone: it would not
notice a change in a function of another file that it calls, and a kernel that takes compiled functions
as arguments (as the safety filter's look-ahead does) cannot be cached at all. :func:`cached_module`
writes the source of every function a kernel needs, and the values of the constants they read, into one
generated module whose file name carries the hash of that text, and compiles its functions there with
``cache=True``. A change to any of those functions or constants gives another file name, so a stale
compiled kernel is never loaded; an unchanged one loads from disk in a fraction of a second instead of
being compiled again (several seconds per process).

The generated modules and numba's cache files live in :func:`cache_dir` (``$FUNNEL_ARM_CACHE_DIR``, else
``$XDG_CACHE_HOME/funnel-arm``, else ``~/.cache/funnel-arm``); deleting it is always safe.
``FUNNEL_ARM_CACHE_DIR=off`` switches the cache off (the kernels are then compiled in every process, as
numba does without a cache). The compiled code is the same either way: the same source, compiled by the
same numba with the same options. numba's own index keys each compiled kernel on the target CPU's name
and features too (``generic`` and none under the pinned numerics, :mod:`funnel_env.numerics`), so a kernel
compiled with native math is never loaded by a pinned process, nor the other way round.
"""

from __future__ import annotations

import ast
import builtins
import hashlib
import importlib.util
import inspect
import math
import os
import sys
import tempfile
import textwrap
import types
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["CACHE_ENV", "cache_dir", "module_source", "cached_module", "cached_functions", "compile_in_memory"]

CACHE_ENV = "FUNNEL_ARM_CACHE_DIR"
"""Environment variable: the directory of the cached kernels, or ``off``."""


def cache_dir() -> Path | None:
    """The directory of the generated kernel modules (None if :data:`CACHE_ENV` is ``off``)."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in ("off", "0", "") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "funnel-arm"


def _names(code: types.CodeType) -> set[str]:
    """The global (and attribute) names a code object and the code nested in it refer to."""
    out = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            out |= _names(c)
    return out


def _default_names(source: str) -> set[str]:
    """The names read by the default values of a function's parameters (evaluated in its module)."""
    fn = ast.parse(source).body[0]
    if not isinstance(fn, ast.FunctionDef):
        raise TypeError("functions: expected a plain function definition")
    exprs = [*fn.args.defaults, *(d for d in fn.args.kw_defaults if d is not None)]
    return {n.id for e in exprs for n in ast.walk(e) if isinstance(n, ast.Name)}


class _Bind(ast.NodeTransformer):
    """Read bound parameters as the module's functions, and drop the bound arguments of calls of them."""

    def __init__(self, params: set[str], bind: dict[str, str], drop: dict[str, list[int]]) -> None:
        self.names = {p: bind[p] for p in params if p in bind}
        self.bind, self.drop = bind, drop

    def visit_Name(self, node: ast.Name) -> ast.AST:
        if node.id in self.names:
            if not isinstance(node.ctx, ast.Load):
                raise ValueError(f"bind: the parameter {node.id!r} is assigned to; it cannot be bound")
            return ast.copy_location(ast.Name(self.names[node.id], ast.Load()), node)
        return node

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.func, ast.Name) and node.func.id in self.drop:
            idx = set(self.drop[node.func.id])
            node.args = [a for i, a in enumerate(node.args) if i not in idx]
            node.keywords = [k for k in node.keywords if k.arg not in self.bind]
        return node


def _bound_sources(functions: Sequence[Callable[..., Any]], bind: dict[str, str]) -> list[str]:
    """Each function's source; with ``bind``, its bound parameters removed (see :func:`module_source`)."""
    params = {f.__name__: list(inspect.signature(f).parameters) for f in functions}
    drop = {n: [i for i, p in enumerate(ps) if p in bind] for n, ps in params.items()}
    out = []
    for f in functions:
        src = textwrap.dedent(inspect.getsource(f)).rstrip()
        if not bind:
            out.append(src)
            continue
        tree = ast.parse(src)
        fn = tree.body[0]
        if not isinstance(fn, ast.FunctionDef) or fn.args.vararg or fn.args.kwonlyargs or fn.args.posonlyargs:
            raise TypeError(f"{f.__qualname__}: bind needs a plain function with positional parameters")
        fn.body = [_Bind(set(params[f.__name__]), bind, drop).visit(st) for st in fn.body]
        args = fn.args.args
        n_plain = len(args) - len(fn.args.defaults)
        keep = [i for i, a in enumerate(args) if a.arg not in bind]
        fn.args.defaults = [fn.args.defaults[i - n_plain] for i in keep if i >= n_plain]
        fn.args.args = [args[i] for i in keep]
        out.append(ast.unparse(ast.fix_missing_locations(tree)))
    return out


def module_source(
    functions: Sequence[Callable[..., Any]],
    jit_options: str,
    entries: str = "",
    bind: dict[str, str] | None = None,
    aliases: dict[str, str] | None = None,
    options: dict[str, str] | None = None,
) -> str:
    """The text of the generated module: imports, the constants read, each function's source, then jitted.

    Parameters
    ----------
    functions : sequence of function
        Module-level plain-Python functions (each the code of its file, or that code re-bound to other
        globals, :func:`funnel_env.kernels.rebind`); they call each other by name.
    jit_options : str
        Keyword arguments of ``numba.njit`` for them, e.g. ``'error_model="numpy"'`` (``cache=True`` added).
    entries : str
        Further source appended as it is (entry points with their own ``@numba.njit(...)``), which may call
        the functions by name.
    bind : dict, optional
        Parameter name -> function name, for parameters that always receive that function: in the module
        such a parameter is removed from every function (and the argument from every call of them), and
        the body calls the module's function instead. numba cannot cache a compiled function that passes
        a function as an argument; one that calls the functions of its module it can.
    aliases : dict, optional
        Global name -> function name, for globals by which the functions call one of them.
    options : dict, optional
        Function name -> further keyword arguments of ``numba.njit`` for it, e.g. ``{"f": "parallel=True"}``.

    Raises
    ------
    TypeError
        A function reads a global that is neither one of ``functions``, a module, a function of
        :mod:`math`, a number nor a named tuple class (written as the ``collections.namedtuple`` of its
        fields); such a global could not be written into the module.
    ValueError
        Two functions share a name, or read one global name with different values (or classes).
    """
    own = {f.__name__: f for f in functions}
    if len(own) != len(functions):
        raise ValueError(f"functions: two share a name ({[f.__name__ for f in functions]})")
    bind, aliases, options = dict(bind or {}), dict(aliases or {}), dict(options or {})
    for what, m in (("bind", bind), ("aliases", aliases)):
        if not set(m.values()) <= set(own):
            raise ValueError(f"{what}: {sorted(set(m.values()) - set(own))} are not among the functions")
    if not set(options) <= set(own):
        raise ValueError(f"options: {sorted(set(options) - set(own))} are not among the functions")
    imports: dict[str, str] = {"numba": "import numba"}
    consts: dict[str, Any] = {}
    classes: dict[str, str] = {}
    sources = _bound_sources(functions, bind)
    for f, src in zip(functions, sources, strict=True):
        g = f.__globals__
        for name in sorted(_names(f.__code__) | _default_names(src)):
            if name in own or name in aliases or name not in g:  # a kernel, or an attribute / a builtin
                continue
            v = g[name]
            if isinstance(v, types.ModuleType):
                imports[name] = f"import {v.__name__}" + (f" as {name}" if v.__name__ != name else "")
            elif isinstance(v, types.BuiltinFunctionType) and getattr(math, fname := v.__name__, None) is v:
                imports[name] = f"from math import {fname}" + (f" as {name}" if fname != name else "")
            elif isinstance(v, (bool, int, float)) and not isinstance(v, type):
                if name in consts and (consts[name] != v or type(consts[name]) is not type(v)):
                    raise ValueError(f"functions: the global {name!r} has two values ({consts[name]!r}, {v!r})")
                consts[name] = v
            elif getattr(builtins, name, None) is v:
                continue
            elif isinstance(v, type) and issubclass(v, tuple) and hasattr(v, "_fields"):  # a named tuple class
                imports["collections"] = "import collections"
                text = f"{name} = collections.namedtuple({v.__name__!r}, {tuple(v._fields)!r})"
                if classes.setdefault(name, text) != text:
                    raise ValueError(f"functions: the global {name!r} names two classes")
            else:
                raise TypeError(
                    f"{f.__qualname__} reads the global {name!r} ({type(v).__name__}), which a generated "
                    "kernel module cannot hold"
                )
    origin = ", ".join(f"{f.__module__}.{f.__qualname__}" for f in functions)
    lines = [
        f"# Generated by funnel_env.jitcache from {origin}",
        "# (do not edit: the file name is its text's hash)",
        "from __future__ import annotations",
        "",
    ]
    lines += sorted(set(imports.values()))
    lines += [""] + [f"{k} = {v!r}" for k, v in sorted(consts.items())] + [""]
    lines += [classes[k] for k in sorted(classes)] + ([""] if classes else [])
    for src in sources:
        lines += [src, ""]
    njit = {n: f"cache=True, {jit_options}" + (f", {options[n]}" if n in options else "") for n in own}
    lines += [f"{f.__name__} = numba.njit({njit[f.__name__]})({f.__name__})" for f in functions]
    lines += [f"{k} = {v}" for k, v in sorted(aliases.items())]
    return "\n".join(lines) + "\n\n" + textwrap.dedent(entries).strip() + "\n"


def cached_module(
    tag: str,
    functions: Sequence[Callable[..., Any]],
    jit_options: str,
    entries: str = "",
    bind: dict[str, str] | None = None,
    aliases: dict[str, str] | None = None,
    options: dict[str, str] | None = None,
) -> types.ModuleType | None:
    """The generated module of :func:`module_source`, written to :func:`cache_dir` and imported.

    Returns None (the caller then compiles in memory) when the cache is off or its directory cannot be
    written. The file is ``<cache_dir>/kernels/<tag>_<hash>.py``; it is written once (atomically) and
    imported under a name of its own, so processes that start together share it.
    """
    root = cache_dir()
    if root is None:
        return None
    import numba

    text = module_source(functions, jit_options, entries, bind, aliases, options)
    digest = hashlib.sha256(f"{numba.__version__}\n{sys.version}\n{text}".encode()).hexdigest()[:20]
    name = f"_funnel_arm_kernels_{tag}_{digest}"
    if name in sys.modules:
        return sys.modules[name]
    path = root / "kernels" / f"{tag}_{digest}.py"
    try:
        if not path.is_file() or path.read_text() != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, path)
    except OSError:
        return None
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception:
        del sys.modules[name]
        raise
    return module


def _options_text(options: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in options.items())


def cached_functions(
    tag: str,
    functions: Sequence[Callable[..., Any]],
    jit: dict[str, Any] | None = None,
    bind: dict[str, str] | None = None,
    options: dict[str, dict[str, Any]] | None = None,
    aliases: dict[str, str] | None = None,
) -> dict[str, Any] | None:
    """Every function of ``functions`` compiled, by name, from the generated module of :func:`cached_module`.

    ``jit`` are the keyword arguments of ``numba.njit`` for all of them, ``options`` further ones per function
    name (e.g. ``{"f": {"parallel": True}}``), ``bind`` and ``aliases`` as in :func:`module_source`. Returns
    None where :func:`cached_module` does (then :func:`compile_in_memory` compiles the same functions in the
    process).
    """
    per = {n: _options_text(o) for n, o in (options or {}).items()}
    mod = cached_module(tag, functions, _options_text(jit or {}), "", bind, aliases, per)
    return None if mod is None else {f.__name__: getattr(mod, f.__name__) for f in functions}


def compile_in_memory(
    functions: Sequence[Callable[..., Any]],
    jit: dict[str, Any] | None = None,
    options: dict[str, dict[str, Any]] | None = None,
    aliases: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The functions of :func:`cached_functions` compiled in this process (not cached on disk), by name.

    Each function's globals that name another of ``functions`` (or, by ``aliases``, global name -> function
    name, one under another name) are bound to its compiled version (:func:`funnel_env.kernels.rebind`: the
    same code), and ``numba`` to the module, as in the generated module. Parameters that :func:`cached_functions`
    binds stay parameters here: the callers pass the functions (compiled) as arguments.
    """
    import numba

    from funnel_env.kernels import rebind

    own = {f.__name__: f for f in functions}
    if len(own) != len(functions):
        raise ValueError(f"functions: two share a name ({[f.__name__ for f in functions]})")
    jit, options, aliases = dict(jit or {}), dict(options or {}), dict(aliases or {})
    done: dict[str, Any] = {}

    def get(name: str, seen: tuple[str, ...] = ()) -> Any:
        if name in seen:
            raise ValueError(f"functions: {' -> '.join((*seen, name))} call each other in a cycle")
        if name not in done:
            f = own[name]
            g = f.__globals__
            callees = {
                n: get(aliases.get(n, n), (*seen, name))
                for n in sorted(_names(f.__code__))
                if aliases.get(n, n) in own and n in g and g[n] is own[aliases.get(n, n)]
            }
            fn = rebind(f, numba=numba, **callees) if callees or "numba" in _names(f.__code__) else f
            done[name] = numba.njit(**jit, **options.get(name, {}))(fn)
        return done[name]

    return {name: get(name) for name in own}
