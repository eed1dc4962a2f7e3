"""Real-time iteration (RTI) for the MPCs: one Gauss-Newton SQP step per control step, condensed.

Each control step linearises the discrete model x+ = f(x, u) along the previous solution shifted
by one control period (the linearisation point (x_bar, u_bar)), eliminates the states (condensing)
and solves one dense QP in the inputs only, with box constraints on them:

    dx_{k+1} = A_k dx_k + B_k du_k + d_k,      d_k = f(x_bar_k, u_bar_k) - x_bar_{k+1}
    dX = G dU + h                                (G: [N+1, nx, N nu], h: [N+1, nx])
    min_dU  1/2 dU' (G' W G + R) dU + (G' grad_x + grad_u)' dU   s.t.  lb <= u_bar + dU <= ub

The stage cost is quadratic in (x, u) given the linearisation (the tracking cost exactly; the
contouring cost with its path linearised at the predicted progress), so Gauss-Newton is exact and
one QP per step is the whole solve. The QP (N nu variables: 80 for 20 nodes x 4 inputs) goes to one
of CasADi's dense-capable QP solvers (``daqp`` by default; ``qpoases``, ``osqp``, ``qrqp``,
``hpipm`` for comparison, see BENCHMARKS.md "Optimal control").

The linearisation function (one node's f, df/dx, df/du, mapped over the horizon) is an SX function
evaluated by CasADi's virtual machine, or compiled to C once with gcc and cached on disk
(``jit_dir``), keyed by a hash of its generated code.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from controllers.oc.inplace import InPlace

StateCost = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
InputCost = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

QP_SOLVERS = ("daqp", "qpoases", "osqp", "qrqp", "hpipm", "proxqp")


def _qp_options(name: str) -> dict:
    if name == "qpoases":
        return {"printLevel": "none", "sparse": False, "error_on_fail": False}
    if name == "osqp":
        return {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False}, "error_on_fail": False}
    if name == "qrqp":
        return {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}
    if name == "proxqp":
        return {"error_on_fail": False}
    return {"error_on_fail": False}


def compiled(fn: ca.Function, jit_dir: str | Path | None) -> ca.Function:
    """``fn`` compiled to a shared library with gcc (-O2) under ``jit_dir`` (reused when its C code,
    hence its hash, is unchanged), or ``fn`` itself when ``jit_dir`` is None."""
    if jit_dir is None:
        return fn
    jit_dir = Path(jit_dir)
    jit_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=jit_dir) as tmp:
        c_file = Path(tmp) / f"{fn.name()}.c"
        gen = ca.CodeGenerator(c_file.name, {"with_header": False})
        gen.add(fn)
        gen.generate(f"{tmp}/")  # into the temporary folder (a prefix; no chdir of the process)
        code = c_file.read_bytes()
        key = hashlib.sha256(code + ca.__version__.encode()).hexdigest()[:16]
        lib = jit_dir / f"{fn.name()}-{key}.so"
        if not lib.is_file():
            part = jit_dir / f".{lib.name}.{os.getpid()}.part"
            status = os.system(f"gcc -O2 -fPIC -shared -o '{part}' '{c_file}' -lm")
            if status != 0 or not part.is_file():
                raise RuntimeError(f"gcc failed ({status}) compiling {c_file.name} for {fn.name()}")
            os.replace(part, lib)
    return ca.external(fn.name(), str(lib))


@dataclass
class QPResult:
    du: np.ndarray  # [N, nu]
    dx: np.ndarray  # [N+1, nx] the linear prediction of the state change
    x_bar: np.ndarray  # [N+1, nx] the rollout of the inputs it linearised around
    status: str  # "optimal" or the optimality condition it fails (kkt_check)
    ok: bool


class CondensedRTI:
    """One horizon's linearisation, condensing and QP for a discrete model ``step(x, u) -> x+``
    (a CasADi SX function of one node; the node duration baked in)."""

    def __init__(self, step: ca.Function, nx: int, nu: int, horizon_nodes: int, *, qp_solver: str = "daqp",
                 jit_dir: str | Path | None = None) -> None:
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"unknown QP solver {qp_solver!r}; choose one of {', '.join(QP_SOLVERS)}")
        self.nx, self.nu, self.n = nx, nu, horizon_nodes
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", nu)
        x_next = step(x, u)
        node = ca.Function(f"{step.name()}_lin", [x, u],
                           [x_next, ca.densify(ca.jacobian(x_next, x)), ca.densify(ca.jacobian(x_next, u))])
        node = compiled(node, jit_dir)
        # single shooting: the inputs rolled out from x0 through the nonlinear model, with each node's
        # Jacobians on the way (mapaccum: x_next feeds the next node; A and B are mapped outputs),
        # evaluated in place (no DM conversions: they cost as much as the compiled rollout)
        self.rollout = InPlace(node.mapaccum("rti_rollout", horizon_nodes, 1))
        nv = nu * horizon_nodes
        h = ca.Sparsity.dense(nv, nv)
        self.qp_solver = qp_solver
        self.qp = ca.conic("rti_qp", qp_solver, {"h": h, "a": ca.Sparsity(0, nv)}, _qp_options(qp_solver))
        # in place: converting an 80 x 80 Hessian to a DM costs 0.5 ms, more than daqp's solve (0.3 ms);
        # an in-place evaluation has no solver statistics, so the solution is accepted by its own
        # optimality conditions (kkt_check), the same test for every QP solver
        self._qp = InPlace(self.qp)

    def linearised(self, x0: np.ndarray, u_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x_bar [N+1, nx] (u_bar rolled out from x0), A [N, nx, nx], B [N, nx, nu] along it."""
        n, nx, nu = self.n, self.nx, self.nu
        # column-major results as their transposes (controllers.oc.inplace): xs [n, nx]; the mapped
        # Jacobians side by side, [nx, n nx] -> [n, nx (column), nx (row)], i.e. each A_k transposed
        xs, a_t, b_t = self.rollout(x0, u_bar)
        x_bar = np.vstack((x0[None, :], xs))
        a = a_t.reshape(n, nx, nx).transpose(0, 2, 1).copy()
        b = b_t.reshape(n, nu, nx).transpose(0, 2, 1).copy()
        return x_bar, a, b

    def condense(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """G [N+1, nx, N nu] such that dX = G dU (the rollout starts at x0: dx_0 = 0, no gaps)."""
        n, nx, nu = self.n, self.nx, self.nu
        g = np.zeros((n + 1, nx, n * nu))
        for k in range(n):
            g[k + 1, :, : k * nu] = a[k] @ g[k, :, : k * nu]
            g[k + 1, :, k * nu : (k + 1) * nu] = b[k]
        return g

    def solve(self, x0: np.ndarray, u_bar: np.ndarray, state_cost: StateCost, input_cost: InputCost,
              u_lo: np.ndarray, u_hi: np.ndarray) -> QPResult:
        """One RTI step from ``x0`` around the inputs ``u_bar`` [N, nu].

        ``state_cost(x_bar)`` -> (W [N+1, nx, nx], grad [N+1, nx]): the cost's Hessian (1/2 x' W x
        form) and gradient in each node's state at the rolled-out states x_bar [N+1, nx]; a diagonal
        Hessian may come as its diagonals, W [N+1, nx];
        ``input_cost(u_bar)`` -> (H [N nu, N nu], grad [N nu]): its derivatives in the inputs;
        bounds per node [nu] or [N, nu]. ``QPResult.dx`` is the linear prediction of the state change
        relative to ``QPResult.x_bar``.
        """
        n, nu = self.n, self.nu
        x_bar, a, b = self.linearised(x0, u_bar)
        g = self.condense(a, b)
        nv = n * nu
        state_weight, state_grad = state_cost(x_bar)
        input_hessian, input_grad = input_cost(u_bar)
        g_flat = g.reshape(-1, nv)  # [(N+1) nx, N nu]
        if state_weight.ndim == 2:  # diagonal per node
            wg = (state_weight[:, :, None] * g).reshape(-1, nv)
        else:
            wg = np.matmul(state_weight, g).reshape(-1, nv)
        hess = g_flat.T @ wg + input_hessian
        grad = g_flat.T @ state_grad.ravel() + input_grad
        hess = 0.5 * (hess + hess.T)
        lo = (np.broadcast_to(u_lo, (n, nu)) - u_bar).ravel()
        hi = (np.broadcast_to(u_hi, (n, nu)) - u_bar).ravel()
        x, _, _, lam_x = self._qp(h=hess, g=grad, lbx=lo, ubx=hi)  # (symmetric: its transpose is itself)
        du, lam = x.ravel().copy(), lam_x.ravel()
        status = kkt_check(hess, grad, du, lam, lo, hi)
        ok = status == "optimal"
        du = np.clip(du, lo, hi) if ok else np.zeros_like(du)
        dx = (g_flat @ du).reshape(x_bar.shape)
        return QPResult(du.reshape(n, nu), dx, x_bar, status, ok)


def kkt_check(hess: np.ndarray, grad: np.ndarray, x: np.ndarray, lam_x: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              *, rtol: float = 1e-4) -> str:
    """``"optimal"`` when ``x`` with the bound multipliers ``lam_x`` (CasADi's sign: > 0 at an upper
    bound, < 0 at a lower one) solves min 1/2 x'Hx + g'x s.t. lo <= x <= hi to ``rtol`` of the
    problem's scale; otherwise which condition fails. Every QP solver is judged by it (an in-place
    call has no solver status)."""
    if not (np.isfinite(x).all() and np.isfinite(lam_x).all()):
        return "not finite"
    scale = 1.0 + max(float(np.abs(grad).max()), float(np.abs(hess).max()) * max(1.0, float(np.abs(x).max())))
    residual = float(np.abs(hess @ x + grad + lam_x).max())
    if residual > rtol * scale:
        return f"stationarity residual {residual:.3g} (scale {scale:.3g})"
    width = np.maximum(hi - lo, 1e-12)
    slack = 1e-6 * (1.0 + width)
    if (x < lo - slack).any() or (x > hi + slack).any():
        return "outside its bounds"
    # complementarity: a multiplier only where its bound is active (to the solution's accuracy)
    loose = np.abs(lam_x) > rtol * scale
    if (loose & (lam_x > 0) & (x < hi - 1e-3 * width)).any() or (loose & (lam_x < 0) & (x > lo + 1e-3 * width)).any():
        return "multiplier on an inactive bound"
    return "optimal"


def iterate(rti: CondensedRTI, x0: np.ndarray, u_bar: np.ndarray, state_cost: StateCost, input_cost: InputCost,
            u_lo: np.ndarray, u_hi: np.ndarray, iterations: int) -> tuple[bool, np.ndarray, np.ndarray | None, int, str]:
    """``iterations`` SQP steps from ``x0`` around ``u_bar``: (ok, inputs, predicted states, SQP
    steps taken, the last QP status); stops at the first failed QP."""
    ok, steps, status, x_bar = True, 0, "", None
    for _ in range(iterations):
        u_bar = np.clip(u_bar, u_lo, u_hi)
        result = rti.solve(x0, u_bar, state_cost, input_cost, u_lo, u_hi)
        steps += 1
        ok, status = result.ok, result.status
        if not ok:
            break
        u_bar, x_bar = u_bar + result.du, result.x_bar + result.dx
    return ok and bool(np.isfinite(u_bar).all()), u_bar, x_bar, steps, status


def shift(values: np.ndarray, fraction: float) -> np.ndarray:
    """``values`` [M, ...] sampled at node times, resampled ``fraction`` of a node later (the last
    one extrapolated linearly)."""
    ahead = np.concatenate((values[1:], 2 * values[-1:] - values[-2:-1]))
    return (1 - fraction) * values + fraction * ahead
