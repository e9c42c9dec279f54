"""Batched, differentiable fixed-point power flow (Z-bus / current injection), eq. (3)-(6) of the paper.

With Y_dd, Y_ds the slack-reduced blocks of the bus admittance matrix, L = -Y_dd^-1 and Z = L Y_ds v_slack
(the no-load voltage; v_slack is the feeder's ``slack_vm_pu``), the non-slack voltages solve
v = Z + L conj(s / v), s in p.u., load convention. The iteration starts flat (v = 1) and is contractive for loads
well below the feeder's loadability limit. Branch currents and loadings follow from the voltages
(`simulator.physics.branches`).

Two kernels run the same iteration on the same precomputed matrices:

- a NumPy kernel for calls that need no gradient (simulation, evaluation, the online agent): each scenario stops
  as soon as its own update is below ``tol`` and leaves the batch, so one slow scenario does not make the
  converged ones iterate;
- a torch kernel, used when an input requires grad (or lives off the CPU): autograd differentiates through the
  unrolled iterations; the batch iterates until its slowest scenario has converged.

``iterations=K`` runs exactly K updates with no per-step convergence test (no host synchronisation), the mode
used inside training rollouts; ``converged`` then reports whether the K-th update was below ``tol``. Its accuracy
against the converged solution is measured by ``python -m benchmarks.power_flow_fixed_iterations`` and given in
docs/benchmarks.md.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from scipy import sparse
from scipy.sparse.linalg import splu

from simulator.physics import runtime
from simulator.physics.feeders import Feeder
from simulator.physics.sensitivity_system import derivative_system

__all__ = [
    "PowerFlow",
    "PowerFlowError",
    "PowerFlowResult",
    "complex_voltage_sensitivities",
    "solve",
    "solver",
    "voltage_sensitivities",
]

ArrayLike = torch.Tensor | np.ndarray
# Scenarios per NumPy kernel call: keeps the work arrays in cache (larger batches ran ~2x slower per solve).
_NUMPY_CHUNK_ROWS = 1024
# Below this many scenarios per worker thread, handing work to another thread costs more than it saves.
_MIN_ROWS_PER_WORKER = 128


class PowerFlowError(RuntimeError):
    """Raised by `PowerFlowResult.raise_if_not_converged` when some scenario did not converge."""


@dataclass(frozen=True)
class PowerFlowResult:
    """Voltages of a batch of scenarios; slack bus first, node-table order."""

    v_pu: torch.Tensor
    """Complex bus voltages in p.u., [batch, n_buses]."""
    vm_pu: torch.Tensor
    """Voltage magnitudes in p.u., [batch, n_buses] (differentiable when the inputs require grad)."""
    iterations: torch.Tensor
    """Fixed-point updates each scenario used, int64 [batch]."""
    converged: torch.Tensor
    """Whether each scenario's last update was below the tolerance, bool [batch]."""

    @property
    def all_converged(self) -> bool:
        """Whether every scenario converged."""
        return bool(self.converged.all())

    def raise_if_not_converged(self) -> PowerFlowResult:
        """Return self, or raise `PowerFlowError` naming the scenarios that did not converge."""
        if not self.all_converged:
            bad = torch.nonzero(~self.converged).flatten().tolist()
            shown = ", ".join(str(i) for i in bad[:10]) + (" ..." if len(bad) > 10 else "")
            raise PowerFlowError(
                f"power flow did not converge for {len(bad)} of {self.converged.numel()} scenario(s): {shown} "
                "(load beyond the feeder's loadability limit, or non-finite input)"
            )
        return self


class PowerFlow:
    """The fixed-point solver of one feeder, with its reduced matrices precomputed once."""

    def __init__(self, feeder: Feeder) -> None:
        ybus = feeder.admittance_matrix
        reduced = -np.linalg.inv(ybus[1:, 1:])
        self.feeder = feeder
        self.n_buses = feeder.n_buses
        self._s_base_kva = feeder.s_base_kva
        self._l_transposed = np.ascontiguousarray(reduced.T)
        self._slack_vm_pu = float(feeder.slack_vm_pu)
        self._no_load_voltage = (reduced @ ybus[1:, 0]) * self._slack_vm_pu
        # [L^T; Z^T]: a trailing column of ones in the iterate adds Z inside the matrix product.
        augmented = np.vstack([self._l_transposed, self._no_load_voltage[None, :]])
        self._numpy_constants = {
            dtype: (augmented.conj().astype(dtype), augmented.astype(dtype)) for dtype in (np.complex64, np.complex128)
        }
        self._torch_constants: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, torch.Tensor]] = {}

    @property
    def no_load_voltage(self) -> np.ndarray:
        """Z: the non-slack voltages with no load, complex [n_buses - 1]."""
        return self._no_load_voltage

    @property
    def reduced_impedance(self) -> np.ndarray:
        """L = -Y_dd^-1 in p.u., complex [n_buses - 1, n_buses - 1]."""
        return self._l_transposed.T

    def solve(
        self,
        p_kw: ArrayLike,
        q_kvar: ArrayLike,
        *,
        tol: float = 1e-10,
        max_iter: int = 100,
        iterations: int | None = None,
        initial_v_pu: ArrayLike | None = None,
    ) -> PowerFlowResult:
        """Solve a batch of scenarios; see `simulator.physics.power_flow.solve`."""
        p, q = _as_tensor(p_kw, "p_kw"), _as_tensor(q_kvar, "q_kvar")
        if p.shape != q.shape or p.dim() != 2 or p.shape[1] != self.n_buses:
            raise ValueError(
                f"p_kw and q_kvar must both have shape [batch, {self.n_buses}] for feeder {self.feeder.name!r}; "
                f"got {tuple(p.shape)} and {tuple(q.shape)}"
            )
        if p.dtype != q.dtype:
            q = q.to(p.dtype)
        if iterations is not None and iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {max_iter}")
        # A tolerance below the dtype's resolution could never be met; float32 training uses >= 8 eps.
        tol = max(tol, 8 * torch.finfo(p.dtype).eps)
        start = None
        if initial_v_pu is not None:
            start = torch.as_tensor(initial_v_pu).detach()
            if start.shape != p.shape or not start.is_complex():
                raise ValueError(f"initial_v_pu must be complex with shape {tuple(p.shape)}")
        needs_grad = torch.is_grad_enabled() and (p.requires_grad or q.requires_grad)
        if needs_grad or p.device.type != "cpu":
            return self._solve_torch(p, q, tol=tol, max_iter=max_iter, iterations=iterations, start=start)
        return self._solve_numpy(p, q, tol=tol, max_iter=max_iter, iterations=iterations, start=start)

    def _solve_numpy(
        self,
        p: torch.Tensor,
        q: torch.Tensor,
        *,
        tol: float,
        max_iter: int,
        iterations: int | None,
        start: torch.Tensor | None,
    ) -> PowerFlowResult:
        complex_dtype = np.complex64 if p.dtype == torch.float32 else np.complex128
        s = np.empty((p.shape[0], self.n_buses - 1), dtype=complex_dtype)
        s.real = p[:, 1:].numpy()
        s.imag = q[:, 1:].numpy()
        s /= self._s_base_kva
        v_start = None if start is None else start[:, 1:].numpy().astype(complex_dtype)
        batch = s.shape[0]
        v_full = np.empty((batch, self.n_buses), dtype=complex_dtype)
        v_full[:, 0] = self._slack_vm_pu
        used = np.empty(batch, dtype=np.int64)
        converged = np.empty(batch, dtype=bool)
        workers = runtime.power_flow_workers()
        chunk = min(_NUMPY_CHUNK_ROWS, max(_MIN_ROWS_PER_WORKER, -(-batch // workers)))
        chunks = [slice(start, start + chunk) for start in range(0, batch, chunk)]

        def run(rows: slice) -> None:
            v_full[rows, 1:], used[rows], converged[rows] = _fixed_point_numpy(
                s[rows],
                None if v_start is None else v_start[rows],
                self._numpy_constants[complex_dtype],
                tol=tol,
                limit=iterations or max_iter,
                fixed=iterations is not None,
            )

        if len(chunks) > 1 and workers > 1:
            # NumPy releases the GIL in the ufunc loops and BLAS calls that dominate, so threads scale.
            list(runtime.worker_pool().map(run, chunks))
        else:
            for rows in chunks:
                run(rows)
        return PowerFlowResult(
            v_pu=torch.from_numpy(v_full),
            vm_pu=torch.from_numpy(np.abs(v_full)),
            iterations=torch.from_numpy(used),
            converged=torch.from_numpy(converged),
        )

    def _constants(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        key = (dtype, device)
        if key not in self._torch_constants:
            complex_dtype = torch.complex64 if dtype == torch.float32 else torch.complex128
            self._torch_constants[key] = (
                torch.as_tensor(self._l_transposed, dtype=complex_dtype, device=device),
                torch.as_tensor(self._no_load_voltage, dtype=complex_dtype, device=device),
            )
        return self._torch_constants[key]

    def _solve_torch(
        self,
        p: torch.Tensor,
        q: torch.Tensor,
        *,
        tol: float,
        max_iter: int,
        iterations: int | None,
        start: torch.Tensor | None,
    ) -> PowerFlowResult:
        l_t, z = self._constants(p.dtype, p.device)
        s = torch.complex(p[:, 1:], q[:, 1:]) / self._s_base_kva
        batch = s.shape[0]
        v = torch.ones_like(s) if start is None else start[:, 1:].to(device=s.device, dtype=s.dtype)
        limit = iterations if iterations is not None else max_iter
        first_converged = torch.full((batch,), limit, dtype=torch.int64, device=p.device)
        step = torch.full((batch,), float("inf"), dtype=p.dtype, device=p.device)
        for k in range(1, limit + 1):
            v_new = torch.conj(s / v) @ l_t + z
            if iterations is None or k == limit:
                step = torch.view_as_real(v_new - v).detach().abs().amax(dim=(1, 2))
            v = v_new
            if iterations is None:
                done = step < tol
                first_converged = torch.where(done & (first_converged == limit), k, first_converged)
                if bool(done.all()):
                    break
        converged = step < tol
        slack = torch.full((batch, 1), self._slack_vm_pu, dtype=v.dtype, device=v.device)
        v_full = torch.cat([slack, v], dim=1)
        used = first_converged if iterations is None else torch.full_like(first_converged, limit)
        return PowerFlowResult(v_pu=v_full, vm_pu=v_full.abs(), iterations=used, converged=converged)


_SOLVERS: weakref.WeakKeyDictionary[Feeder, PowerFlow] = weakref.WeakKeyDictionary()


def solver(feeder: Feeder) -> PowerFlow:
    """The feeder's solver, built once per feeder object (its reduced matrices cost an inversion) and dropped
    with the feeder."""
    found = _SOLVERS.get(feeder)
    if found is None:
        found = _SOLVERS[feeder] = PowerFlow(feeder)
    return found


def solve(
    feeder: Feeder,
    p_kw: ArrayLike,
    q_kvar: ArrayLike,
    *,
    tol: float = 1e-10,
    max_iter: int = 100,
    iterations: int | None = None,
    initial_v_pu: ArrayLike | None = None,
) -> PowerFlowResult:
    """Solve the power flow of a batch of load scenarios on ``feeder``.

    Args:
        feeder: the network (`simulator.physics.feeders.load` or `from_csv`).
        p_kw: net active load per bus in kW, shape [batch, n_buses], node-table order, slack first (its entry is
            ignored); load convention, so PV export is negative. float64 by default, float32 allowed (the
            tolerance is then floored at 8 machine epsilons).
        q_kvar: net reactive load per bus in kvar, same shape, order and dtype as ``p_kw``.
        tol: convergence threshold on the largest change of a real or imaginary voltage part in one update [p.u.].
        max_iter: update limit per scenario; scenarios that reach it unconverged have ``converged = False``.
        iterations: run exactly this many updates, with no convergence test per step (training rollouts).
        initial_v_pu: complex start [batch, n_buses] instead of the flat start, e.g. the previous time step's
            solution (never differentiated through).

    Gradients of any function of ``v_pu``/``vm_pu`` flow to ``p_kw``/``q_kvar`` by autograd when they require grad.

    Returns:
        A `PowerFlowResult` of torch tensors, whatever the input type (NumPy arrays and lists included), so that
        one result type serves training and evaluation: ``result.vm_pu.numpy()`` gives a NumPy array (add
        ``.detach()`` when the inputs required grad).
    """
    return solver(feeder).solve(
        p_kw, q_kvar, tol=tol, max_iter=max_iter, iterations=iterations, initial_v_pu=initial_v_pu
    )


def _fixed_point_numpy(
    s: np.ndarray,
    v_start: np.ndarray | None,
    matrices: tuple[np.ndarray, np.ndarray],
    *,
    tol: float,
    limit: int,
    fixed: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Iterate v <- [conj(s / v), 1] @ [L^T; Z^T] from ``v_start`` (flat when None); scenarios leave the batch
    once converged.

    The iterate alternates between v and conj(v): from conj(v), conj(s / v) = conj(s) / conj(v) and the product
    with [L^T; Z^T] gives v; from v, s / v times conj([L^T; Z^T]) gives conj(v). No update needs a conjugation.
    ``matrices`` is (conj([L^T; Z^T]), [L^T; Z^T]), indexed by "the iterate holds conj(v)".
    Returns the non-slack voltages [batch, n], the updates each scenario used and its convergence flag.
    """
    batch, n = s.shape
    real_dtype = np.float32 if s.dtype == np.complex64 else np.float64
    numerators = [s, s.conj()]
    v_out = np.empty_like(s)
    used = np.full(batch, limit, dtype=np.int64)
    converged = np.zeros(batch, dtype=bool)
    active = np.arange(batch)
    # Preallocated work arrays: fresh temporaries of this size cost page faults on every iteration.
    x = np.ones_like(s) if v_start is None else v_start.copy()
    x_new = np.empty_like(s)
    currents = np.ones((batch, n + 1), dtype=s.dtype)
    delta = np.empty_like(s)
    step = np.empty((batch, 2 * n), dtype=real_dtype)
    holds_conj = False
    # A check costs about as much as an update, so after two checks the next one is scheduled where the
    # geometric contraction seen so far predicts that the fastest remaining scenario converges.
    next_check, last_check, last_lead = 1, 0, np.inf
    for k in range(1, limit + 1):
        m = active.size
        np.divide(numerators[holds_conj], x[:m], out=currents[:m, :n])
        np.matmul(currents[:m], matrices[holds_conj], out=x_new[:m])
        holds_conj = not holds_conj
        x, x_new = x_new, x
        if k < (limit if fixed else min(next_check, limit)):
            continue
        np.conjugate(x_new[:m], out=delta[:m])
        np.subtract(x[:m], delta[:m], out=delta[:m])
        np.abs(delta[:m].view(real_dtype), out=step[:m])
        largest = step[:m].max(axis=1)
        lead = float(largest.min())
        next_check = k + _checks_ahead(lead, last_lead, k - last_check, tol)
        last_check, last_lead = k, lead
        if not fixed and lead >= tol:
            continue  # nothing finished; NaN compares False and takes the path below
        done = largest < tol
        finished = np.ones_like(done) if fixed else done | ~np.isfinite(largest)
        rows = active[finished]
        v_out[rows] = x[:m][finished].conj() if holds_conj else x[:m][finished]
        used[rows] = k
        converged[rows] = done[finished]
        keep = np.flatnonzero(~finished)
        active = active[keep]
        numerators = [numerators[0][keep], numerators[1][keep]]
        x[: keep.size] = x[keep]
        if keep.size == 0:
            break
        last_lead = float(largest[keep].min())
    v_out[active] = x[: active.size].conj() if holds_conj else x[: active.size]
    return v_out, used, converged


def _checks_ahead(step: float, last_step: float, gap: int, tol: float) -> int:
    """Updates until the next convergence check, from the contraction seen since the last check."""
    if not (0 < step < last_step < np.inf):
        return 1
    rate = (step / last_step) ** (1.0 / gap)
    return max(1, min(8, int(np.ceil(np.log(tol / step) / np.log(rate)))))


def _as_tensor(values: ArrayLike, name: str) -> torch.Tensor:
    if isinstance(values, np.ndarray) and not values.flags.writeable:
        values = values.copy()  # torch cannot share read-only memory (the feeder's arrays are read-only)
    tensor = torch.as_tensor(values)
    if tensor.is_complex() or tensor.dtype == torch.bool:
        raise TypeError(f"{name} must be real (float32 or float64), got {tensor.dtype}")
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.float64)
    if tensor.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name} must be float32 or float64, got {tensor.dtype}")
    return tensor


def voltage_sensitivities(
    feeder: Feeder, p_kw: np.ndarray, q_kvar: np.ndarray, *, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """|V| [batch, n_buses] and d|V_n|/dp_b [batch, n_buses, n_buses] (p.u. per kW of load at bus b) at the
    solved operating points of a batch (shapes as `solve`); rows and columns of the slack are zero.

    Implicit differentiation of the fixed point v = Z + L conj(s / v) at its solution. Multiplied by
    L^-1 = -Y_dd, a change dp_b gives -Y_dd dv + diag(c) conj(dv) = e_b / (S_base conj(v_b)), with
    c = conj(s) / conj(v)^2: one sparse real system (Y_dd has the feeder's tree pattern) per operating point, all
    buses' columns at once; d|V| = Re(conj(v) dv) / |v|. Autograd through the iterations gives the same numbers
    with one backward pass per bus, an order of magnitude slower on the 123-bus feeder.
    """
    result, v, parts = _voltage_derivatives(feeder, p_kw, q_kvar, tol=tol)
    m = v.shape[1]
    jacobian = np.zeros((v.shape[0], feeder.n_buses, feeder.n_buses))
    for t, solution in parts:
        dvm = v[t].real[:, None] * solution[:m] + v[t].imag[:, None] * solution[m:]
        jacobian[t, 1:, 1:] = dvm / np.abs(v[t])[:, None]
    return result.vm_pu.numpy(), jacobian


def complex_voltage_sensitivities(
    feeder: Feeder, p_kw: np.ndarray, q_kvar: np.ndarray, *, tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """The complex voltages V [batch, n_buses] and dV_n/dp_b [batch, n_buses, n_buses] (complex p.u. per kW of load
    at bus b; the slack's rows and columns zero), from the system of `voltage_sensitivities` (what branch current
    sensitivities are made of, `simulator.physics.branches.loading_sensitivities`)."""
    result, v, parts = _voltage_derivatives(feeder, p_kw, q_kvar, tol=tol)
    m = v.shape[1]
    dv = np.zeros((v.shape[0], feeder.n_buses, feeder.n_buses), dtype=np.complex128)
    for t, solution in parts:
        dv[t, 1:, 1:] = solution[:m] + 1j * solution[m:]
    return result.v_pu.numpy(), dv


def _voltage_derivatives(
    feeder: Feeder, p_kw: np.ndarray, q_kvar: np.ndarray, *, tol: float
) -> tuple[PowerFlowResult, np.ndarray, Iterator[tuple[int, np.ndarray]]]:
    """The solved batch, its non-slack voltages [batch, m] and, one operating point t at a time, (t, the solution
    [2m, m] of `voltage_sensitivities`' real system: rows :m are d Re(v) / dp_b, rows m: d Im(v) / dp_b)."""
    p_kw, q_kvar = np.asarray(p_kw, dtype=float), np.asarray(q_kvar, dtype=float)
    result = solver(feeder).solve(p_kw, q_kvar, tol=tol).raise_if_not_converged()
    v = result.v_pu.numpy()[:, 1:]
    s = (p_kw + 1j * q_kvar)[:, 1:] / feeder.s_base_kva
    c = np.conj(s) / np.conj(v) ** 2
    d = 1.0 / (feeder.s_base_kva * np.conj(v))
    m = v.shape[1]
    system = derivative_system(feeder)
    k = system.k

    def parts() -> Iterator[tuple[int, np.ndarray]]:  # one at a time: T solutions of [2m, m] at once are ~100 MB
        rhs = np.zeros((2 * m, m))
        for t in range(v.shape[0]):
            cr, ci = c[t].real, c[t].imag
            rhs[k, k], rhs[m + k, k] = d[t].real, d[t].imag
            if system.dense is not None:
                matrix = system.dense.copy()
                matrix[k, k] += cr
                matrix[k, k + m] += ci
                matrix[k + m, k] += ci
                matrix[k + m, k + m] -= cr
                yield t, np.linalg.solve(matrix, rhs)
                continue
            data = np.concatenate([system.data, cr, ci, ci, -cr])
            matrix_csc = sparse.csc_matrix((data, (system.rows, system.cols)), shape=(2 * m, 2 * m))
            yield t, splu(matrix_csc, permc_spec="MMD_AT_PLUS_A").solve(rhs)

    return result, v, parts()
