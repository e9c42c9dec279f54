"""The fixed part of the real linear system behind `simulator.physics.power_flow.voltage_sensitivities`, built
once per feeder object (and dropped with it)."""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from simulator.physics.feeders import Feeder

__all__ = ["DENSE_SENSITIVITY_UNKNOWNS", "DerivativeSystem", "derivative_system"]

DENSE_SENSITIVITY_UNKNOWNS = 128
"""`power_flow.voltage_sensitivities` solves its real system (2 unknowns per non-slack bus) dense up to this size."""


@dataclass(frozen=True)
class DerivativeSystem:
    """The fixed part of `power_flow.voltage_sensitivities`' real system [[diag(c_r) - G, B + diag(c_i)],
    [diag(c_i) - B, -G - diag(c_r)]] (Y_dd = G + jB; only the diagonal blocks change with the operating point):
    Y_dd's entries in coordinates, and the matrix dense where that is faster to solve."""

    k: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    data: np.ndarray
    """The Y_dd blocks' entries (-G, B, -B, -G), the first 4 nnz of ``rows`` and ``cols``."""
    dense: np.ndarray | None
    """The whole fixed part dense (None: solved sparse). A small system is solved dense: LAPACK's LU of 66 unknowns
    (34 buses) takes 0.26 ms a point with the power flow, against 0.37 for building the sparse matrix and SuperLU's
    factorisation; at 123 buses the sparse path is twice as fast. The same numbers to rounding (1e-14 relative)."""


_DERIVATIVE_SYSTEMS: weakref.WeakKeyDictionary[Feeder, DerivativeSystem] = weakref.WeakKeyDictionary()


def derivative_system(feeder: Feeder) -> DerivativeSystem:
    """The feeder's system, built at its first use."""
    found = _DERIVATIVE_SYSTEMS.get(feeder)
    if found is not None:
        return found
    y_dd = sparse.coo_matrix(feeder.admittance_matrix[1:, 1:])
    g, b, row, col = y_dd.data.real, y_dd.data.imag, y_dd.row, y_dd.col
    m = feeder.n_buses - 1
    k = np.arange(m)
    rows = np.concatenate([row, row, row + m, row + m, k, k, k + m, k + m])
    cols = np.concatenate([col, col + m, col, col + m, k, k + m, k, k + m])
    data = np.concatenate([-g, b, -b, -g])
    dense = None
    if 2 * m <= DENSE_SENSITIVITY_UNKNOWNS:
        dense = np.zeros((2 * m, 2 * m))
        np.add.at(dense, (rows[: data.size], cols[: data.size]), data)
    found = _DERIVATIVE_SYSTEMS[feeder] = DerivativeSystem(k, rows, cols, data, dense)
    return found
