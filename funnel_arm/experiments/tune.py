"""Tune the hyperparameters of PPO, SAC or TD3 on FunnelArm-v0 with Optuna, as rl-baselines3-zoo's ``-optimize``.

``funnel-arm tune --algo ppo --trials 40 --timesteps 100000 --study-dir tune/ppo [--workers 2] [--seed 0]``

A study is an Optuna study in SQLite, ``DIR/study.db``: a TPE sampler (multivariate, the first
:data:`STARTUP_TRIALS` trials drawn at random) proposes each trial's hyperparameters from the algorithm's
search space (:data:`SEARCH_SPACES`, after zoo's ``hyperparams_opt.py``) over the shipped
``train/hyperparams/ALGO.yml``; the trial trains one agent with :func:`train.trainer.train` on a seed of the
training range (or ``--seeds-per-trial K`` agents on K seeds, one after the other) and reports the objective
of each of the ``--evaluations`` periodic held-out evaluations that training runs anyway (``eval.csv``); a
median pruner stops a trial whose objective is below the median of earlier trials at the same evaluation. The
objective (:func:`objective_value`, maximised) is

    J = held-out success rate - min(RMS error [rad], 1)

on the ``--eval-episodes`` held-out seeds ``10^6 + i`` of the training scenario: the success rate counts in
steps of 1/episodes (0.05 for 20), RMS errors of agents that succeed are a few hundredths of a radian, so
J ranks by success first and by tracking error among equally successful agents. A trial's value is the
objective of its last evaluation (after ``--timesteps`` steps); with several seeds per trial, the lowest of
its seeds' values (:func:`trial_objective`), so that a setting ranks by its worst seed. The first trial of a
new study is the shipped setting (:data:`SHIPPED_PARAMS`), so that every study compares against it at its own
budget.

Resuming and workers: running the same command again continues the study until ``--trials`` trials
have finished (complete or pruned). Every trial records a heartbeat in the database; a trial whose worker
was killed is failed once its heartbeat is older than twice ``--heartbeat`` and run again with the same
hyperparameters and seed (Optuna's ``RetryHeartbeatStaleTrialCallback``). ``--workers W`` runs W processes on the
study, and more commands on the same ``--study-dir`` join it; a lock file makes the count exact, so the
study ends with exactly ``--trials`` finished trials, none run twice.

Several machines: ``--storage URL`` keeps the study in any Optuna storage instead (``postgresql://...``,
``mysql://...``, ``sqlite:///PATH``, or ``journal:PATH``, a journal file on a shared filesystem), and every
machine runs the same command with a ``--study-dir`` of its own for its trials' runs; the lock is then the
server's (or a POSIX lock beside the journal) (:func:`work`).

``DIR`` holds ``study.db``, ``trials/trial-NNNN/`` (each trial's ``hyperparams.yml``, ``eval.csv``, its
run record ``model.json`` with the wall time, and its final and best agents), ``trials.csv`` (one row per
trial) and ``best.yml``, the best trial's hyperparameters in zoo's format, which ``funnel-arm train
--hyperparams`` and ``funnel-arm sweep --hyperparams ALGO=...`` read. ``optuna-dashboard
sqlite:///DIR/study.db`` shows the study in a browser.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from funnel_env.errors import ParamError
from runner.seeds import ALGOS, ENV_ID, TRAIN_SEED_LIMIT
from train.config import check_timesteps, load_hyperparams, parse_kwargs_string
from train.run_config import MultiParamError, option

__all__ = [
    "STUDY_FILE",
    "BEST_FILE",
    "STORAGE_FILE",
    "JOURNAL_SCHEME",
    "STARTUP_TRIALS",
    "MAX_SEEDS_PER_TRIAL",
    "SEARCH_SPACES",
    "SHIPPED_PARAMS",
    "TuneConfig",
    "objective_value",
    "trial_objective",
    "sample_hyperparams",
    "python_literal",
    "study_name",
    "check_study_dir",
    "StorageError",
    "storage_url",
    "redact",
    "open_storage",
    "create_study",
    "work",
    "tune",
    "summarize",
]

STUDY_FILE = "study.db"
"""The SQLite database of the study inside ``--study-dir``."""
BEST_FILE = "best.yml"
"""The best trial's hyperparameters (zoo format) inside ``--study-dir``."""
TRIALS_FILE = "trials.csv"
TRIALS_DIR = "trials"
LOCK_FILE = ".trials.lock"
STORAGE_FILE = "storage.json"
"""With a storage other than the default: the storage and study whose trials ``--study-dir`` holds."""
JOURNAL_SCHEME = "journal:"
"""A storage ``journal:PATH`` is Optuna's journal file ``PATH`` (``journal:///abs/path.log``: ``/abs/path.log``)."""
STARTUP_TRIALS = 10
"""Trials drawn at random before TPE models the results, and completed trials before the pruner prunes (zoo's
``--n-startup-trials`` default)."""
RMS_CAP = 1.0
"""RMS errors (rad) above this, or not finite, count as this in the objective."""
MAX_RETRY = 3
"""How often a trial whose worker died is run again."""
MAX_SEEDS_PER_TRIAL = 100
"""Most agents (training seeds) per trial."""

_NET_ARCH_PPO = {"tiny": [64], "small": [64, 64], "medium": [256, 256]}
_NET_ARCH_OFF = {"small": [64, 64], "medium": [256, 256], "big": [400, 300]}

SEARCH_SPACES: dict[str, dict[str, str]] = {
    "ppo": {
        "n_envs": "categorical 4, 8, 16 (native batched env)",
        "n_steps": "categorical 64, 128, 256, 512, 1024 (per env)",
        "batch_size": "categorical 64, 128, 256, 512 (at most n_steps * n_envs)",
        "n_epochs": "categorical 5, 10, 20",
        "gamma": "1 - one_minus_gamma, log-uniform [0.001, 0.05]",
        "gae_lambda": "1 - one_minus_gae_lambda, log-uniform [0.001, 0.1]",
        "learning_rate": "log-uniform [1e-5, 2e-3]",
        "lr_schedule": "categorical constant, linear (zoo's lin_X: the learning rate falls linearly to 0 over the run)",
        "ent_coef": "log-uniform [1e-8, 0.1]",
        "clip_range": "categorical 0.1, 0.2, 0.3, 0.4",
        "max_grad_norm": "uniform [0.3, 2]",
        "net_arch": "tiny [64], small [64, 64], medium [256, 256] (policy and value nets)",
        "log_std_init": "uniform [-3, 0] (initial exploration noise)",
    },
    "sac": {
        "gamma": "categorical 0.95, 0.98, 0.99, 0.995, 0.999",
        "learning_rate": "log-uniform [1e-4, 3e-3]",
        "batch_size": "categorical 64, 128, 256, 512",
        "buffer_size": "categorical 10000, 100000, 300000",
        "learning_starts": "categorical 0, 1000, 5000, 10000",
        "train_freq": "categorical 1, 4, 8, 16, 32, 64",
        "gradient_steps": "max(1, round(train_freq * update_ratio)), update_ratio categorical 0.25, 0.5, 1",
        "tau": "categorical 0.001, 0.005, 0.01, 0.02, 0.05",
        "net_arch": "small [64, 64], medium [256, 256], big [400, 300]",
        "ent_coef": "'auto' (fixed)",
    },
}
SEARCH_SPACES["td3"] = {
    **{k: v for k, v in SEARCH_SPACES["sac"].items() if k != "ent_coef"},
    "noise_std": "uniform [0.05, 0.5] (Gaussian action noise)",
}
"""Each algorithm's search space (the keys of its zoo entry); the other keys come from the shipped file."""

SHIPPED_PARAMS: dict[str, dict[str, Any]] = {
    "ppo": {  # trial 15 of docs/results/tune/ppo, its learning rate falling linearly to 0
        "n_envs": 16,
        "n_steps": 64,
        "batch_size": 64,
        "one_minus_gamma": 0.0036971029649625607,
        "one_minus_gae_lambda": 0.016217577490156766,
        "learning_rate": 0.00045959809706373154,
        "lr_schedule": "linear",
        "ent_coef": 0.012147847253542041,
        "clip_range": 0.1,
        "n_epochs": 10,
        "max_grad_norm": 1.6692076306351464,
        "net_arch": "medium",
        "log_std_init": -0.40773857693449256,
    },
    "sac": {  # the setting before tuning with learning_starts 5000
        "gamma": 0.99,
        "learning_rate": 1e-3,
        "batch_size": 256,
        "buffer_size": 300_000,
        "learning_starts": 5000,
        "train_freq": 1,
        "update_ratio": 1.0,
        "tau": 0.01,
        "net_arch": "small",
    },
    "td3": {  # trial 3 of docs/results/tune/td3 with learning_starts 5000
        "gamma": 0.99,
        "learning_rate": 1e-3,
        "batch_size": 256,
        "buffer_size": 300_000,
        "learning_starts": 5000,
        "train_freq": 1,
        "update_ratio": 1.0,
        "tau": 0.01,
        "net_arch": "small",
        "noise_std": 0.2,
    },
}
"""The shipped ``train/hyperparams/ALGO.yml`` as parameters of the search space: a new study runs them first
(trial 0), so that every study holds the shipped setting at its own budget."""


@dataclass(frozen=True)
class TuneConfig:
    """The settings of a study (those stored with it must agree when it is continued).

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    trials : int
        Finished (complete or pruned) trials the study runs to, in total.
    timesteps : int
        Training steps of each trial, in ``[1, train.config.MAX_TIMESTEPS]``.
    study_dir : Path
        Directory of ``study.db``, ``trials/``, ``trials.csv`` and ``best.yml``.
    scenario : str
        Training scenario (its held-out seeds are the evaluation).
    seed : int
        Trial ``k`` trains on the seeds ``(seed + k * seeds_per_trial + j) mod 10^6``, ``j < seeds_per_trial``
        (``seed + k`` with one seed per trial); the samplers are seeded from it too.
    evaluations : int
        Periodic held-out evaluations per trial (the pruner's steps).
    eval_episodes : int
        Held-out episodes per evaluation.
    heartbeat : int
        Seconds between heartbeats of a running trial; a trial silent for twice this is failed and retried.
    seeds_per_trial : int
        Agents each trial trains, one per seed, one after the other; the trial's objective is the worst of
        theirs (:func:`trial_objective`).
    command : str, optional
        The command line (recorded in the study and in ``best.yml``).
    storage : str, optional
        The Optuna storage of the study, shared by workers on several machines: an RDB URL
        (``postgresql://USER:PASSWORD@HOST/DB``, ``mysql://...``, ``sqlite:///PATH``) or ``journal:PATH``, a
        journal file (:data:`JOURNAL_SCHEME`). Default: SQLite in ``study_dir/study.db``. Each machine keeps its
        own ``study_dir`` (its trials' runs, ``trials.csv``, ``best.yml``).
    study : str, optional
        The study's name in its storage (default ``funnel-arm-ALGO``).

    Raises
    ------
    ParamError
        Naming the field of a bad value: a seed outside the training range, more than
        :data:`MAX_SEEDS_PER_TRIAL` seeds per trial, more evaluations than steps, an unknown scenario, an empty
        study name (the counts' lower bounds are the command line's).
    """

    algo: str
    trials: int
    timesteps: int
    study_dir: Path
    scenario: str = "random"
    seed: int = 0
    evaluations: int = 10
    eval_episodes: int = 20
    heartbeat: int = 30
    seeds_per_trial: int = 1
    command: str | None = None
    storage: str | None = None
    study: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not (isinstance(self.seed, int) and 0 <= self.seed < TRAIN_SEED_LIMIT):
            raise ParamError("seed", f"{{param}} must be an integer in [0, {TRAIN_SEED_LIMIT}), got {self.seed!r}")
        if not 1 <= self.seeds_per_trial <= MAX_SEEDS_PER_TRIAL:
            raise ParamError(
                "seeds_per_trial", f"{{param}} must be in [1, {MAX_SEEDS_PER_TRIAL}], got {self.seeds_per_trial!r}"
            )
        check_timesteps(self.timesteps)
        if self.evaluations > self.timesteps:
            raise MultiParamError(
                "evaluations",
                f"{{param}} must be at most {{param:timesteps}} ({self.timesteps}), got {self.evaluations!r}",
            )
        from funnel_env.scenarios import get_scenario

        try:
            get_scenario(self.scenario)
        except ValueError as exc:
            raise ParamError("scenario", f"{{param}}: {exc}") from None
        if self.study is not None and not self.study.strip():
            raise ParamError("study", "{param} must not be empty")

    def name(self) -> str:
        """The study's name in its storage: ``study``, default :func:`study_name` of ``algo``."""
        return self.study or study_name(self.algo)

    def settings(self) -> dict[str, Any]:
        """What the study records and checks when it is continued."""
        d = asdict(self)
        keys = ("algo", "timesteps", "scenario", "evaluations", "eval_episodes", "seed", "seeds_per_trial")
        return {k: d[k] for k in keys}

    def trial_seeds(self, number: int, base_seed: int | None = None) -> list[int]:
        """The training seeds of trial ``number`` (``base_seed``: the study's ``seed``, default this one's)."""
        base = self.seed if base_seed is None else base_seed
        k = self.seeds_per_trial
        return [(base + number * k + j) % TRAIN_SEED_LIMIT for j in range(k)]


_CHECKED = ("timesteps", "scenario", "evaluations", "eval_episodes", "seeds_per_trial")
"""The settings a continued study must share (its other settings are ``algo`` and the name)."""
_SETTING_DEFAULTS = {"seeds_per_trial": 1}  # settings added later: what a study recorded before them used


def study_name(algo: str) -> str:
    """The name of the study of ``algo`` in its database."""
    return f"funnel-arm-{algo}"


# -- objective and search spaces -----------------------------------------------------------------------
def objective_value(row: dict[str, Any]) -> float:
    """The objective of one held-out evaluation: success rate - min(RMS error, :data:`RMS_CAP`).

    Parameters
    ----------
    row : dict
        A periodic evaluation (:func:`train.trainer.evaluate_now`; keys ``success_rate`` and ``rms_error``).

    Returns
    -------
    float
        In ``[-1, 1]``; a non-finite RMS error counts as :data:`RMS_CAP`.
    """
    rms = float(row["rms_error"])
    if not math.isfinite(rms):
        rms = RMS_CAP
    return float(row["success_rate"]) - min(rms, RMS_CAP)


def _sample_ppo(trial: Any) -> dict[str, Any]:
    n_envs = trial.suggest_categorical("n_envs", [4, 8, 16])
    n_steps = trial.suggest_categorical("n_steps", [64, 128, 256, 512, 1024])
    batch_size = trial.suggest_categorical("batch_size", [64, 128, 256, 512])
    one_minus_gamma = trial.suggest_float("one_minus_gamma", 1e-3, 0.05, log=True)
    one_minus_gae_lambda = trial.suggest_float("one_minus_gae_lambda", 1e-3, 0.1, log=True)
    learning_rate = trial.suggest_float("learning_rate", 1e-5, 2e-3, log=True)
    lr_schedule = trial.suggest_categorical("lr_schedule", ["constant", "linear"])
    ent_coef = trial.suggest_float("ent_coef", 1e-8, 0.1, log=True)
    clip_range = trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3, 0.4])
    n_epochs = trial.suggest_categorical("n_epochs", [5, 10, 20])
    max_grad_norm = trial.suggest_float("max_grad_norm", 0.3, 2.0)
    net = _NET_ARCH_PPO[trial.suggest_categorical("net_arch", list(_NET_ARCH_PPO))]
    log_std_init = trial.suggest_float("log_std_init", -3.0, 0.0)
    return {
        "n_envs": n_envs,
        "n_steps": n_steps,
        "batch_size": min(batch_size, n_steps * n_envs),
        "n_epochs": n_epochs,
        "gamma": 1.0 - one_minus_gamma,
        "gae_lambda": 1.0 - one_minus_gae_lambda,
        "learning_rate": learning_rate if lr_schedule == "constant" else f"lin_{learning_rate!r}",
        "ent_coef": ent_coef,
        "clip_range": clip_range,
        "max_grad_norm": max_grad_norm,
        "policy_kwargs": {"log_std_init": log_std_init, "net_arch": {"pi": list(net), "vf": list(net)}},
    }


def _sample_off_policy(trial: Any, algo: str) -> dict[str, Any]:
    gamma = trial.suggest_categorical("gamma", [0.95, 0.98, 0.99, 0.995, 0.999])
    learning_rate = trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True)
    batch_size = trial.suggest_categorical("batch_size", [64, 128, 256, 512])
    buffer_size = trial.suggest_categorical("buffer_size", [10_000, 100_000, 300_000])
    learning_starts = trial.suggest_categorical("learning_starts", [0, 1000, 5000, 10_000])
    train_freq = trial.suggest_categorical("train_freq", [1, 4, 8, 16, 32, 64])
    update_ratio = trial.suggest_categorical("update_ratio", [0.25, 0.5, 1.0])
    tau = trial.suggest_categorical("tau", [0.001, 0.005, 0.01, 0.02, 0.05])
    net = _NET_ARCH_OFF[trial.suggest_categorical("net_arch", list(_NET_ARCH_OFF))]
    hp: dict[str, Any] = {
        "gamma": gamma,
        "learning_rate": learning_rate,
        "batch_size": batch_size,
        "buffer_size": buffer_size,
        "learning_starts": learning_starts,
        "train_freq": train_freq,
        "gradient_steps": max(1, round(train_freq * update_ratio)),
        "tau": tau,
        "policy_kwargs": {"net_arch": list(net)},
    }
    if algo == "sac":
        hp["ent_coef"] = "auto"
    else:
        hp["noise_type"] = "normal"
        hp["noise_std"] = trial.suggest_float("noise_std", 0.05, 0.5)
    return hp


def sample_hyperparams(algo: str, trial: Any, timesteps: int) -> dict[str, Any]:
    """A trial's hyperparameters: the shipped zoo entry of ``algo`` with the sampled keys replaced.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
    trial : optuna.trial.Trial or optuna.trial.FixedTrial
        Where the values come from (``FixedTrial(params)`` rebuilds a trial's entry from its params).
    timesteps : int
        The entry's ``n_timesteps``.

    Returns
    -------
    dict
        A zoo entry (``policy_kwargs`` as a ``dict(...)`` string, like the shipped files).
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {algo!r}")
    sampled = _sample_ppo(trial) if algo == "ppo" else _sample_off_policy(trial, algo)
    entry = load_hyperparams(algo)
    base_kwargs = entry.get("policy_kwargs") or {}
    if isinstance(base_kwargs, str):
        base_kwargs = parse_kwargs_string(base_kwargs)
    policy_kwargs = {**base_kwargs, **sampled.pop("policy_kwargs")}
    entry.update(sampled)
    entry["policy_kwargs"] = python_literal(policy_kwargs)
    entry["n_timesteps"] = int(timesteps)
    return entry


def python_literal(obj: Any) -> str:
    """Write a value as the Python literal zoo's files use (``dict(net_arch=[64, 64])``).

    :func:`train.config.parse_kwargs_string` reads it back to an equal value.
    """
    if isinstance(obj, dict):
        if all(isinstance(k, str) and k.isidentifier() for k in obj):
            return "dict(" + ", ".join(f"{k}={python_literal(v)}" for k, v in obj.items()) + ")"
        return "{" + ", ".join(f"{python_literal(k)}: {python_literal(v)}" for k, v in obj.items()) + "}"
    if isinstance(obj, list):
        return "[" + ", ".join(python_literal(v) for v in obj) + "]"
    if isinstance(obj, tuple):
        return "(" + "".join(f"{python_literal(v)}, " for v in obj).rstrip() + ")"
    return repr(obj)


# -- the study directory -------------------------------------------------------------------------------
def _read_studies(db: Path) -> list[tuple[str, dict[str, Any]]]:
    """``(name, settings)`` of every study in ``db``, read without writing to it."""
    import sqlite3

    try:
        con = sqlite3.connect(f"{db.resolve().as_uri()}?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise ParamError("study_dir", f"{{param}}: cannot open {db} ({exc})") from None
    try:
        studies = con.execute("SELECT study_id, study_name FROM studies").fetchall()
        attrs = con.execute("SELECT study_id, value_json FROM study_user_attributes WHERE key = 'settings'").fetchall()
    except sqlite3.Error as exc:
        raise ParamError("study_dir", f"{{param}}: {db} is not an Optuna study database ({exc})") from None
    finally:
        con.close()
    settings = {}
    for sid, value in attrs:
        try:
            settings[sid] = json.loads(value)
        except (TypeError, ValueError):
            settings[sid] = {}
    return [(name, settings.get(sid) or {}) for sid, name in studies]


def check_study_dir(cfg: TuneConfig) -> None:
    """Check ``cfg.study_dir`` (and ``cfg.storage``) before anything is written to either.

    Raises
    ------
    StorageError
        If ``cfg.storage`` cannot be opened (see :func:`open_storage`).
    ParamError
        Naming ``study_dir`` if it is a file, cannot be written, holds a database that is not an Optuna
        study, trials without a database, or (with ``cfg.storage``) a local study or the trials of another
        storage's study; ``algo`` if its study is another algorithm's; the setting (``timesteps``,
        ``scenario``, ``evaluations``, ``eval_episodes``, ``seeds_per_trial``) its study was run with otherwise.
    """
    d = Path(cfg.study_dir)
    if d.exists() and not d.is_dir():
        raise ParamError("study_dir", f"{{param}}: {d} is a file, not a directory")
    db = d / STUDY_FILE
    if _shared(cfg):
        if db.exists():
            raise ParamError(
                "study_dir", f"{{param}}: {d} holds a local study ({STUDY_FILE}); choose another {{param}}"
            )
        marker = _read_marker(d)
        if marker is None and (d / TRIALS_DIR).exists():
            raise ParamError(
                "study_dir", f"{{param}}: {d} holds {TRIALS_DIR}/ of an unknown study; choose another {{param}}"
            )
        mixed = ParamError(
            "study_dir",
            f"{{param}}: {d} holds the trials of the study {(marker or {}).get('study')!r} in "
            f"{(marker or {}).get('storage')}; choose another {{param}}",
        )
        if marker is not None and {k: marker.get(k) for k in ("storage", "study")} != {
            k: v for k, v in _marker(cfg, None).items() if k != "uid"
        }:
            raise mixed
        storage = open_storage(cfg)
        try:
            study_id = storage.get_study_id_from_name(cfg.name())
        except KeyError:
            study_id = None
        attrs = storage.get_study_user_attrs(study_id) if study_id is not None else {}
        if marker is not None and marker.get("uid") != attrs.get("uid"):  # the study was deleted and made anew
            raise mixed
        studies = [(cfg.name(), attrs.get("settings") or {})] if study_id is not None else []
        where = redact(storage_url(cfg))
    else:
        studies = _read_studies(db) if db.exists() else []
        if not db.exists() and (d / TRIALS_DIR).exists():
            raise ParamError(
                "study_dir", f"{{param}}: {d} holds {TRIALS_DIR}/ but no {STUDY_FILE}; choose another {{param}}"
            )
        where = str(db)
    place = "study_name" if _shared(cfg) else "study_dir"  # the command's name of what to choose anew
    for name, settings in studies:
        other = settings.get("algo", name)
        if name != cfg.name() or other != cfg.algo:
            raise MultiParamError(
                "algo",
                f"{{param}} {cfg.algo}: {where} holds the study {name!r} of {other}; continue it with {{param}} "
                f"{other} or choose another {{param:{place}}}",
            )
        if settings:
            settings = {**_SETTING_DEFAULTS, **settings}
        for key in _CHECKED:
            if key in settings and settings[key] != getattr(cfg, key):
                raise MultiParamError(
                    key,
                    f"{{param}} {getattr(cfg, key)}: the study {name!r} in {where} was run with {{param}} "
                    f"{settings[key]}; continue it with the same value or choose another {{param:{place}}}",
                )
    if d.exists() and not _writable(d):
        raise ParamError("study_dir", f"{{param}}: cannot write in {d}")


def _writable(d: Path) -> bool:
    from runner.files import probe_write

    try:
        probe_write(d)
    except OSError:
        return False
    return True


# -- storages ------------------------------------------------------------------------------------------
class StorageError(ValueError):
    """A storage that cannot be used (the message starts with the redacted URL)."""


def storage_url(cfg: TuneConfig) -> str:
    """The study's storage: ``cfg.storage`` (SQLite and journal paths made absolute), default ``study_dir/study.db``."""
    if cfg.storage is None:
        return f"sqlite:///{Path(cfg.study_dir).resolve() / STUDY_FILE}"
    journal = _journal_path(cfg.storage)
    if journal is not None:
        return JOURNAL_SCHEME + str(journal.resolve())
    if cfg.storage.startswith("sqlite:///") and cfg.storage != "sqlite:///:memory:":
        return "sqlite:///" + str(Path(cfg.storage[len("sqlite:///") :]).resolve())
    return cfg.storage


def _shared(cfg: TuneConfig) -> bool:
    """Whether the study is in a storage other than the default ``study_dir/study.db``."""
    return cfg.storage is not None and storage_url(cfg) != f"sqlite:///{Path(cfg.study_dir).resolve() / STUDY_FILE}"


def redact(url: str) -> str:
    """``url`` with its password, if any, shown as ``***``."""
    if url.startswith(JOURNAL_SCHEME):
        return url
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # not a URL: shown without what follows a scheme's "//user:"
        head, sep, rest = url.partition("://")
        return head + sep + (("***@" + rest.split("@", 1)[1]) if "@" in rest else rest)


def _journal_path(url: str) -> Path | None:
    if not url.startswith(JOURNAL_SCHEME):
        return None
    rest = url[len(JOURNAL_SCHEME) :]
    return Path(rest[2:] if rest.startswith("//") else rest)


def _dialect(url: str) -> str:
    """``journal``, or the SQLAlchemy backend of an RDB URL (``sqlite``, ``postgresql``, ``mysql``, ...)."""
    if url.startswith(JOURNAL_SCHEME):
        return "journal"
    from sqlalchemy.engine import make_url

    return make_url(url).get_backend_name()


def _one_line_error(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None)  # SQLAlchemy's DBAPIError: the driver's message
    text = str(orig if orig is not None else exc).strip().splitlines()
    return " ".join(text[0].split()) if text else type(exc).__name__


def open_storage(cfg: TuneConfig) -> Any:
    """The study's Optuna storage, with heartbeats (RDB) and the retry of a killed worker's trial.

    Parameters
    ----------
    cfg : TuneConfig
        ``storage`` (an RDB URL or ``journal:PATH``; default SQLite in ``study_dir``) and ``heartbeat``: a
        running trial of an RDB storage sends one every ``heartbeat`` s and is failed, and queued again with its
        parameters and seed (Optuna's ``RetryFailedTrialCallback``, up to :data:`MAX_RETRY` times), once its
        last one is older than ``2 heartbeat`` s. A journal has no heartbeats: there a running trial whose
        worker holds no lock on it is failed and queued again (:func:`work`).

    Raises
    ------
    StorageError
        One line: the URL (its password hidden) and why it cannot be used (an unknown scheme, a driver not
        installed, a server that cannot be reached, a path whose directory does not exist, an in-memory
        database, which workers cannot share).
    """
    import inspect

    import optuna

    _quiet_optuna()
    url = storage_url(cfg)
    shown = redact(url)
    journal = _journal_path(url)
    if journal is not None:
        if not journal.parent.is_dir():
            raise StorageError(f"{shown}: the directory {journal.parent} does not exist")
        if journal.is_dir():
            raise StorageError(f"{shown}: {journal} is a directory, not a journal file")
        from optuna.storages.journal import JournalFileBackend

        try:
            return optuna.storages.JournalStorage(JournalFileBackend(str(journal)))
        except (OSError, ValueError) as exc:
            raise StorageError(f"{shown}: {_one_line_error(exc)}") from None
    try:
        dialect = _dialect(url)
    except Exception as exc:
        raise StorageError(
            f"{shown}: not a storage URL ({_one_line_error(exc)}); use sqlite:///PATH, "
            f"postgresql://USER:PASSWORD@HOST/DB, mysql://USER:PASSWORD@HOST/DB or {JOURNAL_SCHEME}PATH"
        ) from None
    if dialect not in _LOCKS:
        raise StorageError(
            f"{shown}: {dialect} is not supported; use sqlite:///PATH, postgresql://..., mysql://... "
            f"or {JOURNAL_SCHEME}PATH"
        )
    if dialect == "sqlite":
        path = url[len("sqlite:///") :] if url.startswith("sqlite:///") else ""
        if path in ("", ":memory:"):
            raise StorageError(f"{shown}: an in-memory database cannot be shared by workers; give a file")
        if not Path(path).parent.is_dir():
            raise StorageError(f"{shown}: the directory {Path(path).parent} does not exist")
        engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 120}}
    else:
        engine_kwargs = {"pool_pre_ping": True}  # a worker idles for a trial's length between its queries
    callback_arg = "failed_trial_callback"
    if "heartbeat_stale_trial_callback" in inspect.signature(optuna.storages.RDBStorage).parameters:
        callback_arg = "heartbeat_stale_trial_callback"  # optuna >= 4.9
    guard = None
    try:
        if dialect in _ServerLock._SQL:  # two machines starting on an empty database would both create its tables
            guard = _ServerLock(url, "", kind="tables")
            guard.acquire()
        return optuna.storages.RDBStorage(
            url,
            engine_kwargs=engine_kwargs,
            heartbeat_interval=cfg.heartbeat,
            grace_period=2 * cfg.heartbeat,
            **{callback_arg: _retry_callback()},
        )
    except ImportError as exc:  # Optuna's, from the driver's ModuleNotFoundError
        missing = getattr(exc.__cause__, "name", None) or exc.name or "its database driver"
        raise StorageError(
            f"{shown}: the driver {missing} is not installed (pip install 'funnel-arm[tune-db]' for PostgreSQL)"
        ) from None
    except Exception as exc:  # SQLAlchemy's errors: a server that cannot be reached, a bad database
        raise StorageError(f"{shown}: {_one_line_error(exc)}") from None
    finally:
        if guard is not None:
            guard.close()


def _storage(cfg: TuneConfig) -> Any:
    return open_storage(cfg)


def _marker(cfg: TuneConfig, uid: str | None) -> dict[str, Any]:
    return {"storage": redact(storage_url(cfg)), "study": cfg.name(), "uid": uid}


def _read_marker(d: Path) -> dict[str, Any] | None:
    try:
        return json.loads((d / STORAGE_FILE).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise ParamError("study_dir", f"{{param}}: cannot read {d / STORAGE_FILE} ({exc})") from None


class _FileLock:
    """An exclusive ``flock`` on a file, released by the kernel when its process dies (one machine)."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "a")  # noqa: SIM115 - held for the worker's life

    def acquire(self) -> None:
        import fcntl

        fcntl.flock(self._fh, fcntl.LOCK_EX)

    def release(self) -> None:
        import fcntl

        fcntl.flock(self._fh, fcntl.LOCK_UN)

    def hold_trial(self, number: int) -> None:
        """Nothing: an RDB storage's heartbeats tell a running trial from a dead one."""

    def release_trial(self, number: int) -> None:
        """Nothing (see :meth:`hold_trial`)."""

    def close(self) -> None:
        self._fh.close()


_JOURNAL_FDS: dict[str, int] = {}  # a POSIX lock lasts while its process keeps every descriptor of the file open


class _JournalLock(_FileLock):
    """POSIX record locks on ``JOURNAL.trials.lock`` (``fcntl``, which NFS shares between machines).

    Byte 0 is the study's lock; byte ``1 + N`` is held by the worker that runs trial ``N``, so that a running
    trial whose byte is free has lost its worker (the kernel, or the NFS server, frees a dead process's locks).
    """

    def __init__(self, path: Path) -> None:
        import os

        key = str(path.resolve())
        if key not in _JOURNAL_FDS:
            _JOURNAL_FDS[key] = os.open(key, os.O_RDWR | os.O_CREAT, 0o666)
        self._fd = _JOURNAL_FDS[key]

    def _lock(self, op: int, start: int) -> None:
        import fcntl

        fcntl.lockf(self._fd, op, 1, start)

    def acquire(self) -> None:
        import fcntl

        self._lock(fcntl.LOCK_EX, 0)

    def release(self) -> None:
        import fcntl

        self._lock(fcntl.LOCK_UN, 0)

    def hold_trial(self, number: int) -> None:
        import fcntl

        self._lock(fcntl.LOCK_EX | fcntl.LOCK_NB, 1 + number)

    def release_trial(self, number: int) -> None:
        import fcntl

        self._lock(fcntl.LOCK_UN, 1 + number)

    def trial_alive(self, number: int) -> bool:
        """Whether another process holds trial ``number``'s byte (call without holding it)."""
        import fcntl

        try:
            self._lock(fcntl.LOCK_EX | fcntl.LOCK_NB, 1 + number)
        except OSError:
            return True
        self._lock(fcntl.LOCK_UN, 1 + number)
        return False

    def close(self) -> None:
        """Nothing: the descriptor stays open for the process's other locks on the file."""


class _ServerLock(_FileLock):
    """A database server's named lock (PostgreSQL's advisory lock, MySQL's ``GET_LOCK``) on a connection of its own.

    The server frees it when the connection ends, also when its worker is killed.
    """

    _SQL = {
        "postgresql": ("SELECT pg_advisory_lock(:key)", "SELECT pg_advisory_unlock(:key)"),
        "mysql": ("SELECT GET_LOCK(:name, -1)", "SELECT RELEASE_LOCK(:name)"),
    }

    def __init__(self, url: str, name: str, kind: str = "study") -> None:
        import hashlib

        import sqlalchemy
        from sqlalchemy.pool import NullPool

        self._engine = sqlalchemy.create_engine(url, poolclass=NullPool)
        self._lock_sql, self._unlock_sql = (sqlalchemy.text(q) for q in self._SQL[self._engine.dialect.name])
        digest = hashlib.blake2b(f"funnel-arm tune {kind} {name}".encode(), digest_size=8).digest()
        self._params = {"key": int.from_bytes(digest, "big", signed=True), "name": f"funnel-arm:{digest.hex()}"}
        self._conn: Any = None

    def acquire(self) -> None:
        conn = self._engine.connect()
        try:
            conn.execute(self._lock_sql, self._params)
        except BaseException:
            conn.close()
            raise
        self._conn = conn

    def release(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.execute(self._unlock_sql, self._params)
            finally:
                conn.close()

    def close(self) -> None:
        self.release()
        self._engine.dispose()


_LOCKS = ("sqlite", "postgresql", "mysql", "journal")  # the storages whose study lock is known


def _study_lock(cfg: TuneConfig) -> _FileLock:
    """The lock under which a worker counts the trials and creates its next one (one at a time per study)."""
    url = storage_url(cfg)
    dialect = _dialect(url)
    if dialect == "journal":
        return _JournalLock(Path(str(_journal_path(url)) + ".trials.lock"))  # not .lock: Optuna's
    if dialect == "sqlite":  # beside the database (for the default study: study_dir/.trials.lock)
        return _FileLock(Path(url[len("sqlite:///") :]).parent / LOCK_FILE)
    return _ServerLock(url, cfg.name())


def _retry_callback() -> Any:
    """Optuna's callback that queues a failed trial again with its parameters (and user attributes)."""
    import optuna

    if hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback"):  # optuna >= 4.9
        return optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)
    return optuna.storages.RetryFailedTrialCallback(max_retry=MAX_RETRY)  # pragma: no cover - optuna < 4.9


def _fail_dead_trials(study: Any, lock: _FileLock) -> list[int]:
    """Fail (and queue again) the trials whose worker died; returns their numbers. Call under ``lock``.

    Optuna fails a running trial whose heartbeat is older than the grace period
    (``optuna.storages.fail_stale_trials``); a worker killed after it created a trial but before the trial's
    first heartbeat leaves a running trial without one, which Optuna never fails. A worker creates its
    trials under the lock and marks them (user attribute ``started``) before it releases the lock, so a
    running trial without the mark, seen under the lock, has lost its worker. In a journal (no heartbeats) a
    running trial has lost its worker when no process holds its lock (:class:`_JournalLock`).
    """
    import optuna
    from optuna.trial import TrialState

    optuna.storages.fail_stale_trials(study)
    running = study.get_trials(states=(TrialState.RUNNING,))
    dead = [t.number for t in running if t.user_attrs.get("started") != t.number]
    if isinstance(lock, _JournalLock):
        dead += [t.number for t in running if t.number not in dead and not lock.trial_alive(t.number)]
    retry = _retry_callback()
    for number in dead:
        study.tell(number, state=TrialState.FAIL, skip_if_finished=True)
        (frozen,) = [t for t in study.get_trials(states=(TrialState.FAIL,)) if t.number == number]
        retry(study, frozen)
    return dead


def _quiet_optuna() -> None:
    import warnings

    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)  # a failed trial is re-raised; Ctrl-C needs no traceback
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


def create_study(cfg: TuneConfig, shipped_first: bool = True) -> Any:
    """Create the study in its storage (default ``cfg.study_dir/study.db``) or open it, and record its settings.

    Call :func:`check_study_dir` first. With ``cfg.storage``, ``study_dir/storage.json`` records the storage
    (its password hidden) and the study, so that the directory's trials are never mixed with another study's.

    Parameters
    ----------
    cfg : TuneConfig
    shipped_first : bool
        Queue :data:`SHIPPED_PARAMS` as the first trial of a study that has none yet.

    Returns
    -------
    optuna.Study
    """
    import uuid

    import optuna

    from runner.files import atomic_write

    _quiet_optuna()
    Path(cfg.study_dir).mkdir(parents=True, exist_ok=True)
    storage = _storage(cfg)
    lock = _study_lock(cfg)
    lock.acquire()
    try:
        study = optuna.create_study(storage=storage, study_name=cfg.name(), direction="maximize", load_if_exists=True)
        if "settings" not in study.user_attrs:
            study.set_user_attr("settings", cfg.settings())
            study.set_user_attr("objective", "held-out success rate - min(RMS error [rad], 1), last evaluation")
            study.set_user_attr("command", cfg.command)
            study.set_user_attr("uid", uuid.uuid4().hex)
            if shipped_first and not study.get_trials(deepcopy=False):
                study.enqueue_trial(SHIPPED_PARAMS[cfg.algo], user_attrs={"shipped": True})
    finally:
        lock.release()
        lock.close()
    if _shared(cfg):
        marker = Path(cfg.study_dir) / STORAGE_FILE
        text = json.dumps(_marker(cfg, study.user_attrs.get("uid")), indent=1) + "\n"
        if not marker.exists():
            atomic_write(marker, lambda p: p.write_text(text))
    return study


def _load_study(cfg: TuneConfig, sampler: Any = None, pruner: Any = None) -> Any:
    import optuna

    return optuna.load_study(study_name=cfg.name(), storage=_storage(cfg), sampler=sampler, pruner=pruner)


# -- trials --------------------------------------------------------------------------------------------
def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def trial_objective(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """A trial's result from its runs (one per seed): the run with the lowest objective speaks for it.

    Parameters
    ----------
    runs : list of dict
        Each run's ``value`` (:func:`objective_value` of its last evaluation), ``success_rate``, ``rms_error``,
        ``paper_success``, ``paper_rms_error``, ``wall_time_s``, ``timesteps_done`` and ``time_to_success``
        (``None`` or a dict with ``timesteps`` and ``wall_time_s``).

    Returns
    -------
    dict
        ``value`` (the lowest of the runs' values), that run's success and RMS errors, ``wall_time_s`` summed
        over the runs, ``timesteps_done`` per run (the largest), and ``time_to_success``: the slowest run's,
        ``None`` if a run never reached it.
    """
    if not runs:
        raise ValueError("runs must hold at least one run")
    worst = min(runs, key=lambda r: r["value"])
    tts = [r.get("time_to_success") for r in runs]
    slowest = None
    if all(isinstance(t, dict) for t in tts):
        slowest = max(tts, key=lambda t: (t.get("wall_time_s") or 0.0, t.get("timesteps") or 0))
    walls = [r.get("wall_time_s") for r in runs]
    return {
        "value": worst["value"],
        **{k: worst.get(k) for k in ("success_rate", "rms_error", "paper_success", "paper_rms_error")},
        "wall_time_s": round(sum(walls), 1) if all(w is not None for w in walls) else None,
        "timesteps_done": max((r.get("timesteps_done") or 0) for r in runs),
        "time_to_success": slowest,
    }


def _objective(cfg: TuneConfig, lock: _FileLock, worker: int = 0) -> Callable[[Any], float]:
    import os

    import optuna
    import yaml

    from train.run_config import TrainConfig
    from train.trainer import train

    base_seed = int(_load_study(cfg).user_attrs.get("settings", {}).get("seed", cfg.seed))
    n_eval = cfg.evaluations

    def objective(trial: Any) -> float:
        beat = getattr(trial.storage, "record_heartbeat", None)  # an RDB storage's (a journal has none)
        if callable(beat):  # Optuna's heartbeat thread sends the first one asynchronously: a trial marked
            beat(trial._trial_id)  # started has one, so a killed worker's trial is always found stale
        trial.set_user_attr("started", trial.number)  # before the lock is released (see _fail_dead_trials)
        lock.hold_trial(trial.number)
        lock.release()  # the trial exists in the study now: other workers may create theirs
        try:
            return run(trial)
        finally:
            lock.release_trial(trial.number)

    def run(trial: Any) -> float:
        seeds = trial.user_attrs.get("seeds")  # a retried trial keeps its seeds
        if not isinstance(seeds, list):
            seed = trial.user_attrs.get("seed")  # (a trial of a study recorded before "seeds")
            seeds = [seed] if isinstance(seed, int) else cfg.trial_seeds(trial.number, base_seed)
        entry = sample_hyperparams(cfg.algo, trial, cfg.timesteps)
        tdir = Path(cfg.study_dir) / TRIALS_DIR / f"trial-{trial.number:04d}"
        tdir.mkdir(parents=True, exist_ok=False)
        hp_path = tdir / "hyperparams.yml"
        hp_path.write_text(yaml.safe_dump({ENV_ID: entry}, sort_keys=False))
        trial.set_user_attr("seed", seeds[0])
        trial.set_user_attr("seeds", seeds)
        trial.set_user_attr("worker", {"index": worker, "pid": os.getpid()})
        trial.set_user_attr("hyperparams", entry)
        trial.set_user_attr("run_dir", str(tdir))
        n_envs = int(entry.get("n_envs", 1))
        # the K-th evaluation comes at most K (n_envs - 1) steps late: K evaluations fit into the budget
        eval_freq = max(1, cfg.timesteps // n_eval - (n_envs - 1))
        t0 = time.time()
        runs: list[dict[str, Any]] = []
        pruned = False
        for j, seed in enumerate(seeds):
            run_dir = tdir if len(seeds) == 1 else tdir / f"seed-{seed}"
            last_run = j == len(seeds) - 1
            seen: dict[str, Any] = {"index": 0, "row": None}

            def on_evaluation(row: dict[str, Any], j: int = j, last_run: bool = last_run, seen: dict = seen) -> bool:
                nonlocal pruned
                seen["index"] += 1
                seen["row"] = row
                # run j's evaluations are the pruner's steps j E + 1 .. (j + 1) E (E = --evaluations)
                trial.report(objective_value(row), j * n_eval + seen["index"])
                budget_spent = seen["index"] >= n_eval
                if budget_spent and last_run:
                    return False
                if trial.should_prune():
                    pruned = True
                    return False
                return not budget_spent

            try:
                run_cfg = TrainConfig(
                    algo=cfg.algo,
                    scenario=cfg.scenario,
                    timesteps=cfg.timesteps,
                    seed=seed,
                    hyperparams=str(hp_path),
                    eval_freq=eval_freq,
                    eval_episodes=cfg.eval_episodes,
                    checkpoint_freq=0,
                )
                command = f"{cfg.command} (trial {trial.number}, seed {seed})" if cfg.command else None
                train(run_cfg, run_dir, progress_bar=False, on_evaluation=on_evaluation, command=command)
            except (AssertionError, ValueError) as exc:  # as zoo: settings whose training diverges (NaN) are pruned
                trial.set_user_attr("error", _one_line(f"seed {seed}: {type(exc).__name__}: {exc}")[:500])
                raise optuna.TrialPruned(f"training failed: {exc}") from None
            finally:
                for sub in ("checkpoint", "tb"):  # the replay buffer and logs are not needed after the trial
                    shutil.rmtree(run_dir / sub, ignore_errors=True)
            record = json.loads((run_dir / "model.json").read_text())
            row = seen["row"]
            if row is not None:
                runs.append(
                    {
                        "seed": seed,
                        "value": objective_value(row),
                        **{
                            k: float(row[k]) if math.isfinite(float(row[k])) else None
                            for k in ("success_rate", "rms_error", "paper_success", "paper_rms_error")
                        },
                        "evaluations": seen["index"],
                        "wall_time_s": record.get("wall_time_s"),
                        "timesteps_done": record.get("timesteps_done"),
                        "time_to_success": record.get("time_to_success"),
                    }
                )
            if row is None or pruned:
                break
        trial.set_user_attr("trial_time_s", round(time.time() - t0, 1))
        trial.set_user_attr("evaluations", sum(r["evaluations"] for r in runs))
        if not runs:
            raise optuna.TrialPruned("no evaluation")
        result = trial_objective(runs)
        for k, v in result.items():
            if k != "value":
                trial.set_user_attr(k, v)
        if len(seeds) > 1:
            trial.set_user_attr("runs", runs)
        if pruned or len(runs) < len(seeds):
            raise optuna.TrialPruned(f"pruned at evaluation {runs[-1]['evaluations']} of seed {runs[-1]['seed']}")
        return result["value"]

    return objective


def _trial_line(trial: Any) -> str:
    a = trial.user_attrs
    state = trial.state.name.lower()
    head = f"trial {trial.number}{' (shipped setting)' if a.get('shipped') else ''} {state}"
    if trial.value is not None:
        head += f": J {trial.value:.4f}"
    parts = []
    if a.get("success_rate") is not None:
        parts.append(f"success {a['success_rate']:.2f}")
    if a.get("rms_error") is not None:
        parts.append(f"RMS {a['rms_error']:.4f}")
    if a.get("evaluations") is not None:
        parts.append(f"after {a['evaluations']} evaluations")
    seeds = a.get("seeds") or ([a["seed"]] if a.get("seed") is not None else [])
    if seeds:
        parts.append(("seed " if len(seeds) == 1 else "seeds ") + " ".join(map(str, seeds)))
    if a.get("timesteps_done") is not None:
        parts.append(f"{a['timesteps_done']} steps in {a.get('wall_time_s')} s")
    if a.get("error"):
        parts.append(a["error"][:120])
    return head + (" (" + ", ".join(parts) + ")" if parts else "")


def work(cfg: TuneConfig, worker: int = 0, pruner: Any = None, log: Callable[[str], None] = print) -> int:
    """Run trials of the study until ``cfg.trials`` trials have finished (complete or pruned).

    Several workers (processes, on one machine or, with ``cfg.storage``, on several) may run this on one
    study at once. A trial is created under the study's lock after counting the finished and running ones,
    so the study ends with exactly ``cfg.trials`` finished trials. The lock is a ``flock`` on
    ``.trials.lock`` beside a SQLite database, the server's advisory lock for PostgreSQL (``GET_LOCK`` for
    MySQL), a POSIX lock on ``JOURNAL.trials.lock`` for a journal file; the kernel or the server frees it when its
    worker dies. A worker that finds the remaining trials running elsewhere waits for them (a trial of a
    killed worker is failed after its grace period and run again here). Each trial's run is in this
    worker's ``cfg.study_dir/trials/trial-NNNN`` (trial numbers are unique in the study).

    Parameters
    ----------
    cfg : TuneConfig
    worker : int
        This worker's index (it seeds the sampler together with ``cfg.seed`` and the trials so far).
    pruner : optuna.pruners.BasePruner, optional
        Default ``MedianPruner(n_startup_trials=STARTUP_TRIALS, n_warmup_steps=evaluations // 3)``.
    log : callable
        Where the line of each finished trial goes.

    Returns
    -------
    int
        The number of trials this worker ran.
    """
    import numpy as np
    import optuna
    from optuna.trial import TrialState

    _quiet_optuna()
    n_before = len(_load_study(cfg).get_trials(deepcopy=False))
    entropy = [cfg.seed, worker, n_before]
    if _shared(cfg):  # workers of one index on two machines must not draw the same settings
        import hashlib
        import socket

        entropy.append(int.from_bytes(hashlib.blake2b(socket.gethostname().encode(), digest_size=4).digest(), "big"))
    sampler_seed = int(np.random.SeedSequence(entropy).generate_state(1)[0])
    sampler = optuna.samplers.TPESampler(n_startup_trials=STARTUP_TRIALS, multivariate=True, seed=sampler_seed)
    if pruner is None:
        pruner = optuna.pruners.MedianPruner(n_startup_trials=STARTUP_TRIALS, n_warmup_steps=cfg.evaluations // 3)
    study = _load_study(cfg, sampler=sampler, pruner=pruner)
    tag = f"[worker {worker}] " if worker else ""
    ran = 0
    lock = _study_lock(cfg)
    objective = _objective(cfg, lock, worker)
    waiting_said = False
    try:
        while True:
            lock.acquire()
            try:
                _fail_dead_trials(study, lock)
                states = [t.state for t in study.get_trials(deepcopy=False)]
                finished = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
                running = states.count(TrialState.RUNNING)
                if finished >= cfg.trials:
                    return ran
                if finished + running >= cfg.trials:
                    lock.release()
                    if not waiting_said:
                        log(f"{tag}{finished} of {cfg.trials} trials finished; waiting for the {running} running")
                        waiting_said = True
                    time.sleep(min(cfg.heartbeat, 10))
                    continue
                waiting_said = False
                study.optimize(
                    objective,
                    n_trials=1,
                    callbacks=[lambda _study, frozen: log(tag + _trial_line(frozen))],
                    gc_after_trial=True,
                )
                ran += 1
            finally:
                lock.release()
    finally:
        lock.close()


def _worker_main(cfg: TuneConfig, worker: int) -> None:  # pragma: no cover - runs in a child process
    try:
        work(cfg, worker, log=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        sys.exit(130)


def tune(cfg: TuneConfig, workers: int = 1, pruner: Any = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or continue) the study with ``workers`` processes, then :func:`summarize` it.

    Parameters
    ----------
    cfg : TuneConfig
    workers : int
        1 runs the trials in this process; more start that many processes (``spawn``).
    pruner : optuna.pruners.BasePruner, optional
        Only with ``workers=1`` (see :func:`work`).

    Returns
    -------
    dict
        :func:`summarize`'s result.
    """
    check_study_dir(cfg)
    create_study(cfg)
    try:
        if workers <= 1:
            work(cfg, 0, pruner=pruner, log=log)
        else:
            _run_workers(cfg, workers)
    except KeyboardInterrupt:
        log("interrupted: the running trials are marked failed; the same command continues the study")
        summarize(cfg, log=log)
        raise
    return summarize(cfg, log=log)


def _run_workers(cfg: TuneConfig, workers: int) -> None:
    import multiprocessing
    import os
    import signal

    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_main, args=(cfg, w + 1), name=f"tune-worker-{w + 1}") for w in range(workers)]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join()
    except KeyboardInterrupt:
        for p in procs:  # a Ctrl-C in the terminal reaches them too; a SIGINT to this process only is passed on
            p.join(timeout=5)
            if p.is_alive():
                os.kill(p.pid, signal.SIGINT)
            p.join()
        raise
    bad = [(p.name, p.exitcode) for p in procs if p.exitcode != 0]
    if bad:
        raise RuntimeError(f"tuning workers failed: {bad}")


# -- results -------------------------------------------------------------------------------------------
_ATTR_COLUMNS = (
    "seed",
    "seeds",
    "success_rate",
    "rms_error",
    "paper_success",
    "paper_rms_error",
    "evaluations",
    "timesteps_done",
    "wall_time_s",
    "trial_time_s",
    "time_to_success_steps",
    "time_to_success_s",
    "error",
)


def summarize(cfg: TuneConfig, top: int = 5, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Print the study's counts and best trials; write ``trials.csv`` and (with a complete trial) ``best.yml``.

    Returns
    -------
    dict
        ``counts`` (trials per state), ``best`` (the best trial's number, value and params, or None) and
        ``best_file`` (the path of ``best.yml``, or None).
    """
    from optuna.trial import TrialState

    from runner.files import atomic_write

    _quiet_optuna()
    study = _load_study(cfg)
    trials = study.get_trials(deepcopy=False)
    counts = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    db = Path(cfg.study_dir) / STUDY_FILE if not _shared(cfg) else redact(storage_url(cfg))
    log(
        f"study {study.study_name} in {db}: {counts['complete']} complete, {counts['pruned']} pruned, "
        f"{counts['fail']} failed, {counts['running']} running, {counts['waiting']} waiting"
    )
    _write_trials_csv(Path(cfg.study_dir) / TRIALS_FILE, trials)
    complete = sorted((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: -t.value)
    if not complete:
        log("no complete trial yet: best.yml not written")
        return {"counts": counts, "best": None, "best_file": None}
    log(f"best trials (J = held-out success rate - RMS error, {cfg.eval_episodes} seeds of {cfg.scenario}):")
    for t in complete[:top]:
        log("  " + _trial_line(t))
        log("    " + ", ".join(f"{k}={_fmt(v)}" for k, v in sorted(t.params.items())))
    best = study.best_trial
    path = Path(cfg.study_dir) / BEST_FILE
    text = _best_yaml(cfg, best, counts, study.user_attrs.get("command"))
    atomic_write(path, lambda p: p.write_text(text))
    train = f"funnel-arm train {option('algo')} {cfg.algo} {option('hyperparams')} {path}"
    log(f"wrote {path} (trial {best.number}); train with: {train} ...")
    return {
        "counts": counts,
        "best": {"number": best.number, "value": best.value, "params": dict(best.params)},
        "best_file": path,
    }


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _best_yaml(cfg: TuneConfig, best: Any, counts: dict[str, int], first: str | None = None) -> str:
    import optuna
    import yaml

    entry = best.user_attrs.get("hyperparams") or sample_hyperparams(
        cfg.algo, optuna.trial.FixedTrial(best.params), cfg.timesteps
    )
    a = best.user_attrs
    db = Path(cfg.study_dir) / STUDY_FILE if not _shared(cfg) else redact(storage_url(cfg))
    lines = [
        f"# The best trial of the Optuna study {cfg.name()} ({db}): trial {best.number}, "
        f"of {counts['complete']} complete and {counts['pruned']} pruned trials.",
        f"# Objective {best.value:.4f} = held-out success rate {a.get('success_rate')} - RMS error "
        f"{a.get('rms_error')} rad",
        f"#   ({cfg.eval_episodes} held-out seeds of {cfg.scenario} after {a.get('timesteps_done')} steps; "
        + (
            f"trained on seed {a.get('seed')} in {a.get('wall_time_s')} s)."
            if len(a.get("seeds") or []) <= 1
            else f"trained on seeds {' '.join(map(str, a['seeds']))}, {a.get('wall_time_s')} s in all; "
            "the worst seed's values)."
        ),
        f"# Study: {first or 'funnel-arm tune ' + option('algo') + ' ' + cfg.algo}",
        *([f"# Summarised by: {cfg.command}"] if cfg.command and cfg.command != first else []),
        f"# Train with it: funnel-arm train {option('algo')} {cfg.algo} {option('hyperparams')} "
        f"{cfg.study_dir / BEST_FILE} {option('out')} RUN",
    ]
    return "\n".join(lines) + "\n" + yaml.safe_dump({ENV_ID: entry}, sort_keys=False)


def _write_trials_csv(path: Path, trials: list[Any]) -> None:
    from runner.files import write_csv

    params = sorted({k for t in trials for k in t.params})
    cols = ["number", "state", "value", *_ATTR_COLUMNS, "seed_values", *(f"param_{k}" for k in params)]
    rows = []
    for t in trials:
        r = {"number": t.number, "state": t.state.name, "value": t.value}
        r.update({k: t.user_attrs.get(k) for k in _ATTR_COLUMNS})
        r["seeds"] = " ".join(map(str, t.user_attrs.get("seeds") or [])) or None
        runs = t.user_attrs.get("runs") or []  # the per-seed values of a trial of several seeds
        r["seed_values"] = " ".join(f"{run['value']:.4f}" for run in runs) or None
        tts = t.user_attrs.get("time_to_success") or {}  # the first evaluation at 95 % held-out success
        r.update({"time_to_success_steps": tts.get("timesteps"), "time_to_success_s": tts.get("wall_time_s")})
        r.update({f"param_{k}": v for k, v in t.params.items()})
        rows.append(r)

    write_csv(path, rows, cols)
