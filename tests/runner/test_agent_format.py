"""Agent files that cannot run code: weights as data, the pickled format refused, conversion and import once.

A crafted pickle, ``.zip`` entry or checkpoint would create a file when unpickled; it is refused and the file is
not created. The shipped agents converted from pickled files give the actions of their originals
(``tests/data/agent_actions.npz``, written by ``tests/data/make_agent_actions.py`` from the pickled files), and a
freshly trained SB3 agent, a plain SB3 ``.zip`` and an rl-baselines3-zoo run folder convert with the same actions.
"""

from __future__ import annotations

import base64
import collections
import importlib.util
import json
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import require

require("rl")

from runner.agents import AGENTS_DIR, LEARNED_ATTACKER, load_agent, save_agent, shipped_agents  # noqa: E402
from runner.errors import CheckpointError, LegacyFormatError  # noqa: E402
from runner.inference import in_blocks  # noqa: E402
from runner.weights import is_legacy_sb3_zip  # noqa: E402
from train.convert import convert_agent  # noqa: E402
from train.runs import load_checkpoint  # noqa: E402

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "agent_actions.npz"
ALL_SHIPPED = [*shipped_agents(), LEARNED_ATTACKER]


class Payload:
    """Unpickling it creates the file ``marker`` (what a malicious agent file would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _tiny_sb3(algo: str = "sac", steps: int = 64, normalize: bool = True):
    """A tiny SB3 model trained a few steps on FunnelArm-v0 (with VecNormalize), and its VecNormalize."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import funnel_env  # noqa: F401

    venv = make_vec_env("FunnelArm-v0", n_envs=1, seed=0, env_kwargs={"normalize_action": True})
    if normalize:
        venv = VecNormalize(venv, norm_reward=False)
    kw = {"policy_kwargs": {"net_arch": [16, 16]}, "seed": 0, "device": "cpu"}
    if algo == "ppo":
        kw.update(n_steps=32, batch_size=32, n_epochs=1)
    else:
        kw.update(buffer_size=200, learning_starts=16, batch_size=16)
    model = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]("MlpPolicy", venv, **kw)
    model.learn(steps)
    return model, (venv if normalize else None)


def _legacy_agent(tmp_path: Path, name: str = "old") -> Path:
    """An agent in the pickled format of earlier versions: SB3's own NAME.zip + NAME.pkl + NAME.json."""
    model, vn = _tiny_sb3()
    model.save(tmp_path / f"{name}.zip")
    vn.save(str(tmp_path / f"{name}.pkl"))
    (tmp_path / f"{name}.json").write_text(
        json.dumps({"algo": "sac", "normalize": {"norm_obs": True}, "env_kwargs": {"normalize_action": True}})
    )
    return tmp_path / f"{name}.zip"


def _with_crafted_data(zpath: Path, marker: Path) -> None:
    """Replace one cloudpickled entry of SB3's ``data`` by a payload that creates ``marker``."""
    with zipfile.ZipFile(zpath) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    data = json.loads(entries["data"])
    data["policy_class"][":serialized:"] = base64.b64encode(pickle.dumps(Payload(marker))).decode()
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(zpath, "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)


def _rewrite(zpath: Path, change) -> None:
    """Rewrite a weights-only zip's entries with ``change(entries)``."""
    with zipfile.ZipFile(zpath) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    change(entries)
    with zipfile.ZipFile(zpath, "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)


# -- the shipped agents ----------------------------------------------------------------------------------------
def _converted(path: Path) -> bool:
    """Whether the shipped agent was converted from a pickled original (its JSON records the source files)."""
    return "converted" in json.loads(path.with_suffix(".json").read_text())


CONVERTED = [p for p in ALL_SHIPPED if _converted(p)]


@pytest.mark.parametrize("path", ALL_SHIPPED, ids=[p.stem for p in ALL_SHIPPED])
def test_every_shipped_agent_is_data_only(path):
    assert not is_legacy_sb3_zip(path) and not path.with_suffix(".pkl").exists()
    with zipfile.ZipFile(path) as zf:  # data only: JSON and .npy arrays
        assert all(n == "model.json" or (n.startswith("arrays/") and n.endswith(".npy")) for n in zf.namelist())


@pytest.mark.parametrize("path", CONVERTED, ids=[p.stem for p in CONVERTED])
def test_every_converted_agent_acts_as_its_pickled_original(path):
    with np.load(FIXTURE) as f:
        obs, want = f["observations"], f[path.stem]
    agent = load_agent(path)
    x = obs.astype(np.float32) if path == LEARNED_ATTACKER else agent.normalize_obs(obs)
    got = agent.model.predict(x, deterministic=True)[0]  # as the fixture was computed from the pickled files
    assert got.dtype == want.dtype and np.array_equal(got, want)


def test_the_fixture_holds_exactly_the_converted_agents():
    """An agent trained in the data format has no pickled original: no stale entry for it in the fixture."""
    with np.load(FIXTURE) as f:
        assert set(f.files) - {"observations"} == {p.stem for p in CONVERTED}
    assert len(CONVERTED) >= 6


def test_no_pickle_is_shipped():
    import tomllib

    assert not list(AGENTS_DIR.glob("*.pkl"))
    data = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert not [g for g in data["package-data"]["train"] if g.endswith(".pkl")]


# -- crafted files ---------------------------------------------------------------------------------------------
def test_a_crafted_pkl_beside_an_agent_is_never_unpickled(tmp_path, cli):
    marker = tmp_path / "pwned"
    for ext in (".zip", ".json"):
        shutil.copy(AGENTS_DIR / f"sac{ext}", tmp_path / f"x{ext}")
    (tmp_path / "x.pkl").write_bytes(pickle.dumps(Payload(marker)))
    agent = load_agent(tmp_path / "x.zip")
    assert agent.normalizer is not None and not marker.exists()
    rc, _, err = cli(["evaluate", "--policy", str(tmp_path / "x.zip"), "--horizon", "0.2", "--no-oracle"])
    assert rc == 0, err
    assert not marker.exists()


def test_an_agent_of_the_pickled_format_is_refused_unread(tmp_path, cli, user_error):
    marker = tmp_path / "pwned"
    zpath = _legacy_agent(tmp_path)
    (tmp_path / "old.pkl").write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(LegacyFormatError, match=r"old\.zip: a saved agent in the pickled format"):
        load_agent(zpath)
    rc, _, err = cli(["evaluate", "--policy", str(zpath), "--no-oracle"])
    user_error(rc, err, "old.zip", "pickled format", f"funnel-arm convert-agent {zpath} --out NEW")
    assert not marker.exists()


def test_a_crafted_zip_entry_is_refused_unread(tmp_path, cli, user_error):
    from stable_baselines3 import SAC

    marker = tmp_path / "pwned"
    zpath = _legacy_agent(tmp_path)
    _with_crafted_data(zpath, marker)
    with pytest.raises(Exception):  # noqa: B017 - whatever SB3 makes of it: the payload has run
        SAC.load(zpath)
    assert marker.exists()  # the crafted file is what it claims to be: SB3's own load runs it
    marker.unlink()
    with pytest.raises(LegacyFormatError):
        load_agent(zpath)
    compare = ["compare", "--agents", str(zpath), "--out", str(tmp_path / "c")]
    for argv in (
        ["evaluate", "--policy", str(zpath)],
        compare,
        [
            "attack",
            "--filter",
            "robust",
            "--learned",
            str(zpath),
            "--adversaries",
            "adv-learned",
            "--out",
            str(tmp_path / "a"),
        ],
    ):
        rc, _, err = cli(argv)
        user_error(rc, err, "pickled format", "convert-agent")
    assert "--learned" in err
    assert not marker.exists()


def test_crafted_entries_of_the_new_format_are_refused(tmp_path):
    marker = tmp_path / "pwned"
    for ext in (".zip", ".json"):
        shutil.copy(AGENTS_DIR / f"td3{ext}", tmp_path / f"x{ext}")
    zpath = tmp_path / "x.zip"
    key = "arrays/params/policy/actor.mu.0.weight.npy"

    def object_array(entries):  # an .npy of Python objects holds a pickle
        import io

        assert key in entries
        buf = io.BytesIO()
        np.save(buf, np.array([Payload(marker)], dtype=object), allow_pickle=True)
        entries[key] = buf.getvalue()

    _rewrite(zpath, object_array)
    with pytest.raises(CheckpointError, match="x.zip: cannot rebuild"):
        load_agent(zpath)
    shutil.copy(AGENTS_DIR / "td3.zip", zpath)

    def named_class(entries):  # a class outside the allowed ones
        doc = json.loads(entries["model.json"])
        doc["attributes"]["replay_buffer_class"] = {"__class__": "os.system"}
        entries["model.json"] = json.dumps(doc).encode()

    _rewrite(zpath, named_class)
    with pytest.raises(CheckpointError, match="'os.system', which a model file may not name"):
        load_agent(zpath)
    assert not marker.exists()


def test_a_crafted_checkpoint_is_refused_unread(tmp_path):
    marker = tmp_path / "pwned"
    ckpt = tmp_path / "run" / "checkpoint"
    ckpt.mkdir(parents=True)
    _legacy_agent(ckpt, "model")
    _with_crafted_data(ckpt / "model.zip", marker)
    for name in ("replay_buffer.pkl", "vecnormalize.pkl"):
        (ckpt / name).write_bytes(pickle.dumps(Payload(marker)))
    (ckpt / "state.json").write_text(json.dumps({"algo": "sac", "normalize": {"norm_obs": True}}))
    with pytest.raises(LegacyFormatError, match=r"cannot resume: .*model\.zip is a checkpoint in the pickled format"):
        load_checkpoint(ckpt, None, None)
    assert not marker.exists()


# -- saving and converting -------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_a_fresh_sb3_agent_converts_with_the_same_actions(tmp_path, algo):
    from stable_baselines3.common.vec_env import VecNormalize

    model, vn = _tiny_sb3(algo)
    model.save(tmp_path / "sb3.zip")
    vn.save(str(tmp_path / "stats.pkl"))
    with pytest.raises(ValueError, match="algo: give the algorithm"):
        convert_agent(tmp_path / "sb3.zip", tmp_path / "new")
    out = convert_agent(
        tmp_path / "sb3.zip",
        tmp_path / "new",
        algo=algo,
        normalizer=tmp_path / "stats.pkl",
        env_kwargs={"normalize_action": True},
    )
    obs = np.random.default_rng(3).normal(scale=3.0, size=(300, 17))
    old = type(model).load(tmp_path / "sb3.zip", device="cpu")
    stats = VecNormalize.load(str(tmp_path / "stats.pkl"), vn.venv)
    want = in_blocks(lambda x: old.predict(x, deterministic=True)[0], stats.normalize_obs(obs))
    agent = load_agent(out)
    assert np.array_equal(agent.predict(obs)[0], want)
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["algo"] == algo and meta["env_kwargs"] == {"normalize_action": True}
    assert meta["converted"]["sha256"].keys() == {"sb3.zip", "stats.pkl"}
    with pytest.raises(ValueError, match="exists"):  # never overwritten
        convert_agent(tmp_path / "sb3.zip", out, algo=algo)


def test_our_agent_saved_and_loaded_keeps_everything(tmp_path):
    """save_agent -> load_agent: weights, optimizer state, counters and statistics survive exactly."""
    model, vn = _tiny_sb3("sac")
    save_agent(model, vn, tmp_path / "a", {"algo": "sac", "normalize": {"norm_obs": True}})
    agent = load_agent(tmp_path / "a")
    new = agent.model
    assert new.num_timesteps == model.num_timesteps and new._n_updates == model._n_updates
    for k, v in model.policy.state_dict().items():
        assert np.array_equal(v.numpy(), new.policy.state_dict()[k].numpy()), k
    a, b = model.actor.optimizer.state_dict(), new.actor.optimizer.state_dict()
    assert a["param_groups"] == b["param_groups"]
    assert all(np.array_equal(a["state"][i]["exp_avg"], b["state"][i]["exp_avg"]) for i in a["state"])
    assert np.array_equal(new.log_ent_coef.detach().numpy(), model.log_ent_coef.detach().numpy())
    assert np.array_equal(agent.obs_rms.mean, vn.obs_rms.mean) and agent.obs_rms.count == vn.obs_rms.count


def _fake_zoo_run(root: Path) -> Path:
    """The layout rl-baselines3-zoo writes (``logs/sac/FunnelArm-v0_1``), from a tiny SB3 run."""
    import yaml

    run = root / "logs" / "sac" / "FunnelArm-v0_1"
    (run / "FunnelArm-v0").mkdir(parents=True)
    model, vn = _tiny_sb3("sac")
    model.save(run / "FunnelArm-v0.zip")
    vn.save(str(run / "FunnelArm-v0" / "vecnormalize.pkl"))
    config = collections.OrderedDict(
        [
            ("env_wrapper", [{"train.wrappers.FunnelArmTraining": {"terminate_on_violation": True}}]),
            ("n_timesteps", 64),
            ("normalize", "{'norm_obs': True, 'norm_reward': False}"),
            ("policy", "MlpPolicy"),
            ("policy_kwargs", "dict(net_arch=[16, 16])"),
        ]
    )
    (run / "FunnelArm-v0" / "config.yml").write_text(yaml.dump(config))  # the zoo dumps an OrderedDict
    args = collections.OrderedDict([("algo", "sac"), ("env", "FunnelArm-v0"), ("env_kwargs", None)])
    (run / "FunnelArm-v0" / "args.yml").write_text(yaml.dump(args))
    return run


def test_a_zoo_run_folder_converts_and_evaluates(tmp_path, cli):
    run = _fake_zoo_run(tmp_path)
    rc, out, err = cli(["evaluate", "--policy", str(run / "FunnelArm-v0.zip"), "--no-oracle"])
    assert rc == 2 and "pickled format" in err and "convert-agent" in err
    rc, out, err = cli(["convert-agent", str(run), "--out", str(tmp_path / "zoo-sac")])
    assert rc == 0, err
    meta = json.loads((tmp_path / "zoo-sac.json").read_text())
    assert meta["algo"] == "sac" and meta["trained_by"] == "rl-baselines3-zoo"
    assert meta["env_kwargs"] == {"normalize_action": True, "terminate_on_violation": True}
    assert meta["normalize"] == {"norm_obs": True, "norm_reward": False}
    rc, out, err = cli(["evaluate", "--policy", str(tmp_path / "zoo-sac.zip"), "--horizon", "0.5", "--no-oracle"])
    assert rc == 0 and "zoo-sac" in out, err
    rc, _, err = cli(["convert-agent", str(run), "--out", str(tmp_path / "zoo-sac")])
    assert rc == 2 and "--out:" in err and "exists" in err


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("rl_zoo3") is None,
    reason="rl_zoo3 is not installed (it would downgrade pillow and python-dateutil here)",
)
def test_a_real_zoo_run_with_our_yaml_converts_and_evaluates(tmp_path, cli, make_tiny_hyperparams):
    hp = make_tiny_hyperparams(tmp_path, "ppo")
    cmd = [
        sys.executable,
        "-m",
        "rl_zoo3.train",
        "--algo",
        "ppo",
        "--env",
        "FunnelArm-v0",
        "--gym-packages",
        "funnel_env",
        "--conf-file",
        str(hp),
        "-n",
        "256",
        "-f",
        str(tmp_path / "logs"),
        "--eval-freq",
        "-1",
        "--seed",
        "0",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 0, done.stderr[-2000:]
    (run,) = (tmp_path / "logs" / "ppo").iterdir()
    rc, _, err = cli(["convert-agent", str(run), "--out", str(tmp_path / "zoo-ppo")])
    assert rc == 0, err
    meta = json.loads((tmp_path / "zoo-ppo.json").read_text())
    assert meta["algo"] == "ppo" and meta["env_kwargs"]["terminate_on_violation"] is True
    rc, out, err = cli(["evaluate", "--policy", str(tmp_path / "zoo-ppo.zip"), "--horizon", "0.5", "--no-oracle"])
    assert rc == 0 and "zoo-ppo" in out, err


# -- names and messages ---------------------------------------------------------------------------------------
def test_evaluate_takes_a_shipped_agent_by_name(cli):
    rc, out, err = cli(["evaluate", "--policy", "sac", "--horizon", "0.3", "--no-oracle"])
    assert rc == 0, err
    assert out.splitlines()[1].split()[0] == "sac"


def test_attack_names_learned_for_a_bad_file(tmp_path, cli, user_error):
    bad = tmp_path / "garbage.zip"
    bad.write_bytes(b"not a zip")
    (tmp_path / "garbage.json").write_text(json.dumps({"algo": "ppo"}))
    argv = [
        "attack",
        "--filter",
        "robust",
        "--adversaries",
        "adv-learned",
        "--learned",
        str(bad),
        "--out",
        str(tmp_path / "a"),
    ]
    rc, out, err = cli(argv)
    user_error(rc, err, "--learned", "garbage.zip", "not a zip archive")
    assert not (tmp_path / "a").exists()
