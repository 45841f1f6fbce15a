"""Training: tiny end-to-end runs of PPO, SAC and TD3, resume after an interruption, bad checkpoints."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest

for _mod in ("stable_baselines3", "torch", "yaml"):
    pytest.importorskip(_mod, reason=f"needs the rl extra ({_mod}): pip install 'funnel-arm[rl]'")

import funnel_env  # noqa: E402, F401
from runner.agents import load_agent, save_agent  # noqa: E402
from runner.errors import CheckpointError  # noqa: E402
from runner.seeds import ALGOS  # noqa: E402
from train import callbacks as train_callbacks  # noqa: E402
from train.config import HYPERPARAMS_DIR, load_hyperparams, parse_kwargs_string, split_hyperparams  # noqa: E402
from train.run_config import TrainConfig  # noqa: E402
from train.runs import EVAL_COLUMNS  # noqa: E402
from train.trainer import train  # noqa: E402
from train.wrappers import FunnelArmTraining  # noqa: E402


@pytest.mark.parametrize("algo", ALGOS)
def test_shipped_hyperparams_are_zoo_format(algo):
    hp = load_hyperparams(algo)
    assert {"n_timesteps", "policy", "n_envs", "normalize", "policy_kwargs", "env_wrapper"} <= set(hp)
    assert isinstance(hp["policy_kwargs"], str)  # zoo keeps it as a Python string
    parts = split_hyperparams(hp)
    assert parts["env_kwargs"]["terminate_on_violation"] is True
    assert "net_arch" in parts["algo_kwargs"]["policy_kwargs"]
    assert parts["normalize"]["norm_obs"] is True
    assert not ({"n_timesteps", "n_envs", "normalize", "env_wrapper"} & set(parts["algo_kwargs"]))


def test_kwargs_strings_parse_safely():
    assert parse_kwargs_string("dict(net_arch=dict(pi=[64, 64], vf=[32]), log_std_init=-1)") == {
        "net_arch": {"pi": [64, 64], "vf": [32]},
        "log_std_init": -1,
    }
    with pytest.raises(ValueError, match="policy_kwargs"):
        parse_kwargs_string("__import__('os').system('true')")


def test_training_wrapper_recreates_env_with_kwargs():
    env = FunnelArmTraining(gym.make("FunnelArm-v0", scenario="random"), terminate_on_violation=True)
    assert env.unwrapped.scenario.name == "random"
    assert env.unwrapped.terminate_on_violation
    assert np.allclose(env.action_space.high, 1.0)  # normalize_action by default
    env.reset(seed=0)
    terminated = False
    for _ in range(300):  # full torque drives y out of the funnel: the episode must end early
        _, _, terminated, truncated, info = env.step(np.array([1.0]))
        if terminated or truncated:
            break
    assert terminated and (info["violation"] or info["beta_margin"] <= 0)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_tiny_training_run_end_to_end(tmp_path, algo, make_tiny_hyperparams):
    stem = train(
        TrainConfig(
            algo=algo,
            scenario="random",
            timesteps=320,
            seed=3,
            hyperparams=make_tiny_hyperparams(tmp_path, algo),
            eval_freq=160,
            eval_episodes=2,
            checkpoint_freq=0,
        ),
        tmp_path / "run",
        progress_bar=False,
    )
    for suffix in (".zip", ".json"):
        assert stem.with_suffix(suffix).is_file()
    assert not stem.with_suffix(".pkl").exists()  # the statistics are in the .zip, as data
    meta = json.loads(stem.with_suffix(".json").read_text())
    assert meta["algo"] == algo and meta["seed"] == 3 and meta["timesteps_done"] >= 320
    assert meta["env_kwargs"]["scenario"] == "random" and meta["env_kwargs"]["normalize_action"] is True
    assert meta["versions"]["stable-baselines3"] and meta["versions"]["torch"]
    assert meta["hyperparams"]["policy_kwargs"] == "dict(net_arch=[16, 16])"
    with open(tmp_path / "run" / "eval.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) >= 2 and tuple(rows[0].keys()) == EVAL_COLUMNS
    assert all(0.0 <= float(r["violation_fraction"]) <= 1.0 and float(r["rms_error"]) > 0 for r in rows)
    assert any(p.name.startswith("events") for p in (tmp_path / "run" / "tb").rglob("*"))  # TensorBoard
    agent = load_agent(stem.with_suffix(".zip"))
    env = gym.make("FunnelArm-v0", normalize_action=True)
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs[None])
    assert action.shape == (1, 1) and np.all(np.abs(action) <= 1.0)


@pytest.mark.slow
def test_interrupted_run_resumes_to_a_loadable_model(tmp_path, monkeypatch, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "sac")
    out = tmp_path / "run"
    real = train_callbacks.evaluate_now

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_callbacks, "evaluate_now", interrupt)
    with pytest.raises(KeyboardInterrupt):
        train(
            TrainConfig(
                algo="sac",
                scenario="random",
                timesteps=400,
                seed=5,
                hyperparams=hp,
                eval_freq=150,
                eval_episodes=2,
                checkpoint_freq=0,
            ),
            out,
            progress_bar=False,
        )
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    assert 150 <= state["timesteps_done"] < 400
    assert (out / "checkpoint" / "model.zip").is_file() and not (out / "model.zip").exists()
    assert sorted(p.name for p in (out / "checkpoint").iterdir()) == ["model.zip", "state.json"]  # no pickle
    monkeypatch.setattr(train_callbacks, "evaluate_now", real)
    stem = train(
        TrainConfig(
            algo="sac",
            scenario="random",
            timesteps=400,
            seed=5,
            hyperparams=hp,
            eval_freq=0,
            eval_episodes=2,
            checkpoint_freq=0,
        ),
        out,
        resume=True,
        progress_bar=False,
    )
    meta = json.loads(stem.with_suffix(".json").read_text())
    assert meta["timesteps_done"] == 400
    agent = load_agent(stem)
    assert agent.model.num_timesteps == 400
    assert agent.obs_rms is not None and agent.obs_rms.count > 400  # statistics continued, not restarted


@pytest.mark.slow
def test_resume_rejects_missing_corrupt_or_mismatched_checkpoints(tmp_path, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "sac")
    out = tmp_path / "run"
    kw = dict(hyperparams=hp, eval_freq=0, eval_episodes=2, checkpoint_freq=0)
    with pytest.raises(CheckpointError, match="state.json"):
        train(
            TrainConfig(algo="sac", scenario="random", timesteps=200, seed=0, **kw),
            out,
            resume=True,
            progress_bar=False,
        )
    train(TrainConfig(algo="sac", scenario="random", timesteps=150, seed=0, **kw), out, progress_bar=False)
    with pytest.raises(ValueError, match="already holds a training run"):  # never overwritten by a fresh run
        train(TrainConfig(algo="sac", scenario="random", timesteps=150, seed=0, **kw), out, progress_bar=False)
    with pytest.raises(CheckpointError, match="scenario"):
        train(
            TrainConfig(algo="sac", scenario="paper", timesteps=300, seed=0, **kw), out, resume=True, progress_bar=False
        )
    _drop_replay_buffer(out / "checkpoint" / "model.zip")
    with pytest.raises(CheckpointError, match=r"model\.zip: no replay buffer"):
        train(
            TrainConfig(algo="sac", scenario="random", timesteps=300, seed=0, **kw),
            out,
            resume=True,
            progress_bar=False,
        )
    (out / "checkpoint" / "model.zip").write_bytes(b"not a zip at all")
    with pytest.raises(CheckpointError, match=r"checkpoint/model\.zip"):
        train(
            TrainConfig(algo="sac", scenario="random", timesteps=300, seed=0, **kw),
            out,
            resume=True,
            progress_bar=False,
        )


def _drop_replay_buffer(path):
    """Rewrite a checkpoint's model.zip without its replay buffer."""
    import zipfile

    with zipfile.ZipFile(path) as zf:
        entries = {n: zf.read(n) for n in zf.namelist() if not n.startswith("arrays/replay_buffer/")}
    doc = json.loads(entries["model.json"])
    assert doc["replay_buffer"] is not None
    doc["replay_buffer"] = None
    entries["model.json"] = json.dumps(doc).encode()
    with zipfile.ZipFile(path, "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)


def test_load_agent_names_the_bad_file(tmp_path):
    from stable_baselines3 import SAC

    bad = tmp_path / "garbage.zip"
    bad.write_bytes(b"PK\x03\x04 truncated")
    (tmp_path / "garbage.json").write_text(json.dumps({"algo": "sac"}))
    with pytest.raises(CheckpointError, match="garbage.zip"):
        load_agent(bad)
    with pytest.raises(CheckpointError, match=r"missing\.zip not found"):
        load_agent(tmp_path / "missing.zip")
    # a model for another environment (3 observations instead of 17)
    pend = SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [8]}, buffer_size=10)
    save_agent(pend, None, tmp_path / "pend", {"algo": "sac"})
    with pytest.raises(CheckpointError, match=r"pend\.zip: observation space"):
        load_agent(tmp_path / "pend.zip")


def test_bad_arguments_raise_value_errors(tmp_path):
    with pytest.raises(ValueError, match="seed"):
        TrainConfig(algo="sac", scenario="random", timesteps=10, seed=10**7)
    with pytest.raises(ValueError, match="scenario"):
        TrainConfig(algo="sac", scenario="nowhere", timesteps=10, seed=0)
    with pytest.raises(ValueError, match="algo"):
        load_hyperparams("dqn")
    assert (HYPERPARAMS_DIR / "sac.yml").is_file()


def test_lin_schedules_parse_as_in_zoo_and_bad_ones_name_the_key():
    hp = load_hyperparams("ppo")
    hp.update(learning_rate="lin_7.3e-4", clip_range="lin_0.2")
    kw = split_hyperparams(hp)["algo_kwargs"]
    assert kw["learning_rate"](1.0) == pytest.approx(7.3e-4) and kw["learning_rate"](0.25) == pytest.approx(7.3e-4 / 4)
    assert kw["clip_range"](0.5) == pytest.approx(0.1) and kw["clip_range"](0.0) == 0.0
    for bad in ("lin_0", "lin_-1e-3", "lin_abc", "lin_nan", "lin_inf", "7e-4", "cos_1e-3"):
        hp["learning_rate"] = bad
        with pytest.raises(ValueError, match=rf"learning_rate must be a number > 0 or 'lin_X'.*{bad!r}"):
            split_hyperparams(hp)


@pytest.mark.slow
def test_a_linear_learning_rate_falls_to_zero_over_the_run(tmp_path, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "sac", learning_rate="lin_1e-3")
    out = tmp_path / "run"
    stem = train(
        TrainConfig(
            algo="sac", scenario="random", timesteps=300, seed=2, hyperparams=hp, eval_freq=0, checkpoint_freq=0
        ),
        out,
        progress_bar=False,
    )
    meta = json.loads(stem.with_suffix(".json").read_text())
    assert meta["hyperparams"]["learning_rate"] == "lin_1e-3"  # the file's value is what the record keeps
    model = load_agent(stem.with_suffix(".zip")).model
    lrs = [g["lr"] for g in model.actor.optimizer.param_groups]
    assert all(0.0 <= lr < 1e-3 / 50 for lr in lrs), lrs  # the last update's rate: 1e-3 * (1 / 300) at most
    assert model.lr_schedule(1.0) == pytest.approx(1e-3)
