"""The oracle's directory (``oracle.csv`` and ``torques.npz``) is shared safely: runs that write one directory
at the same time keep every row, and a row never lacks its torques.
"""

from __future__ import annotations

import pytest

import funnel_arm.experiments.oracle as orc


def _fake_solve(scenario, seed, dt, horizon):
    """What :func:`orc.solve_episode` returns, without IPOPT: a row of every column and the torques."""
    from baselines.oracle import ORACLE_KEYS

    hz = orc._horizon_of(scenario, horizon)
    row = {k: 0.0 for k in ORACLE_KEYS}
    row.update(scenario=scenario, seed=int(seed), dt=dt, horizon=hz, status="Solve_Succeeded", converged=True)
    row.update({k: 0 for k in ("iterations", "violations", "steps") if k in row})
    row.update({k: True for k in ("success", "completed") if k in row})
    row.update({k: False for k in ("left_B",) if k in row})
    return row, [float(seed)] * 3


def _check(directory, seeds):
    rows = orc.read_oracle(directory)
    torques = orc._read_torques(directory)
    assert sorted(r["seed"] for r in rows) == sorted(seeds)
    for r in rows:  # every row has its torques, and they are its own
        assert list(torques[orc.torque_key(r["scenario"], r["seed"], r["dt"], r["horizon"])]) == [r["seed"]] * 3


def test_two_runs_into_one_directory_keep_every_row(tmp_path, monkeypatch):
    out = tmp_path / "oracle"
    other = {"ran": False}

    def solve(scenario, seed, dt, horizon):
        if not other["ran"]:  # another run writes the directory while this one solves its first seed
            other["ran"] = True
            orc.solve_many(scenario, [10, 11], out, dt, 0.1, workers=0, progress=False)
        return _fake_solve(scenario, seed, dt, horizon)

    monkeypatch.setattr(orc, "solve_episode", solve)
    rows = orc.solve_many("paper", [1, 2], out, 0.01, 0.1, workers=0, progress=False)
    assert [r["seed"] for r in rows] == [1, 2]
    _check(out, [1, 2, 10, 11])


def test_a_kill_between_the_two_writes_leaves_no_row_without_its_torques(tmp_path, monkeypatch):
    out = tmp_path / "oracle"
    monkeypatch.setattr(orc, "solve_episode", _fake_solve)
    orc.solve_many("paper", [1], out, 0.01, 0.1, workers=0, progress=False)
    writes = []

    def counted(real):
        def write(*a, **k):
            writes.append(a[0])
            if len(writes) == 2:
                raise KeyboardInterrupt  # the process ends between writing one file and the other
            return real(*a, **k)

        return write

    with monkeypatch.context() as m:
        m.setattr(orc, "write_csv", counted(orc.write_csv))
        m.setattr(orc, "atomic_write", counted(orc.atomic_write))
        with pytest.raises(KeyboardInterrupt):
            orc.solve_many("paper", [2], out, 0.01, 0.1, workers=0, progress=False)
    assert len(writes) == 2
    _check(out, [1])  # whichever file was written, no row is there without its torques
    solved = []
    monkeypatch.setattr(orc, "solve_episode", lambda *a: (solved.append(a[1]), _fake_solve(*a))[1])
    orc.solve_many("paper", [1, 2], out, 0.01, 0.1, workers=0, progress=False)
    assert solved == [2]
    _check(out, [1, 2])


def test_a_row_without_its_torques_is_solved_again(tmp_path, monkeypatch):
    out = tmp_path / "oracle"
    monkeypatch.setattr(orc, "solve_episode", _fake_solve)
    orc.solve_many("paper", [1, 2], out, 0.01, 0.1, workers=0, progress=False)
    torques = orc._read_torques(out)
    del torques[orc.torque_key("paper", 2, 0.01, 0.1)]  # what a kill between the writes left before
    import numpy as np

    np.savez_compressed(out / "torques.npz", **torques)
    solved = []
    monkeypatch.setattr(orc, "solve_episode", lambda *a: (solved.append(a[1]), _fake_solve(*a))[1])
    orc.solve_many("paper", [1, 2], out, 0.01, 0.1, workers=0, progress=False)
    assert solved == [2]
    _check(out, [1, 2])
    assert not list(out.glob(".*.lock"))
