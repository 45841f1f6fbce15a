"""One error type for a bad parameter: the library names the parameter, the command line the flag."""

from __future__ import annotations

import argparse
import pickle

import pytest

from funnel_arm import cli
from funnel_env.errors import ParamError
from runner.seeds import MAX_EPISODES, check_episodes


def test_the_message_names_the_parameter_and_the_flag_in_its_place():
    err = ParamError("episodes_random", "{param} must be an integer in [1, 5], got 0")
    assert str(err) == "episodes_random must be an integer in [1, 5], got 0"
    assert err.naming("--episodes-random") == "--episodes-random must be an integer in [1, 5], got 0"
    assert isinstance(err, ValueError)
    plain = ParamError("out", "holds files of another command")  # no placeholder: the name goes in front
    assert str(plain) == "out: holds files of another command"
    braces = ParamError("env_kwargs", "{param} got {'a': 1}")  # values with braces are not a format string
    assert braces.naming("--env-kwarg") == "--env-kwarg got {'a': 1}"


def test_it_survives_a_process_boundary():
    err = pickle.loads(pickle.dumps(ParamError("seeds", "{param} is empty")))
    assert (type(err), err.param, str(err)) == (ParamError, "seeds", "seeds is empty")


def test_the_library_check_raises_it_with_its_parameter():
    with pytest.raises(ParamError) as info:
        check_episodes("episodes_mismatch", 0)
    assert info.value.param == "episodes_mismatch" and f"[1, {MAX_EPISODES}]" in str(info.value)
    assert "--" not in str(info.value)


def test_the_command_line_translates_with_the_parsers_own_flags():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes-random", "-r", type=int)
    p.add_argument("--seed-base", dest="base")
    flags = cli.flag_map(p, {"episodes_mismatch": "--episodes-mismatch"})
    assert flags == {
        "episodes_random": "--episodes-random",
        "base": "--seed-base",
        "episodes_mismatch": "--episodes-mismatch",
    }
    line = cli.error_line(ParamError("episodes_random", "{param} must be >= 1, got 0"), flags)
    assert line == "--episodes-random must be >= 1, got 0"
    assert cli.error_line(ParamError("other", "{param} bad"), flags) == "other bad"  # no flag: the parameter


def test_a_command_prints_the_flag_of_a_library_error(capsys, monkeypatch, tmp_path):
    """A ParamError that reaches the command line from the library is told with the command's flag."""
    import funnel_arm.commands.compare as command

    def run(args):
        check_episodes("episodes_random", 0)

    monkeypatch.setattr(command, "run", run)
    rc = cli.main(["compare", "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert (
        rc == 2
        and err.startswith("funnel-arm compare: --episodes-random must be an integer")
        and "episodes_random" not in err
    )


def test_a_message_about_a_combination_names_the_other_parameter_too():
    err = ParamError("residual_bound", "{param} needs a residual ({param:residual} NAME)")
    assert str(err) == "residual_bound needs a residual (residual NAME)" and err.others == ["residual"]
    flags = {"residual_bound": "--residual-bound", "residual": "--residual"}
    assert cli.error_line(err, flags) == "--residual-bound needs a residual (--residual NAME)"
    renamed = pickle.loads(pickle.dumps(err.renamed("bound")))  # a caller's own name for it
    assert (renamed.param, str(renamed)) == ("bound", "bound needs a residual (residual NAME)")


def test_the_library_names_parameters_where_it_named_flags(tmp_path):
    """Python callers are told about their parameters (the flags are the command line's)."""
    from runner.files import StagedDir
    from runner.rollout import resolve_policy

    (tmp_path / "f").write_text("x")
    with pytest.raises(ParamError) as info:
        StagedDir(tmp_path / "f")
    assert info.value.param == "out" and str(info.value).startswith("out: ")
    with pytest.raises(ParamError) as info:
        resolve_policy("no-such-policy")
    assert info.value.param == "policy" and "--" not in str(info.value)
    with pytest.raises(ParamError) as info:
        resolve_policy("no.such.module:make")
    assert info.value.param == "factory" and str(info.value).startswith("factory 'no.such.module:make': cannot import")
