"""A small MLP policy, saved without pickle: the network distilled from the MPC (``mpc-net``).

The network sees what the MPC sees (:func:`features`): the observation (its time clipped to the end of the
reference's transition, without the funnel), the last step's state change and the torque applied over it,
from which the MPC makes its offset-free disturbance estimate (:mod:`baselines.mpc`). It outputs
``u / u_max``; :class:`NetPolicy` clips the torque to ``u_max``.

The policy's torque comes from one compiled kernel (:func:`net_step`, numba, cached on disk by
:mod:`funnel_env.jitcache`) that does, per row, the features, the normalisation, the float32 layers, the
activation and the clipping. Each layer's output ``j`` is summed over its inputs ``k`` in the order of ``k``
whatever the batch (SIMD lanes run across ``j``), with no fused multiply-add and no reassociation (no
fastmath), and tanh is a rational function of ``+ * /`` only (:func:`tanh_rational`), not the C library's:
so a row's torque is the same bit for bit alone or anywhere in a batch, and on any x86-64 CPU (the
kernel is compiled for a generic CPU under the pinned numerics, :mod:`funnel_env.numerics`).
:meth:`MLP.__call__` is a float64 numpy reference of the same network (for the fit's figures and the tests);
:meth:`MLP.infer` runs the kernel's network on given feature rows. Without numba (the ``fast`` extra) the
policy and :meth:`MLP.infer` run :func:`mlp_numpy`, the same operations in numpy (the same bits, slower).

Files: ``NAME.json`` (what it is: the architecture, the input normalisation, how it was trained) and
``NAME.npz`` (the weights, read with ``numpy.load(allow_pickle=False)``). A file pair whose JSON has
``"format": "mlp-policy/1"`` in :data:`~runner.agents.AGENTS_DIR` is a shipped network, loaded by name
(:func:`shipped_nets`). The ``block_rows`` entry of older files (rows per matrix product of the numpy
inference before the kernel) is ignored.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from baselines.base import Policy
from funnel_env.env import OBS_INDEX, OBS_NAMES, TaskSpec
from runner.errors import CheckpointError
from runner.files import atomic_write, write_json

__all__ = [
    "FORMAT",
    "N_FEATURES",
    "MLP",
    "NetPolicy",
    "features",
    "tanh_rational",
    "mlp_block",
    "net_step",
    "kernels",
    "mlp_numpy",
    "save_net",
    "load_net",
    "shipped_nets",
    "net_path",
    "load_net_policy",
]

FORMAT = "mlp-policy/1"
"""The ``format`` entry of a network's JSON."""

_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
_T = OBS_INDEX["t"]
OBS_FEATURES = tuple(n for n in OBS_NAMES if n not in ("t", "funnel_ratio", "funnel_width"))
"""The observation entries the network sees as they are (the time is clipped, the funnel left out: see
:func:`features`)."""
_KEEP = [OBS_INDEX[n] for n in OBS_FEATURES]
_KEEP_ARRAY = np.array(_KEEP, dtype=np.int64)
_OBS_DIM = len(OBS_NAMES)
N_FEATURES = 1 + len(OBS_FEATURES) + 4 + 1
"""The time clipped to the reference's end, the observation without t and the funnel (14), the last step's
state change (4) and the torque applied over it / u_max (1)."""


def features(obs: NDArray, x_prev: NDArray, u_prev: NDArray, u_max: float, t_end: float) -> NDArray:
    """The network's input rows ``[min(t, t_end), obs[OBS_FEATURES], x - x_prev, u_prev / u_max]``, (N, N_FEATURES).

    ``x = obs[:, alpha:beta_dot]``; at an episode's first step give ``x_prev = x`` and ``u_prev = 0`` (the
    MPC's estimate is 0 there too). ``t_end`` is the end of the reference's transition: after it the
    reference is constant, so the time and the funnel (which keeps narrowing on ``long``, beyond what
    3-s training episodes show) are left out where the MPC's torque hardly depends on them.
    """
    obs = np.asarray(obs, dtype=float)
    t = np.minimum(obs[:, _T : _T + 1], t_end)
    du = (np.asarray(u_prev, dtype=float) / u_max)[:, None]
    return np.hstack([t, obs[:, _KEEP], obs[:, _X] - x_prev, du])


# -- the compiled kernel ---------------------------------------------------------------------------------
_IT = OBS_INDEX["t"]
_IX = OBS_INDEX["alpha"]
_TANH_CLAMP = 9.0
"""Where :func:`tanh_rational` clamps its argument (there ``1 - tanh`` is 3e-8, half a float32 step below 1)."""


def tanh_rational(x: float | NDArray) -> float | NDArray:
    """tanh of a float32 ``x`` from ``+ * /`` only, so that it rounds the same on every CPU; float32.

    The C library's tanh (and numpy's, and the ``exp``/``expm1`` it may call) is not used: glibc picks a
    variant of these for the CPU at run time, which could give other last bits on another CPU. This is
    Eigen's 13/6 rational (``generic_fast_tanh_float``: an odd numerator of degree 13 over an even
    denominator of degree 6, Horner in ``x**2``), evaluated in float64 on ``x`` clamped to ±9 and rounded
    to float32: within 6e-8 of tanh everywhere (the rational is within 2.6e-8 of tanh on [-9, 9], and
    ``1 - tanh(9)`` is 3e-8). Evaluated in float32, the same rational is 3.4e-7 off near ±5.9 (the
    Horner sums round), which is why it runs in float64. Odd exactly: ``tanh_rational(-x) == -tanh_rational(x)``.
    The same code runs compiled on a scalar and in numpy on an array (the same operations, the same bits).
    """
    z = np.minimum(np.maximum(np.float64(x), -_TANH_CLAMP), _TANH_CLAMP)
    z2 = z * z
    p = -2.76076847742355e-16
    p = p * z2 + 2.00018790482477e-13
    p = p * z2 + -8.60467152213735e-11
    p = p * z2 + 5.12229709037114e-08
    p = p * z2 + 1.48572235717979e-05
    p = p * z2 + 6.37261928875436e-04
    p = p * z2 + 4.89352455891786e-03
    q = 1.19825839466702e-06
    q = q * z2 + 1.18534705686654e-04
    q = q * z2 + 2.26843463243900e-03
    q = q * z2 + 4.89352518554385e-03
    return np.float32(z * p / q)


def mlp_block(x: NDArray, m: int, P: NDArray, sizes: NDArray, h: NDArray, g: NDArray) -> None:
    """The network on the first ``m`` (1 or 2) float32 input rows of ``x`` (2, n_in): outputs in ``h[r, :n_out]``.

    ``P`` (float32) holds the mean, ``1 / std``, then each layer's weights (``(n_in, n_out)``, row-major)
    and biases (:attr:`MLP.packed`); ``sizes`` (int64) the widths, inputs first; ``h``, ``g`` are float32
    scratch arrays (2, largest width). Every operation is float32: ``h = (x - mean) * (1 / std)``, then per
    layer ``g_j = sum_k h_k W_kj`` from 0 in the order of ``k`` (the loop over ``k`` outside, over ``j``
    inside: SIMD lanes across ``j`` change no sum's order), ``+ b_j``, and :func:`tanh_rational` on every
    layer but the last. Two rows share each load of the weights; each row's operations are the same as
    for the row alone (``m = 1``), so its result has the same bits.
    """
    n0 = sizes[0]
    mean = P[:n0]
    inv_std = P[n0 : 2 * n0]
    for r in range(m):
        for k in range(n0):
            h[r, k] = (x[r, k] - mean[k]) * inv_std[k]
    off = 2 * n0
    n_layers = sizes.shape[0] - 1
    g0 = g[0]
    g1 = g[1]
    for layer in range(n_layers):
        n_in = sizes[layer]
        n_out = sizes[layer + 1]
        W = P[off : off + n_in * n_out].reshape(n_in, n_out)  # a view: the indices are then known not negative
        b = P[off + n_in * n_out : off + n_in * n_out + n_out]
        for j in range(n_out):
            g0[j] = np.float32(0.0)
            g1[j] = np.float32(0.0)
        if m == 2:
            for k in range(n_in):
                h0 = h[0, k]
                h1 = h[1, k]
                w = W[k]
                for j in range(n_out):
                    g0[j] += h0 * w[j]
                    g1[j] += h1 * w[j]
        else:
            for k in range(n_in):
                h0 = h[0, k]
                w = W[k]
                for j in range(n_out):
                    g0[j] += h0 * w[j]
        for r in range(m):
            gr = g[r]
            hr = h[r]
            if layer == n_layers - 1:
                for j in range(n_out):
                    hr[j] = gr[j] + b[j]
            else:
                for j in range(n_out):
                    hr[j] = tanh_rational(gr[j] + b[j])
        off += n_in * n_out + n_out


def _width(sizes: NDArray) -> int:
    """The largest of ``sizes``."""
    width = 0
    for m in range(sizes.shape[0]):
        width = max(width, sizes[m])
    return width


def net_step(
    obs: NDArray,
    keep: NDArray,
    x_prev: NDArray,
    u_prev: NDArray,
    t_prev: NDArray,
    fresh: NDArray,
    P: NDArray,
    sizes: NDArray,
    u_max: float,
    t_end: float,
    normalize: bool,
    check: bool,
    a: NDArray,
) -> int:
    """The policy's step for the rows of ``obs`` (N, 17): torques, actions and the per-env memory.

    Per row ``i``: the float64 features of :func:`features` (``min(t, t_end)``, ``obs[i, keep]``,
    ``x - x_prev[i]``, ``u_prev[i] / u_max``) rounded to float32, :func:`mlp_block` (rows in pairs),
    ``u = out * u_max`` (float64) clipped to ``±u_max``; writes ``u_prev[i] = u``, ``x_prev[i] = x`` and
    ``a[i, 0]``, the action (``u / u_max`` if ``normalize``, else ``u``). With ``check``, first returns 1
    and changes nothing if a row has a non-finite entry or starts an episode (``fresh[i]``, its time before
    ``t_prev[i]``, or ``t_prev[i]`` NaN), and writes ``t_prev[i] = t``; returns 0 when done.
    """
    n = obs.shape[0]
    if check:
        for i in range(n):
            if fresh[i] or not obs[i, _IT] >= t_prev[i]:
                return 1
            for m in range(obs.shape[1]):
                if not math.isfinite(obs[i, m]):
                    return 1
    width = _width(sizes)
    x = np.empty((2, sizes[0]), np.float32)
    h = np.empty((2, width), np.float32)
    g = np.empty((2, width), np.float32)
    nk = keep.shape[0]
    for i0 in range(0, n, 2):
        rows = min(2, n - i0)
        for r in range(rows):
            i = i0 + r
            x[r, 0] = min(obs[i, _IT], t_end)
            for m in range(nk):
                x[r, 1 + m] = obs[i, keep[m]]
            for m in range(4):
                x[r, 1 + nk + m] = obs[i, _IX + m] - x_prev[i, m]
            x[r, 5 + nk] = u_prev[i] / u_max
        mlp_block(x, rows, P, sizes, h, g)
        for r in range(rows):
            i = i0 + r
            u = max(min(np.float64(h[r, 0]) * u_max, u_max), -u_max)
            for m in range(4):
                x_prev[i, m] = obs[i, _IX + m]
            u_prev[i] = u
            a[i, 0] = u / u_max if normalize else u
            if check:
                t_prev[i] = obs[i, _IT]
    return 0


def mlp_rows(X: NDArray, P: NDArray, sizes: NDArray, out: NDArray) -> None:
    """:func:`mlp_block` on the float32 rows of ``X`` (N, sizes[0]) in pairs; the outputs in ``out`` (N, sizes[-1])."""
    width = _width(sizes)
    h = np.empty((2, width), np.float32)
    g = np.empty((2, width), np.float32)
    n = X.shape[0]
    for i0 in range(0, n, 2):
        rows = min(2, n - i0)
        mlp_block(X[i0 : i0 + rows], rows, P, sizes, h, g)
        for r in range(rows):
            for j in range(out.shape[1]):
                out[i0 + r, j] = h[r, j]


def tanh_array(x: NDArray, out: NDArray) -> None:
    """:func:`tanh_rational` on every entry of the float32 array ``x`` (1-D), into ``out`` (for the tests)."""
    for i in range(x.shape[0]):
        out[i] = tanh_rational(x[i])


_FUNCTIONS = (tanh_rational, mlp_block, _width, net_step, mlp_rows, tanh_array)
_JIT = {"error_model": "numpy"}
"""numba's options: no fastmath (every operation an IEEE one, in the order written, none fused); the
``numpy`` error model leaves out numba's test of every division for a zero divisor (the same floats)."""
_KERNELS: dict[str, Any] = {}


def kernels() -> dict[str, Any] | None:
    """The compiled :func:`net_step`, :func:`mlp_rows`, :func:`tanh_array` (and their callees), by name.

    Compiled once per process on first use, from numba's cache on disk where it can
    (:func:`funnel_env.jitcache.cached_functions`: a generated module named by the hash of these functions'
    source and constants, so a machine compiles them once), else in memory
    (:func:`funnel_env.jitcache.compile_in_memory`; the same code). None without numba (the ``fast`` extra):
    the policy then runs :func:`mlp_numpy`, the same operations in numpy.
    """
    if not _KERNELS:
        import importlib.util

        if importlib.util.find_spec("numba") is None:
            return None
        from funnel_env import jitcache

        _KERNELS.update(
            jitcache.cached_functions("netpolicy", _FUNCTIONS, _JIT) or jitcache.compile_in_memory(_FUNCTIONS, _JIT)
        )
    return _KERNELS


def mlp_numpy(X: NDArray, net: MLP) -> NDArray:
    """:func:`mlp_block` in numpy on the float32 rows ``X`` (N, n_in): the outputs (N, n_out), the same bits.

    The same float32 operations in the same order, each over all rows at once: ``g += h[:, k] W[k]`` for
    ``k`` in order (numpy rounds each product and each sum, as the kernel does: no fused multiply-add), then
    ``+ b`` and :func:`tanh_rational` on arrays. For an install without numba: about 100 times slower than
    the kernel on one row, 5 times on 256.
    """
    h = (np.asarray(X, dtype=np.float32) - net.mean) * net.inv_std
    last = len(net.weights) - 1
    for layer, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        g = np.zeros((h.shape[0], w.shape[1]), dtype=np.float32)
        for k in range(w.shape[0]):
            g += h[:, k : k + 1] * w[k]
        g += b
        h = g if layer == last else tanh_rational(g)
    return h


@dataclass
class MLP:
    """A tanh MLP with input normalisation: ``y = W_L tanh(... tanh(W_1 (x - mean) / std + b_1) ...) + b_L``.

    Attributes
    ----------
    weights, biases : list of ndarray (float32)
        ``weights[i]`` has shape ``(n_in, n_out)``.
    mean, std : ndarray (float32), shape (n_in,)
        The input normalisation.
    inv_std : ndarray (float32)
        ``1 / std`` (set from ``std``).
    packed : ndarray (float32)
        The parameters as :func:`mlp_block` reads them: ``mean``, ``1 / std``, then each layer's weights
        (row-major) and biases (set from the above).
    sizes : ndarray (int64)
        The widths, inputs first.
    """

    weights: list[NDArray]
    biases: list[NDArray]
    mean: NDArray
    std: NDArray

    def __post_init__(self) -> None:
        self.weights = [np.ascontiguousarray(w, dtype=np.float32) for w in self.weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float32) for b in self.biases]
        self.mean = np.asarray(self.mean, dtype=np.float32)
        self.std = np.asarray(self.std, dtype=np.float32)
        self.inv_std = (1.0 / self.std).astype(np.float32)
        parts = [self.mean, self.inv_std]
        for w, b in zip(self.weights, self.biases, strict=True):
            parts += [w.reshape(-1), b]
        self.packed = np.concatenate(parts).astype(np.float32)
        self.sizes = np.array([self.mean.size, *(w.shape[1] for w in self.weights)], dtype=np.int64)

    @property
    def hidden(self) -> list[int]:
        """The hidden layers' widths."""
        return [w.shape[1] for w in self.weights[:-1]]

    def __call__(self, x: NDArray) -> NDArray:
        """The outputs for input rows ``x`` (N, n_in), shape (N * n_out,): a float64 numpy reference.

        numpy's tanh and matrix products in float64 on the float32 parameters: within about 1e-6 of
        :meth:`infer` (``tests/train/test_distill.py``), but not its bits (nor is a row's result independent of the
        batch: OpenBLAS splits the rows into panels). For the fit's figures; the policy acts by :meth:`infer`.
        """
        h = (np.asarray(x, dtype=float) - self.mean) / self.std
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = np.tanh(h @ w + b)
        return (h @ self.weights[-1] + self.biases[-1]).reshape(-1)

    def infer(self, x: ArrayLike) -> NDArray:
        """The outputs for input rows ``x`` (N, n_in), shape (N * n_out,) float32, as :class:`NetPolicy` computes them.

        The compiled :func:`mlp_block` on ``x`` rounded to float32: a row's outputs have the same bits alone or
        in any batch, and the same as the policy's for the same :func:`features` row.
        """
        X = np.ascontiguousarray(x, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.sizes[0]:
            raise ValueError(f"x must have shape (N, {self.sizes[0]}), got {X.shape}")
        k = kernels()
        if k is None:
            return mlp_numpy(X, self).reshape(-1)
        out = np.empty((X.shape[0], int(self.sizes[-1])), dtype=np.float32)
        k["mlp_rows"](X, self.packed, self.sizes, out)
        return out.reshape(-1)

    def arrays(self) -> dict[str, NDArray]:
        """The parameters by name (as saved in the ``.npz``)."""
        d = {"mean": self.mean, "std": self.std}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            d[f"w{i}"], d[f"b{i}"] = w, b
        return d

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray]) -> MLP:
        """The inverse of :meth:`arrays`."""
        n = sum(1 for k in arrays if k.startswith("w"))
        return cls(
            [arrays[f"w{i}"] for i in range(n)], [arrays[f"b{i}"] for i in range(n)], arrays["mean"], arrays["std"]
        )


class NetPolicy(Policy):
    """The policy of an :class:`MLP` on :func:`features`; it remembers each env's last state and torque.

    Parameters
    ----------
    task : TaskSpec
    net : MLP
        Outputs ``u / u_max`` for :func:`features` rows.
    name : str
    """

    def __init__(self, task: TaskSpec, net: MLP, name: str = "mpc-net") -> None:
        if net.mean.size != N_FEATURES or net.sizes[-1] != 1:
            raise ValueError(
                f"net: has {net.mean.size} inputs and {net.sizes[-1]} outputs; the policy needs {N_FEATURES} and 1"
            )
        self.net = net
        self.name = name
        super().__init__(task)
        self._t_end = float(self.task.scenario.reference.tf)
        self._u_max = float(self.task.u_max)
        self._normalize = bool(self.task.normalize_action)
        k = kernels()
        self._step = None if k is None else k["net_step"]

    def _allocate(self, n_envs: int) -> None:
        self._x_prev = np.zeros((n_envs, 4))
        self._u_prev = np.zeros(n_envs)

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:
        self._x_prev[idx] = obs[idx][:, _X]
        self._u_prev[idx] = 0.0

    def _fast(self, obs: Any) -> NDArray | None:
        """The action for ``obs`` in one kernel call, or None if :meth:`Policy.act` must handle it.

        For a C-contiguous float64 array of the known batch size (or one observation) whose rows are all
        finite and continue their episodes; the kernel checks the last two before it changes anything.
        """
        if self._step is None or type(obs) is not np.ndarray or obs.dtype != np.float64 or not obs.flags.c_contiguous:
            return None
        if obs.ndim == 1:
            if obs.shape[0] != _OBS_DIM or self.n_envs != 1:
                return None
            o = obs.reshape(1, _OBS_DIM)
        elif obs.ndim != 2 or obs.shape[1] != _OBS_DIM or obs.shape[0] != self.n_envs:
            return None
        else:
            o = obs
        a = self._kernel_step(o, check=True)
        if a is None:
            return None
        return a[0] if obs.ndim == 1 else a

    def _kernel_step(self, o: NDArray, check: bool) -> NDArray | None:
        """The compiled step on the rows ``o`` (updating the per-env state); None if ``check`` and it refused
        them (a non-finite row or a new episode), with nothing changed."""
        a = np.empty((o.shape[0], 1))
        assert self._step is not None
        refused = self._step(
            o,
            _KEEP_ARRAY,
            self._x_prev,
            self._u_prev,
            self._t_prev,
            self._fresh,
            self.net.packed,
            self.net.sizes,
            self._u_max,
            self._t_end,
            self._normalize,
            check,
            a,
        )
        return None if refused else a

    def act(self, obs: ArrayLike) -> NDArray:
        """:meth:`Policy.act`, in one kernel call for finite observations of the known batch size (the same bits)."""
        a = self._fast(obs)
        return super().act(obs) if a is None else a

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        """:meth:`Policy.predict`, with the short path of :meth:`act` when ``episode_start`` is None."""
        if episode_start is None:
            a = self._fast(observation)
            if a is not None:
                return a, state
        return super().predict(observation, state, episode_start, deterministic)

    def _torque(self, obs: NDArray) -> NDArray:
        o = np.ascontiguousarray(obs, dtype=float)
        if self._step is None:  # no numba: the same operations in numpy
            row = features(o, self._x_prev, self._u_prev, self._u_max, self._t_end).astype(np.float32)
            u = mlp_numpy(row, self.net)[:, 0].astype(float) * self._u_max
            u = np.maximum(np.minimum(u, self._u_max), -self._u_max)
            self._x_prev[:] = o[:, _X]
            self._u_prev[:] = u
            return u.copy()
        self._kernel_step(o, check=False)
        return self._u_prev.copy()


def save_net(path: str | Path, net: MLP, meta: dict[str, Any]) -> None:
    """Write ``path.json`` (``meta`` with the format, the architecture and the normalisation) and ``path.npz``."""
    path = Path(path)
    doc = {
        "format": FORMAT,
        "inputs": N_FEATURES,
        "hidden": net.hidden,
        "activation": "tanh",
        "output": "u / u_max",
        "normalisation": {"mean": net.mean.tolist(), "std": net.std.tolist()},
        **meta,
    }

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **net.arrays())  # type: ignore[arg-type]  # numpy's stub types **kwds as allow_pickle

    atomic_write(path.with_suffix(".npz"), write)
    write_json(path.with_suffix(".json"), doc)


def load_net(path: str | Path) -> tuple[MLP, dict[str, Any]]:
    """The network and its JSON from ``path.json`` + ``path.npz`` (no pickle).

    Raises
    ------
    CheckpointError
        A file is missing, unreadable or not a network of :data:`FORMAT`.
    """
    path = Path(path)
    jpath, npath = path.with_suffix(".json"), path.with_suffix(".npz")
    try:
        meta = json.loads(jpath.read_text())
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CheckpointError(f'{jpath}: not a network file (no "format": {FORMAT!r})')
        with np.load(npath, allow_pickle=False) as z:
            net = MLP.from_arrays({k: z[k] for k in z.files})
    except CheckpointError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: cannot load the network ({type(exc).__name__}: {exc})") from None
    return net, meta


def shipped_nets(directory: str | Path) -> dict[str, Path]:
    """The networks shipped in ``directory``: ``{name: path without suffix}`` (name = the JSON's ``name``)."""
    out = {}
    for j in sorted(Path(directory).glob("*.json")):
        if not j.with_suffix(".npz").is_file():
            continue
        try:
            meta = json.loads(j.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(meta, dict) and meta.get("format") == FORMAT:
            out[str(meta.get("name", j.stem))] = j.with_suffix("")
    return out


def net_path(ref: str | Path) -> Path | None:
    """``ref`` without its suffix if it names a network's files (``NAME``, ``NAME.json`` or ``NAME.npz``), else None."""
    p = Path(ref)
    stem = p.with_suffix("") if p.suffix in (".json", ".npz") else p
    if not (stem.with_suffix(".json").is_file() and stem.with_suffix(".npz").is_file()):
        return None
    try:
        meta = json.loads(stem.with_suffix(".json").read_text())
    except (OSError, ValueError):
        return None
    return stem if isinstance(meta, dict) and meta.get("format") == FORMAT else None


def load_net_policy(path: str | Path, task: TaskSpec | None) -> NetPolicy | None:
    """A :class:`NetPolicy` for ``task`` from the network at ``path`` (a policy factory for the rollouts).

    With ``task=None`` only loads (and checks) the files and returns None.
    """
    net, meta = load_net(path)
    if task is None:
        if net.mean.size != N_FEATURES:
            raise CheckpointError(f"{path}: the network expects {net.mean.size} inputs, not {N_FEATURES}")
        return None
    return NetPolicy(task, net, str(meta.get("name", Path(path).stem)))
