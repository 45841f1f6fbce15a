"""Pygame rendering of FunnelArm-v0: the arm from above, the target direction and the error in its funnel.

The picture has two panels.

* Top: the arm in its horizontal plane, seen from above (x to the right, y up). The actuated link
  (blue) turns about the fixed base, the passive link (orange) about the passive joint (the ring); the
  shaded wedge at the passive joint is B, the range of beta where cos(beta) > 2/3. The green ray is the
  target direction y_ref(t), the dashed grey ray the current output direction y (for s = l the
  end-effector lies exactly on it, eq. (6)). A gauge on the right shows the funnel-normalised error
  phi0 (y - y_ref) in [-1, 1]; text gives the time, y, y_ref and the margin cos(beta) - 2/3.
* Bottom: a strip plot over the whole horizon of the output funnel +-1/phi0(t) (grey band) and of the
  error y - y_ref at every frame drawn so far in this episode (red where it left the funnel).

``rgb_array`` draws offscreen and returns an ``(H, W, 3)`` ``uint8`` array; ``human`` opens a window.
pygame is imported only here, when a renderer is created (``pip install "funnel-arm[render]"``).
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from funnel_env.kernels import BETA_COS_BOUND

if TYPE_CHECKING:  # pragma: no cover
    from funnel_env.env import FunnelArmEnv

__all__ = ["ArmRenderer", "WIDTH", "HEIGHT"]

WIDTH, HEIGHT = 640, 480
"""Size of a frame in pixels."""

_ARM_H = 330  # height of the arm panel; the strip plot takes the rest
_BG = (250, 250, 247)
_LINK1 = (40, 90, 170)
_LINK2 = (230, 130, 30)
_REF = (20, 150, 60)
_OUT = (120, 120, 120)
_BAD = (210, 30, 30)
_TEXT = (30, 30, 30)
_BAND = (215, 222, 230)
_WEDGE = (238, 226, 205)


def _import_pygame() -> Any:
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError as exc:
        from gymnasium.error import DependencyNotInstalled

        raise DependencyNotInstalled(
            'rendering FunnelArm-v0 needs pygame, which is not installed: pip install "funnel-arm[render]"'
        ) from exc
    return pygame


class ArmRenderer:
    """Draws :class:`~funnel_env.env.FunnelArmEnv` with pygame.

    Parameters
    ----------
    render_mode : {"rgb_array", "human"}
        ``rgb_array``: :meth:`draw` returns the frame; ``human``: it shows the frame in a window.
    fps : int
        Frame rate of the ``human`` window (frames are paced to it), > 0.

    Raises
    ------
    ValueError
        If ``render_mode`` or ``fps`` is invalid.
    gymnasium.error.DependencyNotInstalled
        If pygame is missing.
    """

    def __init__(self, render_mode: str, fps: int = 50) -> None:
        if render_mode not in ("rgb_array", "human"):
            raise ValueError(f"render_mode must be 'rgb_array' or 'human', got {render_mode!r}")
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a number > 0, got {fps!r}")
        self.render_mode = render_mode
        self.fps = fps
        self._pg = pg = _import_pygame()
        pg.font.init()
        self._font = pg.font.Font(None, 20)
        self._small = pg.font.Font(None, 16)
        self._surface = pg.Surface((WIDTH, HEIGHT))
        self._window: Any = None
        self._clock: Any = None
        if render_mode == "human":
            pg.display.init()
            pg.display.set_caption("FunnelArm-v0")
            self._window = pg.display.set_mode((WIDTH, HEIGHT))
            self._clock = pg.time.Clock()
        self._history: list[tuple[float, float]] = []
        self._episode: Any = None

    # -- drawing -------------------------------------------------------------------------------------
    def draw(self, env: FunnelArmEnv) -> NDArray[np.uint8] | None:
        """Draw the current state of ``env``; return the frame (``rgb_array``) or show it (``human``)."""
        pg = self._pg
        t = float(env.time)
        x = env.state
        ep = env.episode
        p = ep.plant
        y = x[0] + p.sigma * x[1]
        y_ref = float(ep.reference(t))
        funnel = env.task.funnels[0]
        width = float(funnel.width(t))
        err = y - y_ref
        # a new episode (reset, or time went back) starts a new error trace
        if ep is not self._episode or (self._history and t < self._history[-1][0]):
            self._history = []
            self._episode = ep
        if not self._history or t > self._history[-1][0]:
            self._history.append((t, err))

        surf = self._surface
        surf.fill(_BG)
        self._draw_arm(surf, x, p, y, y_ref)
        self._draw_gauge(surf, err / width if math.isfinite(err) else math.nan)
        margin = math.cos(x[1]) - BETA_COS_BOUND
        lines = [
            (f"t = {t:5.2f} s   ({env.task.scenario.name})", _TEXT),
            (f"y = {y:+.4f}   y_ref = {y_ref:+.4f} rad", _TEXT),
            (f"error = {err:+.2e}   funnel 1/phi0 = {width:.2e}", _BAD if abs(err) >= width else _TEXT),
            (f"cos(beta) - 2/3 = {margin:+.3f}", _BAD if not margin > 0 else _TEXT),
        ]
        for i, (text, color) in enumerate(lines):
            surf.blit(self._font.render(text, True, color), (10, 8 + 20 * i))
        self._draw_strip(surf, funnel, env.horizon)

        if self.render_mode == "human":
            pg.event.pump()
            self._window.blit(surf, (0, 0))
            pg.display.flip()
            self._clock.tick(self.fps)
            return None
        return np.transpose(np.array(pg.surfarray.pixels3d(surf), dtype=np.uint8), (1, 0, 2))

    def _draw_arm(self, surf: Any, x: NDArray, p: Any, y: float, y_ref: float) -> None:
        pg = self._pg
        a, b = float(x[0]), float(x[1])
        if not (math.isfinite(a) and math.isfinite(b)):
            surf.blit(self._font.render("state is not finite", True, _BAD), (250, 150))
            return
        scale = 130.0 / (2.0 * p.l)  # px per m: the arm reaches 2 l
        base = (250.0, 185.0)

        def pt(px: float, py: float) -> tuple[int, int]:
            return round(base[0] + scale * px), round(base[1] - scale * py)

        elbow = (p.l * math.cos(a), p.l * math.sin(a))
        tip = (elbow[0] + p.l * math.cos(a + b), elbow[1] + p.l * math.sin(a + b))
        track = (elbow[0] + p.s * math.cos(a + b), elbow[1] + p.s * math.sin(a + b))
        reach = 2.0 * p.l * scale
        pg.draw.circle(surf, (225, 225, 225), pt(0, 0), round(reach), 1)
        # B: the wedge |beta| < acos(2/3) around the extension of the first link
        bmax = math.acos(BETA_COS_BOUND)
        wedge = [pt(*elbow)] + [
            pt(elbow[0] + 0.8 * p.l * math.cos(a + w), elbow[1] + 0.8 * p.l * math.sin(a + w))
            for w in np.linspace(-bmax, bmax, 17)
        ]
        pg.draw.polygon(surf, _WEDGE, wedge)
        # target direction y_ref and output direction y
        r = 1.12 * 2.0 * p.l
        pg.draw.line(surf, _REF, pt(0, 0), pt(r * math.cos(y_ref), r * math.sin(y_ref)), 3)
        for k in range(0, 20, 2):
            r0, r1 = r * k / 20, r * (k + 1) / 20
            pg.draw.line(surf, _OUT, pt(r0 * math.cos(y), r0 * math.sin(y)), pt(r1 * math.cos(y), r1 * math.sin(y)), 1)
        label = self._small.render("y_ref", True, _REF)
        surf.blit(label, pt((r + 0.05) * math.cos(y_ref), (r + 0.05) * math.sin(y_ref)))
        # the links and joints
        pg.draw.line(surf, _LINK1, pt(0, 0), pt(*elbow), 9)
        pg.draw.line(surf, _LINK2, pt(*elbow), pt(*tip), 7)
        pg.draw.circle(surf, (40, 40, 40), pt(0, 0), 9)
        pg.draw.circle(surf, _TEXT, pt(*elbow), 7)
        pg.draw.circle(surf, _BG, pt(*elbow), 4)  # the passive joint: a ring
        pg.draw.circle(surf, _REF if math.cos(b) > BETA_COS_BOUND else _BAD, pt(*track), 5)

    def _draw_gauge(self, surf: Any, ratio: float) -> None:
        """A vertical bar: phi0 (y - y_ref), the funnel edges at +-1."""
        pg = self._pg
        x0, top, h, w = 585, 60, 220, 18
        mid = top + h // 2
        pg.draw.rect(surf, _BAND, (x0, top, w, h))
        pg.draw.rect(surf, _TEXT, (x0, top, w, h), 1)
        pg.draw.line(surf, _TEXT, (x0 - 4, mid), (x0 + w + 4, mid), 1)
        surf.blit(self._small.render("+1", True, _TEXT), (x0 + w + 4, top - 6))
        surf.blit(self._small.render("-1", True, _TEXT), (x0 + w + 4, top + h - 8))
        surf.blit(self._small.render("phi0 e", True, _TEXT), (x0 - 10, top - 26))
        if not math.isfinite(ratio):
            return
        c = max(-1.0, min(1.0, ratio))  # a violation fills the bar, in red
        yy = round(mid - c * h / 2)
        color = _BAD if abs(ratio) >= 1.0 else _LINK1
        pg.draw.rect(surf, color, (x0 + 2, min(mid, yy), w - 4, max(2, abs(yy - mid))))

    def _draw_strip(self, surf: Any, funnel: Any, horizon: float) -> None:
        """Error history against the output funnel over the horizon."""
        pg = self._pg
        left, right, top, bottom = 50, WIDTH - 15, _ARM_H + 12, HEIGHT - 22
        mid = (top + bottom) / 2
        ts = np.linspace(0.0, horizon, 200)
        widths = funnel.width(ts)
        errs = np.array([e for _, e in self._history]) if self._history else np.zeros(0)
        finite = errs[np.isfinite(errs)]
        ymax = 1.05 * max(float(widths.max()), float(np.max(np.abs(finite))) if finite.size else 0.0)

        def px(t: float, e: float) -> tuple[float, float]:
            e = max(-ymax, min(ymax, e))
            return left + (right - left) * t / horizon, mid - (bottom - top) / 2 * e / ymax

        band = [px(t, w) for t, w in zip(ts, widths, strict=True)] + [
            px(t, -w) for t, w in zip(ts[::-1], widths[::-1], strict=True)
        ]
        pg.draw.polygon(surf, _BAND, band)
        pg.draw.line(surf, _OUT, (left, mid), (right, mid), 1)
        pg.draw.rect(surf, _TEXT, (left, top, right - left, bottom - top), 1)
        surf.blit(self._small.render(f"+{ymax:.2f}", True, _TEXT), (4, top))
        surf.blit(self._small.render(f"-{ymax:.2f}", True, _TEXT), (4, bottom - 10))
        surf.blit(self._small.render("y - y_ref in the funnel +-1/phi0(t)", True, _TEXT), (left + 6, top + 4))
        surf.blit(self._small.render(f"t = 0 ... {horizon:g} s", True, _TEXT), (right - 90, bottom + 6))
        pts = [(px(t, e), abs(e) >= float(funnel.width(t))) for t, e in self._history if math.isfinite(e)]
        for (p0, _), (p1, bad) in zip(pts, pts[1:], strict=False):
            pg.draw.line(surf, _BAD if bad else _LINK1, p0, p1, 2)
        if pts:
            pg.draw.circle(surf, _BAD if pts[-1][1] else _LINK1, (round(pts[-1][0][0]), round(pts[-1][0][1])), 4)

    def close(self) -> None:
        """Close the window (``human``); the renderer cannot draw afterwards."""
        if self._window is not None:
            self._pg.display.quit()
            self._window = None
