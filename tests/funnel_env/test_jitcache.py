"""The generated, disk-cached kernel modules of funnel_env.jitcache."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from typing import NamedTuple

import pytest

from funnel_env import jitcache

numba = pytest.importorskip("numba", reason="needs the fast extra (numba): pip install 'funnel-arm[fast]'")

SCALE = 3.0
LIMIT = 2


def _square(x: float) -> float:
    return x * x * SCALE


def _apply(x: float, f, g=_square) -> float:  # noqa: ANN001 - a kernel with function parameters
    return f(x) + g(x)


def _top(x: float, n: int = LIMIT) -> float:
    s = 0.0
    for i in range(n):
        s += _apply(x + i, _square) + math.sin(x)
    return s


def _reads_a_list(x: float) -> float:
    return x + len(_LIST)


_LIST = [1, 2]


def test_generated_module_computes_what_the_functions_compute(tmp_path, monkeypatch):
    monkeypatch.setenv(jitcache.CACHE_ENV, str(tmp_path))
    mod = jitcache.cached_module(
        "t1",
        [_square, _apply, _top],
        'error_model="numpy"',
        "@numba.njit(cache=True)\ndef entry(x):\n    return _top(x)\n",
        bind={"f": "_square", "g": "_square"},
    )
    assert mod is not None
    for x in (0.0, 0.3, -1.7, 5.0):
        assert mod.entry(x) == _top(x)  # the same floats
        assert mod._top(x, 3) == _top(x, 3)
    text = (tmp_path / "kernels" / f"{mod.__name__.removeprefix('_funnel_arm_kernels_')}.py").read_text()
    assert "SCALE = 3.0" in text and "LIMIT = 2" in text and "from math" not in text and "import math" in text
    assert "def _apply(x: float) -> float:" in text  # the bound parameters are gone, and the call's argument
    assert "_apply(x + i)" in text


def test_a_changed_constant_or_callee_gives_another_module(tmp_path, monkeypatch):
    monkeypatch.setenv(jitcache.CACHE_ENV, str(tmp_path))
    a = jitcache.module_source([_square, _top, _apply], "", bind={"f": "_square", "g": "_square"})
    monkeypatch.setitem(_square.__globals__, "SCALE", 3.5)
    b = jitcache.module_source([_square, _top, _apply], "", bind={"f": "_square", "g": "_square"})
    assert a != b and "SCALE = 3.5" in b
    m1 = jitcache.cached_module("t2", [_square], "")
    monkeypatch.setitem(_square.__globals__, "SCALE", 4.0)
    m2 = jitcache.cached_module("t2", [_square], "")
    assert m1.__name__ != m2.__name__
    assert (m1._square(2.0), m2._square(2.0)) == (14.0, 16.0)  # SCALE 3.5, then 4
    assert len(list((tmp_path / "kernels").glob("t2_*.py"))) == 2


class _Pair(NamedTuple):
    lo: float
    hi: float


def _span(p: _Pair) -> float:
    return p.hi - p.lo


def _entry(x: float) -> float:  # one definition: the callee passed in memory, bound in the generated module
    return _apply(x, _square, _square) + _span(_Pair(x, 2.0 * x))


def test_one_definition_compiles_cached_and_in_memory_to_the_same_floats(tmp_path, monkeypatch):
    monkeypatch.setenv(jitcache.CACHE_ENV, str(tmp_path))
    fns = [_square, _apply, _span, _entry]
    cached = jitcache.cached_functions(
        "t4", fns, {"error_model": "numpy"}, {"f": "_square", "g": "_square"}, {"_entry": {"boundscheck": False}}
    )
    memory = jitcache.compile_in_memory(fns, {"error_model": "numpy"}, {"_entry": {"boundscheck": False}})
    assert cached is not None and set(cached) == set(memory) == {f.__name__ for f in fns}
    assert cached["_entry"].py_func.__module__.startswith("_funnel_arm_kernels_t4_")
    for x in (0.0, 0.3, -1.7):
        assert cached["_entry"](x) == memory["_entry"](x) == _entry(x)
    text = jitcache.module_source(
        fns, "error_model='numpy'", bind={"f": "_square", "g": "_square"}, options={"_entry": "boundscheck=False"}
    )
    assert "_Pair = collections.namedtuple('_Pair', ('lo', 'hi'))" in text
    assert "_entry = numba.njit(cache=True, error_model='numpy', boundscheck=False)(_entry)" in text
    with pytest.raises(ValueError, match="options"):
        jitcache.module_source(fns, "", options={"_nothing": "parallel=True"})


def test_bad_functions_are_named():
    with pytest.raises(TypeError, match="_reads_a_list.*'_LIST'"):
        jitcache.module_source([_reads_a_list], "")
    with pytest.raises(ValueError, match="bind"):
        jitcache.module_source([_apply], "", bind={"f": "_square"})
    with pytest.raises(ValueError, match="share a name"):
        jitcache.module_source([_square, _square], "")


def test_cache_off_and_unwritable_directory(tmp_path, monkeypatch):
    monkeypatch.setenv(jitcache.CACHE_ENV, "off")
    assert jitcache.cache_dir() is None
    assert jitcache.cached_module("t3", [_square], "") is None
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(jitcache.CACHE_ENV, str(blocker))
    assert jitcache.cached_module("t3", [_square], "") is None  # cannot be written: the caller compiles in memory


@pytest.mark.slow
def test_a_second_process_loads_the_filter_kernels_from_the_cache(tmp_path):
    """The look-ahead compiled in one process is loaded, not compiled, in the next (numba's cache hits)."""
    code = textwrap.dedent("""
        import numpy as np
        from baselines.safety import make_filter
        from baselines.safety import lookahead as la
        from funnel_env.vector import FunnelArmVectorEnv
        venv = FunnelArmVectorEnv(4, scenario="random")
        obs, _ = venv.reset(seed=1)
        act, _ = make_filter("predictive", venv.task).certify(obs, np.full((4, 1), 0.5))
        print(sum(la._NUMBA["lock"].stats.cache_hits.values()), sum(la._NUMBA["lock"].stats.cache_misses.values()),
              repr(act.ravel().tolist()))
    """)
    env = {**__import__("os").environ, jitcache.CACHE_ENV: str(tmp_path)}
    runs = [
        subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
        for _ in range(2)
    ]
    for r in runs:
        assert r.returncode == 0, r.stderr
    (hits1, misses1, act1), (hits2, misses2, act2) = (r.stdout.split(maxsplit=2) for r in runs)
    assert (hits1, misses1) == ("0", "1") and (hits2, misses2) == ("1", "0")
    assert act1 == act2
    assert "Cannot cache" not in runs[0].stderr + runs[1].stderr


_VECTOR_RUN = """
import hashlib, sys
import numpy as np
from funnel_env import fast
from funnel_env.vector import FunnelArmVectorEnv
venv = FunnelArmVectorEnv(8, scenario="mismatch", backend="numba")
obs, _ = venv.reset(seed=4)
rng = np.random.default_rng(0)
h = hashlib.sha256(obs.tobytes())
for _ in range(120):
    obs, rew, *_ = venv.step(rng.uniform(-1, 1, (8, 1)))
    h.update(obs.tobytes()); h.update(rew.tobytes())
print(fast.compiled["_step"].py_func.__module__, h.hexdigest())
"""


@pytest.mark.slow
def test_vector_env_loops_cached_and_in_memory_give_the_same_floats(tmp_path):
    env = __import__("os").environ
    out = {}
    for cache in (str(tmp_path), "off"):
        r = subprocess.run(
            [sys.executable, "-c", _VECTOR_RUN],
            env={**env, jitcache.CACHE_ENV: cache},
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert r.returncode == 0, r.stderr
        out[cache] = r.stdout.split()
    assert out[str(tmp_path)][0].startswith("_funnel_arm_kernels_vector_")  # the generated module ran
    assert out["off"][0] == "funnel_env.fast"  # compiled in memory
    assert out[str(tmp_path)][1] == out["off"][1]
