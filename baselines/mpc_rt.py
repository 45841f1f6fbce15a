"""The MPC's real-time solver: Gauss-Newton SQP real-time iterations on HPIPM, one stage compiled to C.

The problem is the one of :mod:`baselines.mpc`, written stage by stage in the variables
``w = [x_0 v_0 x_1 v_1 ... x_{N-1} v_{N-1} x_N]`` with ``v_k = (u_k, s^phi_k, s^B_k)``:

- stage ``k`` has the cost ``|r_k(x_k, v_k)|^2 + rho (s^phi_k + s^B_k)`` (a least-squares residual: the
  tracking error of ``x_k`` and the effort of ``u_k``; for the funnel MPC the funnel residual
  ``phi e / sqrt(1 - phi^2 e^2)`` instead of the tracking error), the dynamics gap
  ``x_{k+1} - F(x_k, u_k + d_hat)`` and the soft funnel and B constraints of the predicted next state
  ``F(x_k, u_k + d_hat)`` (so that a stage's constraints hold only its own variables, as HPIPM needs);
- the last state has the tracking residual and the terminal residual ``Psi(x_N) - ybar_ref``.

At the constraints' solution ``F(x_k, .) = x_{k+1}``, so this is the same NLP as the IPOPT solve. One
iteration linearises every stage (one compiled function of one stage, mapped over the horizon), forms the
Gauss-Newton QP (Hessian ``J^T J`` of the residuals: positive semi-definite, no multipliers needed; plus
:data:`DAMPING` on the torques) and solves it with HPIPM's Riccati-based interior point method, then takes
the full step. The QP is solved first with the slacks fixed at 0 (hard constraints, 3-4 interior-point
iterations instead of about 10), and with the slacks only when that one is infeasible; while it is
feasible the two have the same solution (the penalty is exact).

Compiled functions
    The QP's data (the mapped stage function, its Jacobians and the assembly of the QP matrices) are
    generated as C by CasADi's code generator, compiled once with the system's C compiler (``$CC``, else
    ``gcc``; flags :data:`CFLAGS`, portable: no ``-march=native``, no fast-math) and loaded with
    ``casadi.external``. The shared library is cached in :func:`funnel_env.jitcache.cache_dir`
    (``casadi/``), its file name the digest of the C source, CasADi's version and the flags, so a changed
    problem is compiled again and an unchanged one loads in under a second (the C source is generated
    again to find its digest). ``FUNNEL_ARM_CACHE_DIR=off``
    compiles into a temporary directory in every process. A damaged cache file is rebuilt (one line on
    stderr says so); without a C compiler the functions run uncompiled (one warning says so).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.symbolic import N_STAGE_TIMES, casadi, step_function
from funnel_env.jitcache import cache_dir

__all__ = ["CFLAGS", "DAMPING", "QP_INF", "NX", "NV", "NH", "RealTimeQP", "compiled", "find_compiler"]

NX, NV, NH = 4, 3, 3
"""States, stage variables ``(u, s_funnel, s_beta)`` and path constraints per stage."""

CFLAGS = ("-O2", "-fPIC", "-shared")
"""Flags of the compiled functions (portable: the results do not depend on the CPU)."""

DAMPING = 3e-4
"""Added to the Gauss-Newton Hessian's torque entries (Levenberg-Marquardt). Without it the full steps
oscillate where the model's curvature, which Gauss-Newton leaves out, is large (a mismatched plant); more
damping calms the torque further but slows the iterations down (see the ceiling page)."""

QP_INF = 1e4
"""HPIPM's stand-in for an infinite bound (its default 1e8 stalls its interior point method on this problem)."""

NQ = 14
"""Parameters per stage (see :func:`stage_function`)."""

NQN = 11
"""Parameters of the last state."""

_warned_no_compiler = False


def find_compiler() -> str | None:
    """The C compiler: ``$CC`` if set (None if it is not found), else ``gcc`` or ``cc`` on the PATH."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("gcc") or shutil.which("cc")


def _funnel_residual(ca: Any, e: Any, phi: Any, zc: float = 0.9) -> Any:
    """``phi e / sqrt(1 - phi^2 e^2)`` (its square is ``1/(1 - phi^2 e^2) - 1``), continued linearly past ``zc``.

    Outside ``phi^2 e^2 <= zc`` the residual goes on as its tangent at the boundary of that region, so the
    cost stays finite (and grows fast) for an iterate outside the funnel.
    """
    z = phi * e
    zb = np.sqrt(zc)
    inside = z / ca.sqrt(1.0 - z * z)
    r_b = zb / np.sqrt(1.0 - zc)
    dr_b = (1.0 - zc) ** -1.5
    outside = ca.sign(z) * (r_b + dr_b * (ca.fabs(z) - zb))
    return ca.if_else(ca.fabs(z) <= zb, inside, outside)


def stage_function(interval: float, substeps: int, cost: str) -> Any:
    """``S(x[4], v[3], q[NQ]) -> (x_next, J_next, r, J_r, h, J_h)`` of one stage (Jacobians in ``(x, v)``).

    ``q = (k, c, d, sigma, d_hat, yref_k, sqrt(w_track), sqrt(w_effort)/u_max, yref_next, width_next,
    1 - funnel_margin, 2/3 + beta_margin, width_k, 0)``. ``cost`` is ``"track"`` (the squared tracking error
    in units of 0.01 rad) or ``"funnel"`` (the funnel MPC's ``1/(1 - phi^2 e^2)``, ``phi = 1/width_k``).
    """
    ca = casadi()
    F = step_function(interval, substeps)
    x, v, q = ca.SX.sym("x", NX), ca.SX.sym("v", NV), ca.SX.sym("q", NQ)
    k, c, d, sigma, d_hat = q[0], q[1], q[2], q[3], q[4]
    yref, sw_track, su, yref_n, width_n, lim, beta_off, width = q[5], q[6], q[7], q[8], q[9], q[10], q[11], q[12]
    nd = 1 + N_STAGE_TIMES * substeps
    xn = F(x, v[0], ca.repmat(d_hat, nd, 1), ca.vertcat(k, c, d))
    e = x[0] + sigma * x[1] - yref
    if cost == "track":
        r_e = sw_track * e / 0.01
    elif cost == "funnel":
        r_e = sw_track * _funnel_residual(ca, e, 1.0 / width)
    else:
        raise ValueError(f"cost must be 'track' or 'funnel', got {cost!r}")
    r = ca.vertcat(r_e, su * v[0])
    e_n = xn[0] + sigma * xn[1] - yref_n
    h = ca.vertcat(
        e_n - lim * width_n - v[1] * width_n, e_n + lim * width_n + v[1] * width_n, ca.cos(xn[1]) - beta_off + v[2]
    )
    z = ca.vertcat(x, v)
    outs = [xn, ca.jacobian(xn, z), r, ca.jacobian(r, z), h, ca.jacobian(h, z)]
    return ca.Function("mpc_stage", [x, v, q], [ca.densify(o) for o in outs])


def terminal_function(cost: str) -> Any:
    """``T(x[4], q[NQN]) -> (r, J_r)``: the last state's tracking residual and the terminal residual on Psi (22).

    ``q = (sigma, yref_N, sqrt(w_track), lam2 k / c, D, p2, ybar_ref, sqrt(w_terminal), width_N, 0, 0)``.
    """
    ca = casadi()
    x, q = ca.SX.sym("x", NX), ca.SX.sym("q", NQN)
    sigma, yref, sw, lk, D, p2, ybar, sw_term, width = (q[i] for i in range(9))
    a, b, ad, bd = x[0], x[1], x[2], x[3]
    e = a + sigma * b - yref
    r_e = sw * e / 0.01 if cost == "track" else sw * _funnel_residual(ca, e, 1.0 / width)
    eta2 = (1.0 / 3.0 + 0.5 * ca.cos(b)) * ad + bd / 3.0
    psi = (-b + lk * eta2) / D - p2 * (a + sigma * b)
    r = ca.vertcat(r_e, sw_term * (psi - ybar) / 0.01)
    return ca.Function("mpc_terminal", [x, q], [ca.densify(r), ca.densify(ca.jacobian(r, x))])


def qp_data_function(n: int, interval: float, substeps: int, cost: str, slack_reg: float = 1e-8) -> Any:
    """``G(w, Q[NQ x n], qN[NQN], lin[NV], lbh[NH x n], ubh[NH x n]) -> (H, g, A, lba, uba)``: the QP of a step.

    The Gauss-Newton QP in the step ``dw`` (cost ``0.5 |r + J dw|^2 + lin' dv``).
    ``lin`` is the linear cost of ``v`` (``(0, rho, rho)``). The constraints of stage ``k`` are its dynamics
    gap (4 rows) and then its path constraints (3), as HPIPM reads them; the step's bounds are the
    caller's.
    """
    ca = casadi()
    S = stage_function(interval, substeps, cost).map(n, "serial")
    T = terminal_function(cost)
    nz = NX + NV
    w = ca.MX.sym("w", nz * n + NX)
    Q, qN = ca.MX.sym("Q", NQ, n), ca.MX.sym("qN", NQN)
    lin, lbh, ubh = ca.MX.sym("lin", NV), ca.MX.sym("lbh", NH, n), ca.MX.sym("ubh", NH, n)
    W = ca.reshape(w[: nz * n], nz, n)
    X, V, XN = W[:NX, :], W[NX:, :], w[nz * n :]
    xn, Jn, r, Jr, h, Jh = S(X, V, Q)
    rN, JrN = T(XN, qN)
    X_next = ca.horzcat(X[:, 1:], XN)
    gap = X_next - xn
    reg = ca.DM(np.diag([0.0] * NX + [0.0] + [slack_reg] * (NV - 1)))
    H_blocks, g_parts, A_rows, lba, uba = [], [], [], [], []
    eye = ca.MX(ca.DM.eye(NX))
    for j in range(n):
        Jr_j = Jr[:, j * nz : (j + 1) * nz]
        H_blocks.append(ca.mtimes(Jr_j.T, Jr_j) + reg)
        g_parts.append(ca.mtimes(Jr_j.T, r[:, j]) + ca.vertcat(ca.MX(NX, 1), lin))
        Jn_j, Jh_j = Jn[:, j * nz : (j + 1) * nz], Jh[:, j * nz : (j + 1) * nz]
        left = ca.MX(NX + NH, nz * j)
        right = ca.MX(NX + NH, nz * (n - 1 - j))
        block = ca.vertcat(ca.horzcat(Jn_j, -eye), ca.horzcat(Jh_j, ca.MX(NH, NX)))
        A_rows.append(ca.horzcat(left, block, right))
        lba += [gap[:, j], lbh[:, j] - h[:, j]]
        uba += [gap[:, j], ubh[:, j] - h[:, j]]
    H_blocks.append(ca.mtimes(JrN.T, JrN))
    g_parts.append(ca.mtimes(JrN.T, rN))
    H = ca.diagcat(*H_blocks)
    A = ca.vertcat(*A_rows)
    outs = [H, ca.vertcat(*g_parts), A, ca.vertcat(*lba), ca.vertcat(*uba)]
    return ca.Function(
        f"mpc_qp_{cost}_{n}",
        [w, Q, qN, lin, lbh, ubh],
        outs,
        ["w", "Q", "qN", "lin", "lbh", "ubh"],
        ["H", "g", "A", "lba", "uba"],
    )


def compiled(fn: Any) -> tuple[Any, str]:
    """``fn`` compiled to C and loaded (``casadi.external``), from the disk cache when it is there.

    Returns the function and how it was had: ``"cached"``, ``"compiled"`` or ``"uncompiled"`` (no C
    compiler: ``fn`` itself, with one warning per process naming the missing compiler).
    """
    global _warned_no_compiler
    ca = casadi()
    cc = find_compiler()
    if cc is None:
        if not _warned_no_compiler:
            want = f"$CC = {os.environ['CC']!r}" if os.environ.get("CC") else "gcc or cc"
            warnings.warn(
                f"no C compiler ({want} not found on the PATH): the MPC runs its functions uncompiled "
                "(a few times slower)",
                RuntimeWarning,
                stacklevel=3,
            )
            _warned_no_compiler = True
        return fn, "uncompiled"
    name = fn.name()
    with tempfile.TemporaryDirectory(prefix="funnel-arm-cg-") as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(fn)
        cg.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_text()
        flags = list(CFLAGS)
        key = "\n".join([ca.__version__, Path(cc).name, " ".join(flags), source])
        digest = hashlib.sha256(key.encode()).hexdigest()[:20]
        root = cache_dir()
        lib_dir = Path(tmp) if root is None else root / "casadi"
        lib = lib_dir / f"{name}_{digest}.so"
        if lib.is_file():
            try:
                return ca.external(name, str(lib)), "cached"
            except RuntimeError:
                print(f"the compiled MPC functions in {lib} are damaged: compiling them again", file=sys.stderr)
        try:
            lib_dir.mkdir(parents=True, exist_ok=True)
            fd, part = tempfile.mkstemp(dir=lib_dir, suffix=".so.part")
        except OSError:  # the cache cannot be written: compile into the temporary directory
            lib = Path(tmp, lib.name)
            fd, part = tempfile.mkstemp(dir=tmp, suffix=".so.part")
        os.close(fd)
        try:
            subprocess.run(
                [cc, *flags, str(Path(tmp, f"{name}.c")), "-o", part, "-lm"], check=True, capture_output=True, text=True
            )
            os.replace(part, lib)
        except (OSError, subprocess.CalledProcessError) as exc:
            Path(part).unlink(missing_ok=True)
            err = (getattr(exc, "stderr", None) or str(exc)).strip().splitlines() or [type(exc).__name__]
            warnings.warn(
                f"compiling the MPC's functions with {cc} failed ({err[0]}): they run uncompiled",
                RuntimeWarning,
                stacklevel=3,
            )
            return fn, "uncompiled"
        return ca.external(name, str(lib)), "compiled"  # (with the cache off, loaded before tmp is removed)


class RealTimeQP:
    """The MPC's stage-structured problem solved by Gauss-Newton SQP iterations with HPIPM.

    Parameters
    ----------
    n : int
        Intervals of the prediction grid.
    interval : float
        Their length in s.
    cost : str
        ``"track"`` (the MPC) or ``"funnel"`` (the funnel MPC).
    hpipm_options : dict
        Options of HPIPM (``casadi.conic(..., "hpipm", {"hpipm": ...})``).
    compile : bool
        Compile the QP's data function to C (cached); False evaluates it uncompiled.
    damping : float
        Added to the Hessian's torque entries (see :data:`DAMPING`).
    """

    def __init__(
        self,
        n: int,
        interval: float,
        cost: str,
        hpipm_options: dict[str, Any] | None = None,
        compile: bool = True,
        damping: float = 0.0,
    ) -> None:
        ca = casadi()
        self.n, self.interval, self.cost = n, interval, cost
        substeps = max(1, int(np.ceil(interval / 0.01 - 1e-12)))
        G = qp_data_function(n, interval, substeps, cost)
        self._slack_idx = np.concatenate([self.layout_of(n)["s_funnel"], self.layout_of(n)["s_beta"]])
        H_sp = G.sparsity_out("H")
        A_sp = G.sparsity_out("A")
        opts = {
            "N": n,
            "nx": [NX] * (n + 1),
            "nu": [NV] * n + [0],
            "ng": [NH] * n + [0],
            "hpipm": {"mode": "speed", "iter_max": 100, **(hpipm_options or {})},
            "inf": QP_INF,
            "error_on_fail": False,
            "print_time": False,
        }
        self.nw = (NX + NV) * n + NX
        self.qp = ca.conic("mpc_rti_qp", "hpipm", {"h": H_sp, "a": A_sp}, opts)
        # The same QP with the slacks fixed at 0 (hard constraints): 3-4 interior-point iterations instead of
        # about 10, and the same solution whenever it is feasible (the penalty is exact)
        keep = np.sort(np.concatenate([self.layout()["x"].ravel(), self.layout()["u"]]))
        self._keep = keep
        H_map = ca.DM(H_sp, np.arange(1.0, H_sp.nnz() + 1.0))[keep.tolist(), keep.tolist()]
        A_map = ca.DM(A_sp, np.arange(1.0, A_sp.nnz() + 1.0))[:, keep.tolist()]
        self._H_idx = np.asarray(H_map.nonzeros(), dtype=np.intp) - 1
        self._A_idx = np.asarray(A_map.nonzeros(), dtype=np.intp) - 1
        hard = {**opts, "nu": [1] * n + [0]}
        self.qp_hard = ca.conic("mpc_rti_qp_hard", "hpipm", {"h": H_map.sparsity(), "a": A_map.sparsity()}, hard)
        if compile:  # after the QP solvers, which check their options first
            self.G, self.build = compiled(G)
        else:
            self.G, self.build = G, "uncompiled"
        # Evaluation through CasADi's function buffers: numpy arrays in and out, no conversions
        self._G_buf, self._G_eval = self.G.buffer()
        self._in = {
            "w": np.zeros(self.nw),
            "Q": np.zeros((n, NQ)),
            "qN": np.zeros(NQN),
            "lin": np.zeros(NV),
            "lbh": np.zeros((n, NH)),
            "ubh": np.zeros((n, NH)),
        }
        self._views = []
        for i, key in enumerate(("w", "Q", "qN", "lin", "lbh", "ubh")):
            self._views.append(memoryview(self._in[key]))  # type: ignore[arg-type]  # ndarray has the buffer protocol
            self._G_buf.set_arg(i, self._views[-1])
        self._qp_data = [np.zeros(self.G.nnz_out(i)) for i in range(self.G.n_out())]
        for i, arr in enumerate(self._qp_data):
            self._views.append(memoryview(arr))  # type: ignore[arg-type]  # ndarray has the buffer protocol
            self._G_buf.set_res(i, self._views[-1])
        self.soft_solves = 0
        self._bufs: dict[int, tuple[Any, Any, dict[str, NDArray], list[memoryview]]] = {}
        diag = ca.DM(H_sp, np.arange(1.0, H_sp.nnz() + 1.0))
        u_idx = self.layout()["u"]
        self._Hu_idx = np.array([int(diag[int(i), int(i)]) - 1 for i in u_idx], dtype=np.intp)
        self.damping = float(damping)

    def _solve_qp(self, qp: Any, data: dict[str, NDArray]) -> tuple[NDArray, bool, str]:
        """One QP through the QP's function buffer: numpy arrays in and out, no conversions.

        The outputs are fresh arrays at every call: HPIPM through a buffer whose outputs stay the same
        returns its first solution again on later calls.
        """
        key = id(qp)
        if key not in self._bufs:
            buf, run = qp.buffer()
            inputs = {qp.name_in(i): np.zeros(qp.nnz_in(i)) for i in range(qp.n_in())}
            views = [memoryview(a) for a in inputs.values()]  # type: ignore[arg-type]  # ndarray has the buffer protocol
            for i, v in enumerate(views):
                if len(v):
                    buf.set_arg(i, v)
            self._bufs[key] = (buf, run, inputs, views)
        buf, run, inputs, views = self._bufs[key]
        for name, arr in data.items():
            inputs[name][:] = arr
        outs = [np.zeros(qp.nnz_out(i)) for i in range(qp.n_out())]
        out_views = [memoryview(a) for a in outs]  # type: ignore[arg-type]  # ndarray has the buffer protocol
        for i, v in enumerate(out_views):  # every output given (HPIPM writes them all)
            if len(v):
                buf.set_res(i, v)
        run()
        x = outs[0]
        st = buf.stats()
        ok = bool(st.get("success", False)) and bool(np.all(np.isfinite(x)))
        return x, ok, str(st.get("unified_return_status", st.get("return_status", "unknown")))

    def step(
        self, w: NDArray, Q: NDArray, qN: NDArray, lin: NDArray, lbh: NDArray, ubh: NDArray, lbw: NDArray, ubw: NDArray
    ) -> tuple[NDArray, bool, str]:
        """One SQP iteration from ``w``: (the step, whether HPIPM solved the QP, its status).

        ``Q`` is ``(n, NQ)`` (one row per stage), ``lbh`` and ``ubh`` ``(n, NH)``. The QP with the slacks at
        0 is tried first; if HPIPM cannot solve it (the hard constraints infeasible), the QP with the slacks.
        """
        inp = self._in
        inp["w"][:] = w
        inp["Q"][:] = Q
        inp["qN"][:] = qN
        inp["lin"][:] = lin
        inp["lbh"][:] = lbh
        inp["ubh"][:] = ubh
        self._G_eval()
        H, g, A, lba, uba = self._qp_data
        if self.damping:
            H[self._Hu_idx] += self.damping
        lbx, ubx = lbw - w, ubw - w
        k = self._keep
        if not np.any(w[self._slack_idx]):
            hard = {
                "h": H[self._H_idx],
                "g": g[k],
                "a": A[self._A_idx],
                "lba": lba,
                "uba": uba,
                "lbx": lbx[k],
                "ubx": ubx[k],
            }
            x, ok, st = self._solve_qp(self.qp_hard, hard)
            if ok:
                dw = np.zeros(self.nw)
                dw[k] = x
                return dw, True, st
        self.soft_solves += 1
        return self._solve_qp(self.qp, {"h": H, "g": g, "a": A, "lba": lba, "uba": uba, "lbx": lbx, "ubx": ubx})

    def layout(self) -> dict[str, NDArray]:
        """Index arrays into ``w``: ``x`` (n+1, 4), ``u`` (n,), ``s_funnel`` (n,), ``s_beta`` (n,)."""
        return self.layout_of(self.n)

    @staticmethod
    def layout_of(n: int) -> dict[str, NDArray]:
        """:meth:`layout` for ``n`` intervals."""
        nz = NX + NV
        base = nz * np.arange(n)
        x = np.vstack([base[:, None] + np.arange(NX), nz * n + np.arange(NX)[None]])
        return {"x": x, "u": base + NX, "s_funnel": base + NX + 1, "s_beta": base + NX + 2}
