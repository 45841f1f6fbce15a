"""FunnelArmVectorEnv: ``N`` FunnelArm-v0 arms held as arrays and stepped in one batched computation.

``gym.make_vec("FunnelArm-v0", num_envs=N, vectorization_mode="vector_entry_point")`` returns it (it is
also the default vectorisation of ``FunnelArm-v0``). It takes the arguments of :class:`FunnelArmEnv`
(validated by building one), has its spaces, reward, termination and info keys, and sub-env ``i``
seeded with ``s`` follows the same trajectory as ``FunnelArm-v0`` seeded with ``s`` (to rounding,
about 1e-15): every reset draws the episode with ``scenario.sample(rng_i)`` from a per-sub-env
generator ``rng_i = gymnasium.utils.seeding.np_random(seed_i)``, exactly as the single environment does.

Speed comes from batching (one call of a batched integrator per step for all arms, the default one
Dormand-Prince step per ``dt = 0.01``; with the ``"numba"`` backend also one compiled call for every
observation, reward and episode end, :mod:`funnel_env.fast`) and from tabulating what depends only on
the step index ``k`` (every sub-env's time is ``k dt``): the reference polynomial, the funnel width
and, when the scenario's disturbance is the same every episode, the disturbance at the integrator's
stage times. A
per-episode multi-sine (scenario ``random``) is evaluated from per-sub-env coefficient arrays with
phasors that are rotated by ``exp(i w dt)`` each step.

Autoreset: Gymnasium's next-step mode by default (``metadata["autoreset_mode"]``); ``autoreset_mode``
also takes ``SAME_STEP`` (infos ``final_obs`` / ``final_info``) and ``DISABLED`` (reset with
``options={"reset_mask": mask}``). Infos are a dict of arrays with ``_key`` masks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from funnel_env.backends import batch_integrator
from funnel_env.config import ConfiguredEnv, EnvConfig, resolve
from funnel_env.disturbances import SumOfSines
from funnel_env.dynamics import stage_time_grid
from funnel_env.env import FunnelArmEnv
from funnel_env.kernels import (
    BETA_COS_BOUND,
    DISTURBANCES_PER_STEP,
    DP5_C,
    IDX_BETA_MARGIN,
    IDX_ERROR,
    IDX_FUNNEL_RATIO,
    IDX_FUNNEL_WIDTH,
    IDX_T,
    IDX_Y,
    IDX_Y_REF,
    N_OBS,
    OBS_NAMES,
)
from funnel_env.reference import TransitionReference
from funnel_env.scenarios import Episode, Scenario

__all__ = ["FunnelArmVectorEnv", "INFO_KEYS", "check_num_envs"]

INFO_KEYS: tuple[str, ...] = (
    "t",
    "y",
    "y_ref",
    "error",
    "funnel_ratio",
    "violation",
    "beta_margin",
    "u",
    "saturated",
    "disturbance",
)
"""The info keys of FunnelArm-v0, in the order the single environment reports them."""

MAX_ARM_STEPS = 2**20
"""Largest ``num_envs x substeps`` of one vector env (the buffers grow with it)."""
_BYTES_PER_ARM_STEP = 1800
"""About the memory one arm and integrator step takes (measured with tracemalloc: 7 MiB at 4096 arms)."""

_N_OBS = len(OBS_NAMES)
_INFO_ROWS = np.array([OBS_NAMES.index(k) for k in ("t", "y", "y_ref", "error", "beta_margin")])


def check_num_envs(num_envs: Any, name: str = "num_envs") -> int:
    """``num_envs`` as an int >= 1; otherwise ``ValueError`` naming ``name``."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {num_envs!r}")
    return int(num_envs)


def _check_seeds(seed: Any, n: int) -> list[int | None]:
    """The seed of each of ``n`` sub-envs: an int ``s`` gives ``s + i``; checked before any state changes."""
    what = f"seed must be None, an integer >= 0 or a sequence of num_envs = {n} integers >= 0 (or None)"

    def one(v: Any) -> int | None:
        if v is None:
            return None
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{what}, got {seed!r}")
        return int(v)

    if seed is None:
        return [None] * n
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
        base = int(one(seed))  # type: ignore[arg-type]
        return [base + i for i in range(n)]
    if isinstance(seed, (str, bytes)) or not isinstance(seed, Sequence | np.ndarray):
        raise ValueError(f"{what}, got {seed!r}")
    seeds = [one(v) for v in seed]
    if len(seeds) != n:
        raise ValueError(f"{what}, got {len(seeds)} seeds")
    return seeds


def _check_autoreset_mode(mode: Any) -> AutoresetMode:
    """An AutoresetMode, its value (``"NextStep"``) or its name in any case (``"next_step"``)."""
    if isinstance(mode, AutoresetMode):
        return mode
    key = str(mode).replace("_", "").lower()
    for m in AutoresetMode:
        if key in (m.value.lower(), m.name.replace("_", "").lower()):
            return m
    allowed = [m.value for m in AutoresetMode]
    raise ValueError(f"autoreset_mode must be an AutoresetMode or one of {allowed}, got {mode!r}")


class FunnelArmVectorEnv(ConfiguredEnv, VectorEnv):
    """``num_envs`` FunnelArm-v0 environments stepped as one batch (see the module docstring).

    Parameters
    ----------
    num_envs : int
        Number of sub-environments, >= 1 (``num_envs x substeps`` at most :data:`MAX_ARM_STEPS`).
    scenario, **kwargs
        The keyword arguments of :class:`~funnel_env.env.FunnelArmEnv` (``dt``, ``horizon``, ``u_max``,
        ``substeps``, ``normalize_action``, ``terminate_on_violation``, ``x0``, the reward weights,
        ``imperfections``), shared by all sub-environments and checked by
        :meth:`funnel_env.config.EnvConfig.from_kwargs`.
    config : EnvConfig, optional
        Instead of the keyword arguments, a configuration built before.
    render_mode : None
        The vector environment does not render (use ``FunnelArm-v0`` for that).
    autoreset_mode : AutoresetMode or str
        ``"next_step"`` (default), ``"same_step"`` or ``"disabled"`` (or the enum).
    backend : {"auto", "numba", "numpy"}
        ``"numba"`` compiles the single environment's own step, observation and reward and loops over the
        arms (:mod:`funnel_env.fast`; ``pip install 'funnel-arm[fast]'``), ``"numpy"`` computes them as
        arrays (:class:`~funnel_env.dynamics.BatchIntegrator`, :meth:`_observe`) and needs nothing more;
        ``"auto"`` (default) takes numba when it is installed. The attribute ``backend`` is the one in use
        (``"numba"`` or ``"numpy"``); both agree with ``FunnelArm-v0`` to rounding.

    Raises
    ------
    ValueError
        If ``num_envs`` < 1, an argument of the single environment is invalid, ``backend`` is unknown
        (or ``"numba"`` without numba), or (in :meth:`step`) the actions are not finite or not of shape
        ``(num_envs, 1)`` / ``(num_envs,)``.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str | Scenario = "paper",
        render_mode: str | None = None,
        *,
        config: EnvConfig | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        backend: str = "auto",
        **kwargs: Any,
    ) -> None:
        n = check_num_envs(num_envs)
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (FunnelArmVectorEnv does not render), got {render_mode!r}")
        mode = _check_autoreset_mode(autoreset_mode)
        config = resolve(config, scenario, kwargs, "FunnelArmVectorEnv")
        if n * config.substeps > MAX_ARM_STEPS:
            raise ValueError(
                f"num_envs x substeps must be <= {MAX_ARM_STEPS} (about "
                f"{MAX_ARM_STEPS * _BYTES_PER_ARM_STEP / 2**30:.1f} GiB), got {n} x {config.substeps}"
            )
        # one single environment supplies the spaces and the task
        proto = FunnelArmEnv(config=config)
        resolve(config, "paper", {}, "FunnelArmVectorEnv", env=self)
        imp = self.imperfections
        self.num_envs = n
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.autoreset_mode = mode
        self.render_mode = None
        self.task = proto.task
        self.reward_weights = config.reward.as_dict()
        self.single_action_space = proto.action_space
        self.single_observation_space = proto.observation_space
        self.action_space = batch_space(self.single_action_space, n)
        self.observation_space = batch_space(self.single_observation_space, n)
        proto.close()

        sc = self.scenario
        self._ref_t0, self._ref_tf = sc.reference.t0, sc.reference.tf
        self._build_tables()
        # a disturbance that is the same in every episode is tabulated (set at the first reset)
        self._use_table = not sc.randomize_disturbance
        self._shared_dist: SumOfSines | None = None
        self._dist_table = np.zeros((1 + DISTURBANCES_PER_STEP * self.substeps, self.n_steps + 2))

        # per-sub-env state
        self._rngs: list[Any] = [None] * n  # a np.random.Generator per sub-env once seeded
        self._seeds: list[int | None] = [None] * n
        self.episodes: list[Episode | None] = [None] * n
        self._integ = batch_integrator(n, backend)
        self.backend: str = self._integ.name
        self._observe_all: Any = None  # the numba backend also compiles the single env's observation and reward
        if self.backend == "numba":
            from funnel_env.fast import observe_all

            self._observe_all = observe_all
        self._X = np.empty((4, n))  # the states as rows: (alpha, beta, alpha_dot, beta_dot) of every sub-env
        self._x0_col = np.asarray(self.x0, dtype=float)[:, None]
        self._X[:] = self._x0_col
        self._X_next = np.empty((4, n))
        self._h = self.dt / self.substeps
        self._k = np.zeros(n, dtype=np.int64)
        # what an episode draws besides its plant (which the integrator keeps), as rows written in one
        # call at a reset: sigma of eq. (6), y0, yf, yf - y0 three times (for y_ref and its two
        # derivatives in one call), d(0)
        par = self._par = np.zeros((7, n))
        self._sig, self._ref2, self._y0, self._yf, self._dy3, self._d0 = (
            par[0],
            par[1:3],
            par[1],
            par[2],
            par[3:6],
            par[6],
        )
        self._n_terms = 0
        self._alloc_phasors(0)
        self._autoreset = np.zeros(n, dtype=bool)
        self._has_reset = False
        w = config.reward
        self._c = {
            "dt": np.array(self.dt),
            "u_max": np.array(self.u_max),
            "neg_u_max": np.array(-self.u_max),
            "bound": np.array(BETA_COS_BOUND),
            "clip": np.array(w.ratio_clip),
            "alive": np.array(w.alive_bonus),
            "neg_w": -np.array([w.tracking_weight, w.effort_weight]),
            "inv_u_max": np.array(1.0 / self.u_max),
            "pen": np.array(w.termination_penalty),
            "n_steps": np.array(self.n_steps),
        }
        # imperfections: what is on, the delay line and the actuator's last output per sub-env
        self._imp_obs, self._imp_act = imp.obs_noise, imp.actuator
        self._obs_std = np.array(imp.obs_noise_std)
        self._delay = np.zeros((imp.input_delay, n))
        self._u_prev = np.zeros(n)
        self._O_meas = np.zeros((N_OBS, n))  # the last measured observation of every sub-env
        self._info_keys = INFO_KEYS + (("u_applied",) if imp.actuator else ())

    # -- tables over the step index k -----------------------------------------------------------------
    def _build_tables(self) -> None:
        """Reference polynomial (p0, p1/T, p2/T**2) and funnel width at t_k = k dt, k = 0..n_steps + 1."""
        unit = TransitionReference(0.0, 1.0, self._ref_t0, self._ref_tf)
        f0 = self.scenario.funnels[0]
        m = self.n_steps + 2
        tab = np.empty((4, m))
        for k in range(m):
            t = k * self.dt  # the single environment's time, with the same float operations
            tab[0:3, k] = unit.scalar(t)
            tab[3, k] = f0.a * math.exp(-f0.b * t) + f0.c_f
        self._ref_table = tab

    def _tabulate(self, dist: SumOfSines) -> NDArray:
        """d at the integrator's stage times of every step k (:func:`~funnel_env.dynamics.stage_times`)."""
        times = stage_time_grid(self.n_steps + 2, self.dt, self.substeps).T
        evaluate = getattr(dist, "evaluate", None)  # as the single environment's table does
        if evaluate is None:
            return np.vectorize(dist, otypes=[float])(times)
        return np.asarray(evaluate(times), dtype=float)

    # -- per-sub-env multi-sine disturbances ----------------------------------------------------------
    def _alloc_phasors(self, n_terms: int) -> None:
        """Coefficient and phasor arrays for up to ``n_terms`` sine terms per sub-env (kept on growth)."""
        n, p = self.num_envs, 1 + DISTURBANCES_PER_STEP * self.substeps
        old = getattr(self, "_ph", None)
        ph = {
            "off": np.zeros(n),
            "sc": np.zeros((2 * n_terms, n)),  # sin(w t_k), cos(w t_k)
            "rot": np.zeros((2, n_terms, n)),  # cos(w dt), sin(w dt)
            "ab": np.zeros((p, 2 * n_terms, n)),  # stage weights of sin(w t_k) and cos(w t_k)
        }
        if old is not None and self._n_terms:
            j = self._n_terms
            ph["off"][:] = old["off"]
            ph["sc"][:j], ph["sc"][n_terms : n_terms + j] = old["sc"][:j], old["sc"][j:]
            ph["rot"][:, :j] = old["rot"]
            ph["ab"][:, :j], ph["ab"][:, n_terms : n_terms + j] = old["ab"][:, :j], old["ab"][:, j:]
        self._ph = ph
        self._n_terms = n_terms

    def _set_phasors(self, idx: Sequence[int], dists: Sequence[SumOfSines]) -> None:
        """Coefficients of the sub-envs ``idx`` and their phasors at their current step (exact trig)."""
        need = max((len(d.freq) for d in dists), default=0)
        if need > self._n_terms:
            self._alloc_phasors(need)
        j, s, m = self._n_terms, self.substeps, len(idx)
        if not j or not m:
            return
        h = self.dt / s
        deltas = np.array([0.0] + [i * h + c * h for i in range(s) for c in DP5_C[1:]])
        sa, ca, w = np.zeros((3, m, j))
        for r, d in enumerate(dists):
            q = len(d.freq)
            sa[r, :q], ca[r, :q], w[r, :q] = d.sin_amp, d.cos_amp, d.freq
        ix = np.asarray(idx)
        ph = self._ph
        ph["off"][ix] = [d.offset for d in dists]
        wt = w * (self._k[ix] * self.dt)[:, None]
        ph["sc"][:j, ix], ph["sc"][j:, ix] = np.sin(wt).T, np.cos(wt).T
        ph["rot"][0][:, ix], ph["rot"][1][:, ix] = np.cos(w * self.dt).T, np.sin(w * self.dt).T
        wd = deltas[:, None, None] * w.T[None]  # (p, j, m)
        cd, sd = np.cos(wd), np.sin(wd)
        saT, caT = sa.T[None], ca.T[None]
        ph["ab"][:, :j, ix] = saT * cd - caT * sd
        ph["ab"][:, j:, ix] = saT * sd + caT * cd

    def _disturbance_now(self) -> NDArray:
        """d at the stage times of the current step of every sub-env, shape (1 + 5 substeps, N)."""
        if self._use_table:
            return np.take(self._dist_table, self._k, axis=1, mode="clip")
        ph = self._ph
        sc, ab = ph["sc"], ph["ab"]
        out = ab[:, 0] * sc[0] if len(sc) else np.zeros(ab.shape[::2])
        for j in range(1, len(sc)):  # term by term, in order: a sub-env's value does not depend on the batch size
            out += ab[:, j] * sc[j]  # (einsum's summation order, and so its rounding, does)
        np.add(out, ph["off"], out)
        return out

    def _rotate_phasors(self) -> None:
        if self._use_table or not self._n_terms:
            return
        j = self._n_terms
        sc, (cw, sw) = self._ph["sc"], self._ph["rot"]
        s, c = sc[:j], sc[j:]
        s_new = s * cw + c * sw
        np.multiply(c, cw, c)
        np.subtract(c, s * sw, c)
        s[...] = s_new

    # -- resets ---------------------------------------------------------------------------------------
    def _plants(self, factors: Any, mask: NDArray) -> list[Any]:
        """The plants of ``options['plant_factors']`` per sub-env (None where not reset), all checked first."""
        n = self.num_envs
        try:
            f = np.asarray(factors, dtype=float) if not isinstance(factors, str) else None
        except (TypeError, ValueError):
            f = None
        if f is None or f.shape not in ((3,), (n, 3)):
            raise ValueError(
                f"options['plant_factors'] must have shape (3,) or ({n}, 3) (m, c, d factors), got {factors!r}"
            )
        rows = np.broadcast_to(f, (n, 3))
        sc = self.scenario
        return [
            sc.uncertainty.plant(sc.nominal, rows[i], f"options['plant_factors'][{i}]") if mask[i] else None
            for i in range(n)
        ]

    def _reset_envs(self, idx: NDArray, plants: list[Any] | None = None) -> None:
        """Draw new episodes for the sub-envs ``idx`` (each from its own generator) and restart them.

        ``plants``: per sub-env, a plant that replaces the drawn one (:meth:`reset`'s ``plant_factors``)."""
        sc = self.scenario
        eps = []
        for i in idx.tolist():
            rng = self._rngs[i]
            if rng is None:
                rng, self._seeds[i] = seeding.np_random(None)
                self._rngs[i] = rng
            ep = sc.sample(rng)
            if plants is not None and plants[i] is not None:
                ep = Episode(plants[i], ep.reference, ep.disturbance)
            ep = self.imperfections.apply_to_episode(ep)
            r = ep.reference
            if r.t0 != self._ref_t0 or r.tf != self._ref_tf:
                raise ValueError(
                    f"scenario {sc.name!r} drew a reference with t0, tf = {r.t0}, {r.tf}; the vector env needs the "
                    f"scenario's ({self._ref_t0}, {self._ref_tf}) in every episode"
                )
            self.episodes[i] = ep
            eps.append(ep)
        rows = []
        for e in eps:
            p, r = e.plant, e.reference
            dy = r.yf - r.y0
            rows.append((p.sigma, r.y0, r.yf, dy, dy, dy, e.disturbance(0.0), p.k, p.c, p.d))
        vals = np.array(rows)
        self._par[:, idx] = vals[:, :7].T
        self._integ.set_plants(vals[:, 7], vals[:, 8], vals[:, 9], idx)
        self._X[:, idx] = self._x0_col
        self._k[idx] = 0
        if self._imp_act:
            self._delay[:, idx] = 0.0
            self._u_prev[idx] = 0.0
        if self._use_table and self._shared_dist is None:
            self._shared_dist = eps[0].disturbance
            self._dist_table = self._tabulate(self._shared_dist)
        if not self._use_table:
            self._set_phasors(idx.tolist(), [e.disturbance for e in eps])
        elif any(e.disturbance != self._shared_dist for e in eps):
            # a scenario whose disturbance varies after all: switch every sub-env to its own coefficients
            self._use_table = False
            live = [(i, e) for i, e in enumerate(self.episodes) if e is not None]
            self._set_phasors([i for i, _ in live], [e.disturbance for _, e in live])

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray, dict[str, Any]]:
        """Reset the sub-envs and return the batch of first observations and the infos.

        Parameters
        ----------
        seed : int, sequence of int or None, or None
            An int ``s`` seeds sub-env ``i`` with ``s + i``; a sequence gives one seed (or None) per
            sub-env; None keeps each sub-env's generator (a fresh random one the first time).
        options : dict, optional
            ``{"reset_mask": bool array of shape (num_envs,)}`` resets only those sub-envs;
            ``{"plant_factors": F}`` sets the plants of the reset sub-envs to ``m, c, d = F x nominal``, ``F``
            of shape (3,) (every sub-env) or (num_envs, 3) (row i for sub-env i), plants of the scenario's
            published set (as :meth:`FunnelArmEnv.reset`; a factor outside it raises ``ValueError`` and
            changes nothing).
        """
        n = self.num_envs
        seeds = _check_seeds(seed, n)
        mask = np.ones(n, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (n,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({n},) with a True entry")
        if not self._has_reset and not mask.all():
            raise ValueError("options['reset_mask']: the first reset must reset every sub-env")
        plants: list[Any] | None = None
        if options is not None and "plant_factors" in options:
            plants = self._plants(options["plant_factors"], mask)
        if isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
        idx = np.flatnonzero(mask)
        for i in idx.tolist():
            if seeds[i] is not None:
                self._rngs[i], self._seeds[i] = seeding.np_random(seeds[i])
        self._reset_envs(idx, plants)
        self._has_reset = True
        self._autoreset[idx] = False
        O = self._observe()
        obs = self._measure(O, idx).T
        u = np.zeros(n)
        sat = np.zeros(n, dtype=bool)
        infos = self._infos(O, np.abs(O[IDX_FUNNEL_RATIO]), u, sat, self._d0.copy(), mask, u_applied=np.zeros(n))
        return obs, infos

    # -- stepping -------------------------------------------------------------------------------------
    def _check_actions(self, actions: Any) -> NDArray:
        n = self.num_envs
        if np.iscomplexobj(actions):
            raise ValueError(f"actions must be real numbers of shape ({n}, 1), got complex values; nothing was stepped")
        kind = actions.dtype.kind if isinstance(actions, np.ndarray) else np.asarray(actions).dtype.kind
        if kind not in "fiu":  # strings, booleans, objects are not torques (np.asarray would convert "1.0", True)
            raise ValueError(f"actions must be real numbers of shape ({n}, 1), got {actions!r}; nothing was stepped")
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"actions must be numbers of shape ({n}, 1), got {actions!r}") from None
        if a.shape == (n, 1):
            a = a[:, 0]
        elif a.shape != (n,):
            raise ValueError(f"actions must have shape ({n}, 1) or ({n},), got shape {a.shape}")
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            raise ValueError(f"actions must be finite, got non-finite values at sub-envs {bad}; nothing was stepped")
        return a

    def _observe_compiled(self, u: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        """Observation rows, info rows, rewards, terminations, truncations from the compiled kernels (numba)."""
        cfg = self.config
        return self._observe_all(
            self._X,
            self._k,
            self._ref_table,
            self._sig,
            self._y0,
            self._yf,
            self._dy3[0],
            u,
            dt=cfg.dt,
            n_steps=cfg.n_steps,
            terminate_on_violation=cfg.terminate_on_violation,
            u_max=cfg.u_max,
            reward=cfg.reward,
        )

    def _measure(self, O: NDArray, idx: NDArray | None = None) -> NDArray:
        """What the agents see: ``O`` itself, or under measurement noise the observation of a noisy state.

        The sub-envs ``idx`` (default all) draw new noise from their generators, in index order; the others
        keep their last measured observation.
        """
        if not self._imp_obs:
            return O
        idx = np.arange(self.num_envs) if idx is None else idx
        Xm = self._X.copy()
        for i in idx.tolist():
            Xm[:, i] = self._X[:, i] + self._rngs[i].standard_normal(4) * self._obs_std
        self._O_meas[:, idx] = self._observe(Xm)[:, idx]
        return self._O_meas.copy()

    def _actuate(self, u: NDArray, live: NDArray) -> NDArray:
        """The torques that act for the commands ``u``: delay line, actuator response, torque noise.

        Only the sub-envs ``live`` (those that step, not those that autoreset) advance their actuator
        state and draw torque noise.
        """
        imp = self.imperfections
        out = u.copy()
        if imp.input_delay:
            D = self._delay
            out[live] = D[0, live]
            D[:-1, live] = D[1:, live]
            D[-1, live] = u[live]
        if imp.actuator_gain != 1.0:
            prev = self._u_prev
            out[live] = prev[live] + imp.actuator_gain * (out[live] - prev[live])
            prev[live] = out[live]
        if imp.torque_noise_std > 0.0:
            for i in np.flatnonzero(live).tolist():
                out[i] = out[i] + imp.torque_noise_std * float(self._rngs[i].standard_normal())
        return out

    def _observe(self, X: NDArray | None = None) -> NDArray:
        """The observations as rows, shape (17, N): row j is observation entry j of every sub-env.

        Of the states ``X`` (shape (4, N)), by default the sub-envs' own.
        """
        c = self._c
        X = self._X if X is None else X
        O = np.empty((_N_OBS, self.num_envs))
        mul, add = np.multiply, np.add
        mul(self._k, c["dt"], O[0])
        O[1:5] = X
        y, yd, yr, yrd, e, ed = O[5], O[6], O[7], O[8], O[10], O[11]
        mul(self._sig, X[1], y)
        add(X[0], y, y)  # y = alpha + sigma beta, eq. (6)
        mul(self._sig, X[3], yd)
        add(X[2], yd, yd)
        R = np.take(self._ref_table, self._k, axis=1, mode="clip")
        mul(R[0:3], self._dy3, O[7:10])
        add(self._y0, yr, yr)
        np.subtract(y, yr, e)
        np.subtract(yd, yrd, ed)
        w = R[3]
        np.divide(e, w, O[IDX_FUNNEL_RATIO])
        O[IDX_FUNNEL_WIDTH] = w
        np.cos(X[1], O[IDX_BETA_MARGIN])
        np.subtract(O[IDX_BETA_MARGIN], c["bound"], O[IDX_BETA_MARGIN])
        O[15:17] = self._ref2
        return O

    def _infos(
        self,
        O: NDArray,
        ratio: NDArray,
        u: NDArray,
        sat: NDArray,
        dist: NDArray,
        mask: NDArray | None = None,
        rows: NDArray | None = None,
        u_applied: NDArray | None = None,
    ) -> dict[str, Any]:
        n = self.num_envs
        if rows is None:
            rows = np.take(O, _INFO_ROWS, axis=0)  # copies, so that the infos do not alias the observations
        t, y, y_ref, error, margin = rows[:5]
        m = list(np.ones((len(INFO_KEYS), n), dtype=bool) if mask is None else np.tile(mask, (len(INFO_KEYS), 1)))
        infos = {  # the order of INFO_KEYS, each with its own mask array
            "t": t,
            "_t": m[0],
            "y": y,
            "_y": m[1],
            "y_ref": y_ref,
            "_y_ref": m[2],
            "error": error,
            "_error": m[3],
            "funnel_ratio": ratio,
            "_funnel_ratio": m[4],
            "violation": ratio >= 1.0,
            "_violation": m[5],
            "beta_margin": margin,
            "_beta_margin": m[6],
            "u": u,
            "_u": m[7],
            "saturated": sat,
            "_saturated": m[8],
            "disturbance": dist,
            "_disturbance": m[9],
        }
        if self._imp_act:
            infos["u_applied"], infos["_u_applied"] = u_applied, m[7].copy()
        return infos

    def step(self, actions: Any) -> tuple[NDArray, NDArray, NDArray, NDArray, dict[str, Any]]:
        """Step every sub-env by ``dt`` (sub-envs that ended on the previous step are reset instead).

        Parameters
        ----------
        actions : array_like, shape (num_envs, 1) or (num_envs,)
            Torques (or normalised actions); out-of-range values are clipped (``info["saturated"]``).
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        c = self._c
        if self.normalize_action:
            a = np.multiply(a, c["u_max"])
        u = np.minimum(a, c["u_max"])
        np.maximum(u, c["neg_u_max"], out=u)
        sat = np.not_equal(u, a)  # clipped (a is finite)
        D = self._disturbance_now()
        dist = D[0]
        auto = None
        ua = u
        if self._imp_act:
            ua = self._actuate(u, ~self._autoreset)
        with np.errstate(all="ignore"):  # sub-envs that ended may hold non-finite states
            X = self._integ.step(self._X, ua, D, self._h, self.substeps, self._X_next)
            self._X, self._X_next = X, self._X
            self._k += 1
            self._rotate_phasors()
            if self.autoreset_mode is AutoresetMode.NEXT_STEP and self._autoreset.any():
                auto = np.flatnonzero(self._autoreset)
                self._reset_envs(auto)
            if self._observe_all is not None:
                O, info_rows, rew, term, trunc = self._observe_compiled(u)
                ratio = info_rows[5]
            else:
                O = self._observe()
                info_rows = None
                ratio = np.abs(O[IDX_FUNNEL_RATIO])
                fin = np.isfinite(self._X.sum(axis=0))
                term = np.less_equal(fin, O[IDX_BETA_MARGIN] <= 0.0)  # not finite, or beta outside B
                if self.terminate_on_violation:
                    term |= ratio >= 1.0
                trunc = np.greater(self._k >= c["n_steps"], term)
                # alive - w_track min(ratio, clip)**2 - w_u (u / u_max)**2 - penalty (ratio = clip if not finite)
                S = np.empty((2, self.num_envs))
                S[0] = c["clip"]
                np.minimum(ratio, c["clip"], out=S[0], where=fin)
                np.multiply(u, c["inv_u_max"], S[1])
                np.multiply(S, S, S)
                rew = np.dot(c["neg_w"], S)
                rew += c["alive"]
                rew -= c["pen"] * term
        if auto is not None:
            rew[auto] = 0.0
            term[auto] = False
            trunc[auto] = False
            u[auto] = 0.0
            sat[auto] = False
            dist[auto] = self._d0[auto]
            if ua is not u:
                ua[auto] = 0.0
        obs = self._measure(O).T
        infos = self._infos(O, ratio, u, sat, dist, rows=info_rows, u_applied=ua)
        done = term | trunc
        if self.autoreset_mode is AutoresetMode.NEXT_STEP:
            self._autoreset = done
        elif self.autoreset_mode is AutoresetMode.SAME_STEP and done.any():
            obs, infos = self._same_step_reset(done, obs, infos)
        return obs, rew, term, trunc, infos

    def _same_step_reset(self, done: NDArray, obs: NDArray, infos: dict[str, Any]) -> tuple[NDArray, dict[str, Any]]:
        """Gymnasium's same-step autoreset: ``final_obs`` / ``final_info`` for ended sub-envs, then reset."""
        n = self.num_envs
        idx = np.flatnonzero(done)
        final_obs = np.full(n, None, dtype=object)
        for i in idx.tolist():
            final_obs[i] = obs[i].copy()
        final_info: dict[str, Any] = {}
        for key in self._info_keys:
            v = infos[key]
            arr = np.zeros_like(v)
            arr[idx] = v[idx]
            final_info[key], final_info["_" + key] = arr, done.copy()
        self._reset_envs(idx)
        O = self._observe()
        new_obs = self._measure(O, idx).T
        obs[idx] = new_obs[idx]
        zero = np.zeros(len(idx))
        for key, v in zip(INFO_KEYS, (O[IDX_T], O[IDX_Y], O[IDX_Y_REF], O[IDX_ERROR]), strict=False):
            infos[key][idx] = v[idx]
        ratio = np.abs(O[IDX_FUNNEL_RATIO][idx])
        infos["funnel_ratio"][idx] = ratio
        infos["violation"][idx] = ratio >= 1.0
        infos["beta_margin"][idx] = O[IDX_BETA_MARGIN][idx]
        infos["u"][idx] = zero
        if "u_applied" in infos:
            infos["u_applied"][idx] = zero
        infos["saturated"][idx] = False
        infos["disturbance"][idx] = self._d0[idx]
        infos["final_obs"], infos["_final_obs"] = final_obs, done.copy()
        infos["final_info"], infos["_final_info"] = final_info, done.copy()
        return obs, infos

    # -- accessors ------------------------------------------------------------------------------------
    def step_parts(self, actions: Any) -> dict[str, Any]:
        """The parts of one :meth:`step` as callables without arguments, for profiling (nothing is advanced).

        ``"integrator"`` advances the current states by ``dt`` with the torques of ``actions`` into a
        scratch buffer; with the numba backend ``"observation and reward"`` computes the observations,
        rewards and episode ends of the current states. Call :meth:`reset` first.
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before step_parts()")
        a = self._check_actions(actions)
        u = np.clip(a * self.u_max if self.normalize_action else a, -self.u_max, self.u_max)
        D = self._disturbance_now()
        X, scratch = self._X, np.empty_like(self._X)
        parts: dict[str, Any] = {"integrator": lambda: self._integ.step(X, u, D, self._h, self.substeps, scratch)}
        if self._observe_all is not None:
            parts["observation and reward"] = lambda: self._observe_compiled(u)
        return parts

    @property
    def states(self) -> NDArray[np.float64]:
        """The plant states (alpha, beta, alpha_dot, beta_dot) of every sub-env, shape (N, 4), as a copy."""
        return self._X.T.copy()

    @property
    def np_random_seeds(self) -> list[int | None]:
        """The seed of each sub-env's generator (None before the first reset)."""
        return list(self._seeds)

    def __repr__(self) -> str:
        return f"FunnelArmVectorEnv(num_envs={self.num_envs}, scenario={self.scenario.name!r})"
