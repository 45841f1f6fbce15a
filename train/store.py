"""The agent and run formats on disk, written and read in one place.

A saved agent is two files with one stem: ``NAME.zip`` (the SB3 model and its VecNormalize statistics as data,
:mod:`train.weights`: JSON and ``.npy`` arrays, nothing pickled) and ``NAME.json`` (its description: algorithm,
environment keyword arguments, seed, safety, versions). A training run directory holds the final and best
agents, ``eval.csv`` and ``checkpoint/`` (:data:`RUN_ENTRIES`; the checkpoint's ``model.zip`` also holds the
optimizers and the replay buffer). :data:`RUN_IDENTITY` names the description keys that identify a run.

Files of the pickled format that earlier versions wrote (SB3's own ``NAME.zip`` with ``NAME.pkl``) are refused
with :class:`~train.errors.LegacyFormatError` before anything in them is read; :mod:`train.convert` converts them
once (and imports agents trained elsewhere).
"""

from __future__ import annotations

import csv
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np

from funnel_env.env import OBS_NAMES
from train.algos import algo_class
from train.errors import CheckpointError, LegacyFormatError
from train.files import atomic_write, write_csv, write_json
from train.weights import is_legacy_sb3_zip, normalizer_from_state, read_model, vecnormalize_from_state, write_model


class SB3Agent:
    """A saved stable-baselines3 model with its observation normalisation, behind ``predict``.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
    normalizer : stable_baselines3.common.vec_env.VecNormalize or None
        The training run's VecNormalize (its statistics, as saved in ``NAME.zip``); its own
        ``normalize_obs`` is applied to every observation. None: observations are passed unchanged.
    config : dict
        The agent's JSON metadata.
    """

    def __init__(self, model: Any, normalizer: Any = None, config: dict | None = None) -> None:
        self.model = model
        self.normalizer = normalizer
        self.config = dict(config or {})
        self._action_net: Any = None

    def evaluation_only(self) -> SB3Agent:
        """Put the policy in evaluation mode once, for an agent that is only evaluated from now on; returns it.

        stable-baselines3's ``predict`` sets the policy's training mode on every call, walking all its torch
        modules (about 40 % of an agent's step in a batched evaluation); after this call that switch is a
        no-op, and switching back to training mode raises. Deterministic actions of a batch of observations
        then skip the rest of ``predict``'s machinery too (:func:`deterministic_action_net`). The actions
        are the same, bit for bit.
        """
        policy = self.model.policy
        policy.set_training_mode(False)
        policy.set_training_mode = _stay_in_evaluation_mode
        self._action_net = deterministic_action_net(self.model)
        return self

    @property
    def obs_rms(self) -> Any:
        """VecNormalize's observation statistics (None if observations are not normalised)."""
        return None if self.normalizer is None else self.normalizer.obs_rms

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """Observations as the network saw them in training (``VecNormalize.normalize_obs``)."""
        return obs if self.normalizer is None else self.normalizer.normalize_obs(obs)

    def reset(self, n_envs: int = 1) -> None:
        """Nothing to forget (the networks are feed-forward); kept for the common policy interface."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        """stable-baselines3's ``predict`` on normalised observations, batch-invariant when deterministic.

        Deterministic actions are computed on blocks of :data:`BLOCK_ROWS` observations (the last one padded),
        so an observation's action is the same bit for bit whatever the batch it comes in (:func:`in_blocks`).
        After :meth:`evaluation_only`, they come from the policy's action network called directly
        (:func:`deterministic_action_net`): the same torch operations on the same tensors as ``predict``'s, so
        the same actions bit for bit, in less time (``python -m benchmarks.bench_agents``). Stochastic actions
        and a policy that is not a standard ``MlpPolicy`` go through ``predict`` (the latter on blocks too).
        """
        obs = self.normalize_obs(np.asarray(observation, dtype=np.float64))
        shape = self.model.observation_space.shape
        if not deterministic or obs.shape[-len(shape) :] != shape or obs.ndim not in (len(shape), len(shape) + 1):
            return self.model.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)
        single = obs.ndim == len(shape)
        batch = obs[None] if single else obs
        net = self._action_net
        if net is not None:
            actions = net(batch)
        else:
            actions = in_blocks(lambda x: self.model.predict(x, deterministic=True)[0], batch)
        return (actions[0] if single else actions), None


BLOCK_ROWS = 64
"""Observations per call of an agent's network. MKL's matrix products round differently for different batch
sizes, but a row's result in a block of a fixed size does not depend on the other rows or its place (measured
for blocks of 16 to 256 rows, with and without ``MKL_CBWR=COMPATIBLE``). 64 rows: the batches of the studies
(1 to 100 episodes) take one or two calls, and a wide network (PPO's 256 x 256) does not pay for 256 rows
when it acts for one episode (``python -m benchmarks.bench_agents``)."""


def in_blocks(fn: Any, obs: np.ndarray, rows: int = BLOCK_ROWS) -> np.ndarray:
    """``fn`` (a batch -> a batch of results, row by row) on ``obs`` in blocks of exactly ``rows`` rows.

    The last block is padded with zero rows, whose results are dropped; a row's result is then the same whatever
    the batch ``obs`` it came in.
    """
    n = len(obs)
    out = []
    for i in range(0, max(n, 1), rows):
        block = obs[i : i + rows]
        k = len(block)
        if k < rows:
            block = np.concatenate([block, np.zeros((rows - k, *obs.shape[1:]), dtype=obs.dtype)])
        out.append(np.asarray(fn(block))[:k])
    return out[0] if len(out) == 1 else np.concatenate(out)


def _torch_net(policy: Any) -> Any:
    """The deterministic pre-squash action of ``policy`` as a function of a float32 batch, or None.

    As stable-baselines3 2.x computes it in ``policy._predict(obs, deterministic=True)`` for its ``MlpPolicy``
    classes with the flatten feature extractor and no gSDE: SAC ``tanh(mu(latent_pi(x)))`` (the mode of the
    squashed Gaussian), TD3 ``mu(x)`` (``mu`` ends in ``tanh``), PPO ``action_net(forward_actor(x))`` (the
    mean of the diagonal Gaussian). The flatten extractor is the identity on a batch of vectors.
    """
    import torch
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    if isinstance(policy, SACPolicy):
        actor = policy.actor
        if actor.use_sde or type(actor.features_extractor) is not FlattenExtractor:
            return None
        return lambda x: torch.tanh(actor.mu(actor.latent_pi(x)))
    if isinstance(policy, TD3Policy):
        actor = policy.actor
        if type(actor.features_extractor) is not FlattenExtractor:
            return None
        return lambda x: actor.mu(x)
    if type(policy) is ActorCriticPolicy:
        extractor = policy.features_extractor if policy.share_features_extractor else policy.pi_features_extractor
        if policy.use_sde or type(policy.action_dist) is not DiagGaussianDistribution:
            return None
        if type(extractor) is not FlattenExtractor:
            return None
        return lambda x: policy.action_net(policy.mlp_extractor.forward_actor(x))
    return None


def deterministic_action_net(model: Any, probe: int = 64) -> Any:
    """``obs (n, d) -> actions (n, 1)``: ``model.predict(obs, deterministic=True)[0]`` on blocks of
    :data:`BLOCK_ROWS` rows (:func:`in_blocks`) without its overhead, or None.

    The policy's action network (:func:`_torch_net`) on ``torch.as_tensor(block).float()`` under
    ``torch.no_grad()``, followed by ``predict``'s own post-processing (``unscale_action`` for a squashed
    policy, else the clip to the action space). Before it is used it is compared with ``predict`` on the
    same blocks of ``probe`` random observations (a fixed seed): None unless every action is equal bit for
    bit (and for policies other than the standard ``MlpPolicy`` of PPO, SAC and TD3).

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
        In evaluation mode.
    probe : int
        Random observations of the check.
    """
    import torch

    policy = model.policy
    core = _torch_net(policy)
    if core is None:
        return None
    space = model.action_space
    low, high = space.low, space.high
    device = policy.device  # a property that walks the parameters: once

    def block(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            a = core(torch.as_tensor(obs, device=device).float())
        a = a.cpu().numpy().reshape((-1, *space.shape))
        return policy.unscale_action(a) if policy.squash_output else np.clip(a, low, high)

    def net(obs: np.ndarray) -> np.ndarray:
        return in_blocks(block, obs)

    obs = np.random.default_rng(0).normal(scale=3.0, size=(probe, *model.observation_space.shape))
    try:
        a, b = net(obs), in_blocks(lambda x: model.predict(x, deterministic=True)[0], obs)
        same = a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    except Exception:  # noqa: BLE001 - any surprise: keep predict
        return None
    return net if same else None


def _stay_in_evaluation_mode(mode: bool) -> None:
    if mode:
        raise RuntimeError("this agent was loaded for evaluation only (SB3Agent.evaluation_only)")


def agent_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """The ``.zip``, ``.pkl`` and ``.json`` files of a saved agent given any of them or its stem (``.pkl``: the
    VecNormalize pickle of the old format, never read)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in (".zip", ".pkl", ".json") else p
    return stem.with_suffix(".zip"), stem.with_suffix(".pkl"), stem.with_suffix(".json")


def read_description(path: Path, what: str) -> tuple[dict[str, Any], Any]:
    """Read a JSON file with an ``algo`` key; returns ``(document, SB3 class)`` or raises :class:`CheckpointError`."""
    try:
        doc = json.loads(Path(path).read_text())
        algo = doc["algo"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not a funnel-arm {what} ({exc!r})") from None
    try:
        return doc, algo_class(algo, what=str(path))
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None


LEGACY_AGENT = "a saved agent in the pickled format of stable-baselines3 (NAME.zip with cloudpickled data, NAME.pkl)"
"""How messages name the format that :func:`load_agent` refuses."""


def load_agent(path: str | Path, env: Any = None) -> SB3Agent:
    """Load a saved agent (``NAME.zip`` with ``NAME.json``): weights and statistics as data, nothing unpickled.

    Parameters
    ----------
    path : str or Path
        The ``.zip`` (or the stem).
    env : gym.Env, optional
        If given, the model's observation and action spaces are checked against it.

    Raises
    ------
    LegacyFormatError
        For an agent in the pickled format (SB3's own ``.zip``, a ``.pkl``), before anything in it is read.
    CheckpointError
        Naming the file that is missing, corrupt or does not fit.
    """
    import torch

    torch.set_num_threads(1)
    zpath, _, jpath = agent_paths(path)
    if zpath.is_file() and is_legacy_sb3_zip(zpath):  # ours of earlier versions, or a plain SB3 zip
        raise LegacyFormatError(f"{zpath}: {LEGACY_AGENT}, which could run code when loaded; it is not loaded", zpath)
    for f in (zpath, jpath):
        if not f.is_file():
            raise CheckpointError(f"saved agent incomplete: {f} not found (an agent is NAME.zip + NAME.json)")
    config, cls = read_description(jpath, "agent description")
    model, vn_state, _ = read_model(zpath, cls)
    normalizer = normalizer_from_state(vn_state) if vn_state is not None and vn_state["norm_obs"] else None
    obs_rms = None if normalizer is None else normalizer.obs_rms
    if normalizer is None and (config.get("normalize") or {}).get("norm_obs"):
        raise CheckpointError(f"{zpath}: no observation statistics, but the agent was trained with VecNormalize")
    n_obs = len(OBS_NAMES)
    if model.observation_space.shape != (n_obs,):
        raise CheckpointError(
            f"{zpath}: observation space {model.observation_space} does not match FunnelArm-v0's ({n_obs} entries)"
        )
    if getattr(model.action_space, "shape", None) != (1,):
        raise CheckpointError(
            f"{zpath}: action space {model.action_space} does not match FunnelArm-v0's (one torque, shape (1,))"
        )
    if obs_rms is not None and np.shape(obs_rms.mean) != (n_obs,):
        raise CheckpointError(
            f"{zpath}: statistics for {np.shape(obs_rms.mean)} observations, FunnelArm-v0 has {n_obs}"
        )
    if env is not None:
        for name in ("observation_space", "action_space"):
            want, got = getattr(env, name), getattr(model, name)
            if want.shape != got.shape or not np.allclose(want.low, got.low) or not np.allclose(want.high, got.high):
                raise CheckpointError(f"{zpath}: {name} {got} does not match the environment's {want}")
    return SB3Agent(model, normalizer, config).evaluation_only()


def versions() -> dict[str, str]:
    """Versions of Python and the packages a saved agent depends on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("funnel-arm", "stable-baselines3", "torch", "gymnasium", "numpy", "scipy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:  # pragma: no cover
            out[pkg] = "unknown"
    return out


def _normalizer_of(venv: Any) -> Any:
    from stable_baselines3.common.vec_env import VecNormalize

    return venv if isinstance(venv, VecNormalize) else None


def save_agent(model: Any, venv: Any, stem: Path, meta: dict[str, Any]) -> None:
    """Save ``stem.zip`` (model and VecNormalize statistics, if any, :func:`train.weights.write_model`) and
    ``stem.json`` (meta), each atomically."""
    stem = Path(stem)
    atomic_write(stem.with_suffix(".zip"), lambda p: write_model(model, p, _normalizer_of(venv)))
    write_json(stem.with_suffix(".json"), meta)


def save_checkpoint(model: Any, venv: Any, ckpt: Path, state: dict[str, Any]) -> None:
    """A resumable checkpoint in ``ckpt/``: ``model.zip`` (model, optimizers, VecNormalize statistics and, off-policy,
    the replay buffer: one file, :func:`train.weights.write_model`), then ``state.json``.

    Each file is written atomically and ``state.json`` last, so a checkpoint interrupted half-way still has the
    previous state.
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    ckpt = Path(ckpt)
    off_policy = isinstance(model, OffPolicyAlgorithm)
    atomic_write(ckpt / "model.zip", lambda p: write_model(model, p, _normalizer_of(venv), replay_buffer=off_policy))
    write_json(ckpt / "state.json", {**state, "timesteps_done": int(model.num_timesteps)})


def load_checkpoint(
    ckpt: Path, venv: Any, tensorboard_log: str | None, out_name: str = "out"
) -> tuple[Any, Any, dict[str, Any]]:
    """Load ``ckpt/`` onto a fresh training env; returns ``(model, venv, state)``.

    ``out_name``: how messages name the run directory (the command line passes ``--out``).

    Raises
    ------
    LegacyFormatError
        For a checkpoint in the pickled format (written by an earlier version), before anything in it is read.
    CheckpointError
        If a file is missing, corrupt, or the model does not fit the environment (the message names the file).
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    ckpt = Path(ckpt)
    spath = ckpt / "state.json"
    if not spath.is_file():
        raise CheckpointError(f"cannot resume: {spath} not found (no checkpoint in {ckpt})")
    state, cls = read_description(spath, "checkpoint state")
    mpath = ckpt / "model.zip"
    if not mpath.is_file():
        raise CheckpointError(f"cannot resume: {mpath} not found")
    if is_legacy_sb3_zip(mpath):
        raise LegacyFormatError(
            f"cannot resume: {mpath} is a checkpoint in the pickled format of stable-baselines3, which could run "
            f"code when loaded; it is not loaded (start the run afresh in another {out_name})"
        )
    normalize = state.get("normalize") is not None

    def make_env(vn_state: Any) -> Any:
        if not normalize:
            return venv
        if vn_state is None:
            raise CheckpointError(f"cannot resume: {mpath} has no VecNormalize statistics (the run uses VecNormalize)")
        return vecnormalize_from_state(vn_state, venv)

    model, _, _ = read_model(mpath, cls, make_env, tensorboard_log, replay_buffer=issubclass(cls, OffPolicyAlgorithm))
    damage = optimizer_damage(model)
    if damage is not None:
        raise CheckpointError(
            f"cannot resume: {mpath} has a damaged optimizer state ({damage}; a step was cut half-way); move "
            f"{ckpt} away to resume from nothing, or start the run afresh in another {out_name}"
        )
    return model, model.get_env(), state


RUN_ENTRIES = (
    "model.zip", "model.pkl", "model.json", "best.zip", "best.pkl", "best.json", "checkpoint", "eval.csv", "tb"
)  # fmt: skip
"""What a run directory holds; a fresh run refuses a directory with any of them (``--resume`` continues it)."""


AGENTS_DIR = Path(__file__).resolve().parent / "agents"
"""Where the shipped agents live (``NAME.zip`` + ``NAME.json``; package data)."""

ATTACKERS_DIR = Path(__file__).resolve().parent / "attackers"
"""Where the shipped learned attacker lives (``adv-learned.zip`` + ``.json``; package data)."""

LEARNED_ATTACKER_NAME = "adv-learned"
"""The learned attacker's name (``--policy adv-learned``, ``funnel-arm attack --adversaries``)."""

LEARNED_ATTACKER = ATTACKERS_DIR / f"{LEARNED_ATTACKER_NAME}.zip"
"""The shipped learned attacker (PPO; its JSON holds the command that trained it)."""


def shipped_agents(directory: str | Path = AGENTS_DIR) -> list[Path]:
    """The ``.zip`` files of the agents in ``directory`` (sorted)."""
    return sorted(Path(directory).glob("*.zip"))


def agent_labels(paths: list[str | Path]) -> list[str]:
    """Distinct table labels for saved agents: :func:`agent_label`, with as many parent folders
    as it takes to tell apart agents whose files have the same name (``a/sac``, ``b/sac``)."""
    zips = [Path(p).with_suffix(".zip") if Path(p).suffix in (".pkl", ".json") else Path(p) for p in paths]
    labels = [agent_label(z) for z in zips]
    for depth in range(1, 64):
        dup = {lab for lab in labels if labels.count(lab) > 1}
        if not dup:
            return labels
        for i, z in enumerate(zips):
            if labels[i] in dup:
                base = z.parent if z.stem == "model" and z.parent.name else z.with_suffix("")
                parts = base.absolute().parts
                labels[i] = "/".join(parts[-(depth + 1) :])
    return [f"{lab}#{i}" for i, lab in enumerate(labels)]  # pragma: no cover - the same file given twice


RUN_IDENTITY = ("algo", "seed", "scenario", "n_envs", "env_kwargs", "safety")
"""The keys of a run's description (``model.json``, ``checkpoint/state.json``) that identify the run: a resumed
run, a sweep's plan and a retraining must agree on them."""


def identity_mismatch(doc: dict[str, Any], want: dict[str, Any]) -> tuple[str, Any, Any] | None:
    """The first :data:`RUN_IDENTITY` key on which ``doc`` and ``want`` differ, as ``(key, doc's, want's)``.

    A missing ``safety`` is the empty one (runs written before safety existed). Returns None if they agree.
    """
    for k in RUN_IDENTITY:
        got, wanted = doc.get(k), want.get(k)
        if k == "safety":
            got, wanted = got or {}, wanted or {}
        if got != wanted:
            return k, doc.get(k), want.get(k)
    return None


def read_retrain_config(zpath: Path) -> dict[str, Any]:
    """The training configuration recorded in a saved agent's JSON (for ``--retrain``), checked.

    Raises
    ------
    ValueError
        Naming the JSON file if it is missing, not JSON, or lacks a key that retraining needs.
    """
    jpath = Path(zpath).with_suffix(".json")
    try:
        meta = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{jpath}: cannot read the agent description ({exc})") from None
    need = (*(k for k in RUN_IDENTITY if k != "safety"), "timesteps_total", "hyperparams")
    missing = [k for k in need if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise ValueError(f"{jpath}: cannot retrain, the description lacks {', '.join(missing)}")
    return meta


def _optimizers(model: Any) -> list[tuple[str, Any]]:
    """``(name, torch optimizer)`` of every optimizer of an SB3 model (policy, actor, critic, entropy coefficient)."""
    import torch

    found: dict[int, tuple[str, Any]] = {}
    policy = getattr(model, "policy", None)
    owners = [("policy", policy)] + [(n, m) for n, m in policy.named_modules() if n] if policy is not None else []
    for name, owner in owners:
        opt = getattr(owner, "optimizer", None)
        if isinstance(opt, torch.optim.Optimizer):
            found.setdefault(id(opt), (f"{name}.optimizer", opt))
    opt = getattr(model, "ent_coef_optimizer", None)
    if isinstance(opt, torch.optim.Optimizer):
        found.setdefault(id(opt), ("ent_coef_optimizer", opt))
    return list(found.values())


def optimizer_damage(model: Any) -> str | None:
    """What is incomplete in the optimizers' state of ``model`` (a step cut half-way), or None if it is whole.

    Adam (SB3's optimizer) builds the state of each parameter lazily in its first step: ``step``,
    ``exp_avg``, ``exp_avg_sq``. A state with only some of them cannot be stepped again (``KeyError``).
    """
    import torch

    for name, opt in _optimizers(model):
        need = {"step", "exp_avg", "exp_avg_sq"} if isinstance(opt, (torch.optim.Adam, torch.optim.AdamW)) else set()
        states = [opt.state[p] for g in opt.param_groups for p in g["params"] if p in opt.state and opt.state[p]]
        keys = set().union(*states) | need if states else set()
        for i, st in enumerate(states):
            missing = sorted(keys - set(st))
            if missing:
                return f"{name}: the state of parameter {i} lacks {', '.join(missing)}"
    return None


def agent_label(path: str | Path) -> str:
    """Name of a saved agent in tables: its stem, or its directory's name for a run's final ``DIR/model.zip``."""
    zpath = agent_paths(path)[0]
    return zpath.parent.name if zpath.stem == "model" and zpath.parent.name else zpath.stem


VIOLATION_KEYS = ("episodes", "funnel_violation_episodes", "beta_exit_episodes", "violation_steps")
"""The counts of ``training_violations`` in a run's JSON: training episodes, those that left the output
funnel, those in which beta left B, and the training steps at which either happened (an episode still
running when training stops, or when a run is resumed, is not counted as an episode)."""


SUCCESS_LEVEL = 0.95
"""The held-out success rate whose first periodic evaluation is recorded as ``time_to_success``."""


EVAL_COLUMNS = (
    "timesteps",
    "scenario",
    "episodes",
    "rms_error",
    "max_abs_error",
    "violation_fraction",
    "success_rate",
    "min_beta_margin",
    "max_funnel_ratio",
    "max_abs_u",
    "paper_success",
    "paper_rms_error",
)


def read_eval_rows(path: Path, up_to: int | None = None) -> list[dict[str, str]]:
    """The complete rows of ``eval.csv`` (a row cut by a kill is dropped), those with ``timesteps <= up_to`` if given.

    Raises
    ------
    CheckpointError
        If the file exists but is not an ``eval.csv`` of funnel-arm (its header differs).
    """
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames is not None and tuple(reader.fieldnames) != EVAL_COLUMNS:
            raise CheckpointError(f"{path}: not an eval.csv of funnel-arm train (columns {reader.fieldnames})")
        rows = []
        for r in reader:
            try:
                ts = int(r["timesteps"])
                [float(r[k]) for k in ("paper_success", "success_rate", "rms_error")]
            except (TypeError, ValueError, KeyError):
                continue
            if None in r or any(v is None for v in r.values()):
                continue
            if up_to is None or ts <= up_to:
                rows.append(r)
    return rows


def write_eval_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite ``eval.csv`` with ``rows`` atomically (:func:`train.files.write_csv`).

    A kill leaves either the previous file or the new one, so rows are never cut or glued together.
    """
    write_csv(path, rows, EVAL_COLUMNS)
