"""``funnel-arm animate``: the side-by-side animation of one episode (env frames, GIF/WebP)."""

from __future__ import annotations

import numpy as np
import pytest

from funnel_arm.cli import main

pytest.importorskip("pygame")
PIL = pytest.importorskip("PIL")
from PIL import Image  # noqa: E402


def test_gif_has_one_panel_per_policy_and_the_episode_frames(tmp_path, capsys):
    out = tmp_path / "ep.gif"
    assert main(["animate", "--out", str(out), "--policies", "funnel-lin,lqr", "--every", "50", "--scale", "0.25"]) == 0
    im = Image.open(out)
    # paper: 300 control steps, every 50th frame plus the first: 7 frames; two 160-px panels side by side
    assert im.n_frames == 7
    assert im.size[0] == 2 * 160
    frames = []
    for k in range(im.n_frames):
        im.seek(k)
        frames.append(np.asarray(im.convert("RGB"), dtype=int))
    assert np.abs(frames[0] - frames[-1]).sum() > 0  # the arm moved
    text = capsys.readouterr().out
    assert "funnel-lin" in text and "lqr" in text and "success True" in text


def test_webp_is_written(tmp_path):
    out = tmp_path / "ep.webp"
    assert main(["animate", "--out", str(out), "--policies", "lqr", "--every", "100", "--scale", "0.2"]) == 0
    assert Image.open(out).n_frames == 4


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--out", "{d}/x.png"], "--out must end in .gif or .webp"),
        (["--out", "{d}/missing/x.gif"], "does not exist"),
        (["--out", "{d}/x.gif", "--policies", "nope"], "--policies: unknown policy 'nope'"),
        (["--out", "{d}/x.gif", "--policies", " , "], "--policies must name at least one policy"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, words):
    argv = ["animate"] + [a.format(d=tmp_path) for a in args]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
