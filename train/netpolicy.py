"""A small MLP policy in numpy, saved without pickle: the network distilled from the MPC (``mpc-net``).

The network sees what the MPC sees (:func:`features`): the observation (its time clipped to the end of the
reference's transition, without the funnel), the last step's state change and the torque applied over it,
from which the MPC makes its offset-free disturbance estimate (:mod:`baselines.mpc`). It outputs
``u / u_max``; :class:`NetPolicy` clips the torque to ``u_max``.

Inference runs in float32 numpy, each row its own matrix product (a stack of them, :data:`BLOCK`), so a
row's torque does not depend on the batch it is in (same bits for one observation as for row 17 of 256).

Files: ``NAME.json`` (what it is: the architecture, the input normalisation, how it was trained) and
``NAME.npz`` (the weights, read with ``numpy.load(allow_pickle=False)``). A file pair whose JSON has
``"format": "mlp-policy/1"`` in :data:`~train.store.AGENTS_DIR` is a shipped network, loaded by name
(:func:`shipped_nets`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from baselines.base import Policy
from funnel_env.env import OBS_INDEX, OBS_NAMES, TaskSpec
from train.errors import CheckpointError
from train.files import atomic_write, write_json

__all__ = ["BLOCK", "FORMAT", "N_FEATURES", "MLP", "NetPolicy", "features", "save_net", "load_net", "shipped_nets",
           "net_path", "load_net_policy"]

BLOCK = 1
"""Rows per matrix product: every row is its own product in a stack (numpy's matrix product, OpenBLAS,
gives a row different last bits at different positions of a block from about 6 rows on: its kernels
split the rows into panels), so a row's torque has the same bits alone or anywhere in a batch."""

FORMAT = "mlp-policy/1"
"""The ``format`` entry of a network's JSON."""

_X = slice(OBS_INDEX["alpha"], OBS_INDEX["beta_dot"] + 1)
_T = OBS_INDEX["t"]
OBS_FEATURES = tuple(n for n in OBS_NAMES if n not in ("t", "funnel_ratio", "funnel_width"))
"""The observation entries the network sees as they are (the time is clipped, the funnel left out: see
:func:`features`)."""
_KEEP = [OBS_INDEX[n] for n in OBS_FEATURES]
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


@dataclass
class MLP:
    """A tanh MLP with input normalisation: ``y = W_L tanh(... tanh(W_1 (x - mean) / std + b_1) ...) + b_L``.

    Attributes
    ----------
    weights, biases : list of ndarray (float32)
        ``weights[i]`` has shape ``(n_in, n_out)``.
    mean, std : ndarray (float32), shape (n_in,)
        The input normalisation.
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
        self._inv_std = (1.0 / self.std).astype(np.float32)

    @property
    def hidden(self) -> list[int]:
        """The hidden layers' widths."""
        return [w.shape[1] for w in self.weights[:-1]]

    def __call__(self, x: NDArray) -> NDArray:
        """The outputs for input rows ``x`` (N, n_in), shape (N,), in blocks of :data:`BLOCK` rows.

        The rows are padded with zeros to a multiple of :data:`BLOCK` and multiplied as a stack of
        ``(BLOCK, n_in)`` matrices (one matrix product per block, as for one observation).
        """
        x = np.asarray(x, dtype=np.float32)
        n = x.shape[0]
        h = np.zeros((-(-n // BLOCK) * BLOCK, x.shape[1]), dtype=np.float32)
        h[:n] = x
        return self.padded(h)[:n]

    def padded(self, h: NDArray) -> NDArray:
        """The outputs for float32 rows ``h`` whose number is a multiple of :data:`BLOCK` (``h`` is overwritten)."""
        h -= self.mean
        h *= self._inv_std
        h = h.reshape(-1, BLOCK, h.shape[1])
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = h @ w
            h += b
            np.tanh(h, out=h)
        return (h @ self.weights[-1] + self.biases[-1]).reshape(-1)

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
        return cls([arrays[f"w{i}"] for i in range(n)], [arrays[f"b{i}"] for i in range(n)],
                   arrays["mean"], arrays["std"])  # fmt: skip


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
        if net.mean.size != N_FEATURES:
            raise ValueError(f"net: expects {net.mean.size} inputs, the policy gives {N_FEATURES}")
        self.net = net
        self.name = name
        super().__init__(task)
        self._t_end = float(self.task.scenario.reference.tf)

    def _allocate(self, n_envs: int) -> None:
        self._x_prev = np.zeros((n_envs, 4))
        self._u_prev = np.zeros(n_envs)

    def _start_episodes(self, idx: NDArray[np.intp], obs: NDArray) -> None:
        self._x_prev[idx] = obs[idx][:, _X]
        self._u_prev[idx] = 0.0

    def act(self, obs: ArrayLike) -> NDArray:
        """:meth:`Policy.act`, with a short path for finite observations of the known batch size (the same result)."""
        o = np.asarray(obs, dtype=float) if isinstance(obs, np.ndarray) else None
        if o is None or o.shape[-1:] != (17,) or o.ndim > 2 or not np.isfinite(o).all():
            return super().act(obs)  # checks and raises as every policy does
        single = o.ndim == 1
        o2 = o[None, :] if single else o
        n = o2.shape[0]
        t = o2[:, _T]
        if n != self.n_envs or self._fresh.any() or not (t >= self._t_prev).all():
            return super().act(obs)  # a new episode somewhere: the base class starts it
        u = self._torque(o2)
        self._t_prev = t.copy()
        a = u / self.task.u_max if self.task.normalize_action else u  # _torque clipped it to u_max
        return a[:1] if single else a[:, None]

    def _torque(self, obs: NDArray) -> NDArray:
        u_max = self.task.u_max
        n = obs.shape[0]
        x = obs[:, _X]
        buf = np.empty((n, N_FEATURES), dtype=np.float32)  # features(), written in place
        buf[:, 0] = np.minimum(obs[:, _T], self._t_end)
        buf[:, 1 : 1 + len(_KEEP)] = obs[:, _KEEP]
        buf[:, 1 + len(_KEEP) : -1] = x - self._x_prev
        buf[:, -1] = self._u_prev / u_max
        u = self.net.padded(buf).astype(float)
        u *= u_max
        np.minimum(u, u_max, out=u)
        np.maximum(u, -u_max, out=u)
        self._x_prev = x.copy()
        self._u_prev = u
        return u.copy()


def save_net(path: str | Path, net: MLP, meta: dict[str, Any]) -> None:
    """Write ``path.json`` (``meta`` with the format, the architecture and the normalisation) and ``path.npz``."""
    path = Path(path)
    doc = {"format": FORMAT, "inputs": N_FEATURES, "hidden": net.hidden, "activation": "tanh",
           "output": "u / u_max", "normalisation": {"mean": net.mean.tolist(), "std": net.std.tolist()},
           "block_rows": BLOCK, **meta}  # fmt: skip

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **net.arrays())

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
            raise CheckpointError(f"{jpath}: not a network file (no \"format\": {FORMAT!r})")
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
