"""Branch currents and thermal loading from solved bus voltages, differentiable like the power flow.

With a branch's pi-section terms (`simulator.physics.feeders.Feeder`), the current it draws from its sending bus is
I_f = Y_ff V_f + Y_ft V_t and the one it draws from its receiving bus I_t = Y_tf V_f + Y_tt V_t (p.u.); in kA,
|I| times the bus's current base S_base / (sqrt(3) V_n). The loading is the larger of |I_f| / rating_f and
|I_t| / rating_t, in percent: for a line both ratings are its ``max_i_ka * df * parallel``, for a transformer its
rated currents ``sn_mva * df * parallel / (sqrt(3) vn_kv)`` on either side. These are pandapower's definitions of
``res_line.loading_percent`` and of ``res_trafo.loading_percent`` with ``trafo_loading="current"``, its default;
an unrated branch (the paper's feeders) is 0 % loaded.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import torch

from simulator.physics import power_flow
from simulator.physics.network import Feeder

__all__ = ["BranchFlows", "LoadingSensitivities", "branch_flows", "grid_sensitivities", "loading_sensitivities"]


@dataclass(frozen=True)
class BranchFlows:
    """Currents and loadings of a batch of operating points, branches in the feeder's order."""

    i_from_ka: torch.Tensor
    """Current magnitude at each branch's sending end [batch, n_branches], kA."""
    i_to_ka: torch.Tensor
    """Current magnitude at its receiving end [batch, n_branches], kA."""
    loading_percent: torch.Tensor
    """Thermal loading [batch, n_branches], % of the rating (0 where unrated)."""
    loading_ends_percent: torch.Tensor
    """The loading seen at each end [batch, 2 n_branches]: sending ends, then receiving ends (as
    `LoadingSensitivities`); ``loading_percent`` is the larger of a branch's two."""

    @property
    def worst_percent(self) -> torch.Tensor:
        """The most loaded branch's loading per operating point [batch], %."""
        return self.loading_percent.amax(dim=1)


@dataclass(frozen=True)
class _Terms:
    y_ff: np.ndarray
    y_ft: np.ndarray
    y_tf: np.ndarray
    y_tt: np.ndarray
    scale_from: np.ndarray
    """100 x current base / rating at the sending end (0 where unrated): |I_f| p.u. to percent."""
    scale_to: np.ndarray
    base_from_ka: np.ndarray
    base_to_ka: np.ndarray


_TERMS: weakref.WeakKeyDictionary[Feeder, _Terms] = weakref.WeakKeyDictionary()


def _terms(feeder: Feeder) -> _Terms:
    found = _TERMS.get(feeder)
    if found is None:
        assert feeder.rating_from_ka is not None and feeder.rating_to_ka is not None
        base = feeder.bus_current_base_ka()
        base_from, base_to = base[feeder.line_from], base[feeder.line_to]
        with np.errstate(divide="ignore"):
            scale_from = np.where(np.isfinite(feeder.rating_from_ka), 100.0 * base_from / feeder.rating_from_ka, 0.0)
            scale_to = np.where(np.isfinite(feeder.rating_to_ka), 100.0 * base_to / feeder.rating_to_ka, 0.0)
        found = _TERMS[feeder] = _Terms(*feeder.branch_terms, scale_from, scale_to, base_from, base_to)
    return found


def branch_flows(feeder: Feeder, v_pu: torch.Tensor | np.ndarray) -> BranchFlows:
    """Branch currents and loadings at the complex bus voltages ``v_pu`` [batch, n_buses] (a
    `simulator.physics.power_flow.PowerFlowResult`'s ``v_pu``); gradients flow to ``v_pu`` when it requires grad."""
    v = torch.as_tensor(v_pu)
    if not v.is_complex() or v.dim() != 2 or v.shape[1] != feeder.n_buses:
        raise ValueError(f"v_pu must be complex with shape [batch, {feeder.n_buses}], got {v.dtype} {tuple(v.shape)}")
    terms = _terms(feeder)
    real = torch.float32 if v.dtype == torch.complex64 else torch.float64

    def constant(values: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(values, dtype=v.dtype if np.iscomplexobj(values) else real, device=v.device)

    index_from = torch.as_tensor(np.array(feeder.line_from), device=v.device)  # a copy: the feeder's are read-only
    index_to = torch.as_tensor(np.array(feeder.line_to), device=v.device)
    v_from, v_to = v[:, index_from], v[:, index_to]
    i_from = (constant(terms.y_ff) * v_from + constant(terms.y_ft) * v_to).abs()
    i_to = (constant(terms.y_tf) * v_from + constant(terms.y_tt) * v_to).abs()
    loading_from, loading_to = i_from * constant(terms.scale_from), i_to * constant(terms.scale_to)
    return BranchFlows(
        i_from_ka=i_from * constant(terms.base_from_ka),
        i_to_ka=i_to * constant(terms.base_to_ka),
        loading_percent=torch.maximum(loading_from, loading_to),
        loading_ends_percent=torch.cat([loading_from, loading_to], dim=1),
    )


@dataclass(frozen=True)
class LoadingSensitivities:
    """Branch loadings at a batch of operating points and their derivatives by bus load, both ends stacked: row r
    < n_branches is branch r's sending end, row n_branches + r its receiving end (the loading is their max)."""

    loading_percent: np.ndarray
    """[batch, 2 n_branches] %, 0 at unrated ends."""
    d_loading_d_p: np.ndarray
    """d loading / d p_b [batch, 2 n_branches, n_buses], % per kW of load at bus b (0 for the slack)."""


def loading_sensitivities(feeder: Feeder, p_kw: np.ndarray, q_kvar: np.ndarray) -> LoadingSensitivities:
    """Loadings and their sensitivities to bus loads (shapes as `simulator.physics.power_flow.solve`), by the chain
    rule through `simulator.physics.power_flow.complex_voltage_sensitivities`: dI = Y_f dV, d|I| = Re(conj(I) dI)/|I|
    (0 where no current flows)."""
    return _loading_at(feeder, *power_flow.complex_voltage_sensitivities(feeder, p_kw, q_kvar))


def grid_sensitivities(
    feeder: Feeder, p_kw: np.ndarray, q_kvar: np.ndarray
) -> tuple[np.ndarray, np.ndarray, LoadingSensitivities | None]:
    """What the oracle, the MPC and the shield linearise, from one factorisation per operating point: |V|,
    d|V|/dp (as `simulator.physics.power_flow.voltage_sensitivities`) and, on a rated feeder, the loading
    sensitivities (None on an unrated one, which then costs what `voltage_sensitivities` alone does)."""
    if not feeder.rated:
        return (*power_flow.voltage_sensitivities(feeder, p_kw, q_kvar), None)
    v, dv = power_flow.complex_voltage_sensitivities(feeder, p_kw, q_kvar)
    vm = np.abs(v)
    # d|V| = Re(conj(v) dv) / |v|, the slack's row 0 (its dv is 0), as voltage_sensitivities forms it.
    jacobian = (v.real[:, :, None] * dv.real + v.imag[:, :, None] * dv.imag) / vm[:, :, None]
    return vm, jacobian, _loading_at(feeder, v, dv)


def _loading_at(feeder: Feeder, v: np.ndarray, dv: np.ndarray) -> LoadingSensitivities:
    """`loading_sensitivities` at complex voltages ``v`` [batch, n_buses] with their derivatives ``dv``."""
    terms = _terms(feeder)
    v_from, v_to = v[:, feeder.line_from], v[:, feeder.line_to]
    dv_from, dv_to = dv[:, feeder.line_from, :], dv[:, feeder.line_to, :]
    loadings, derivatives = [], []
    for y_own, y_other, own, other, d_own, d_other, scale in (
        (terms.y_ff, terms.y_ft, v_from, v_to, dv_from, dv_to, terms.scale_from),
        (terms.y_tt, terms.y_tf, v_to, v_from, dv_to, dv_from, terms.scale_to),
    ):
        current = y_own * own + y_other * other
        d_current = y_own[None, :, None] * d_own + y_other[None, :, None] * d_other
        magnitude = np.abs(current)
        with np.errstate(invalid="ignore", divide="ignore"):
            d_magnitude = np.where(magnitude[..., None] > 0, (current.conj()[..., None] * d_current).real
                                   / magnitude[..., None], 0.0)  # fmt: skip
        loadings.append(magnitude * scale)
        derivatives.append(d_magnitude * scale[None, :, None])
    return LoadingSensitivities(np.concatenate(loadings, axis=1), np.concatenate(derivatives, axis=1))
