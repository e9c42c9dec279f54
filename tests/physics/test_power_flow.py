"""The fixed-point power flow against pandapower Newton-Raphson and against finite differences."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.reference import build_net, solve_newton_raphson
from simulator.physics import feeders, power_flow

CASES = json.loads((Path(__file__).parent / "cases" / "power_flow.json").read_text())
TOLERANCE = CASES["tolerance_pu"]


def case_loads(feeder, case):
    p = feeder.pd_kw * case["load_scale"] - case["pv_kw_per_bus"]
    q = feeder.qd_kvar * case["load_scale"]
    p = p + case["extra_kw_per_bus"]
    p[0] = q[0] = 0.0
    return p[None, :], q[None, :]


def case_id(case):
    return f"{case['feeder']}-x{case['load_scale']}-ev{case['extra_kw_per_bus']}-pv{case['pv_kw_per_bus']}"


@pytest.fixture(scope="module")
def nets():
    return {name: (feeders.load(name), build_net(feeders.load(name))) for name in feeders.FEEDER_NAMES}


@pytest.mark.parametrize("case", CASES["cases"], ids=case_id)
@pytest.mark.parametrize("kernel", ["numpy", "autograd"])
def test_matches_pandapower(nets, case, kernel):
    feeder, net = nets[case["feeder"]]
    p, q = case_loads(feeder, case)
    expected = solve_newton_raphson(net, p, q)
    p_t = torch.tensor(p, requires_grad=kernel == "autograd")
    result = power_flow.solve(feeder, p_t, torch.tensor(q))
    assert result.all_converged
    assert result.v_pu.dtype == torch.complex128
    np.testing.assert_allclose(result.v_pu.detach().numpy(), expected, rtol=0, atol=TOLERANCE)
    np.testing.assert_allclose(result.vm_pu.detach().numpy(), np.abs(expected), rtol=0, atol=TOLERANCE)
    if case["pv_kw_per_bus"]:
        assert result.vm_pu.max() > 1.0, "PV export must raise voltages above the slack's"


@pytest.mark.parametrize("name", feeders.FEEDER_NAMES)
def test_random_batch_matches_pandapower(nets, name):
    feeder, net = nets[name]
    rng = np.random.default_rng(7)
    batch = 12
    scale = rng.uniform(0.0, 1.3, size=(batch, feeder.n_buses))
    pv = rng.uniform(0.0, 300.0, size=(batch, feeder.n_buses)) * (rng.random((batch, 1)) < 0.5)
    p, q = feeder.pd_kw * scale - pv, feeder.qd_kvar * scale
    result = power_flow.solve(feeder, p, q)
    assert result.all_converged
    np.testing.assert_allclose(result.v_pu.numpy(), solve_newton_raphson(net, p, q), rtol=0, atol=TOLERANCE)


def test_slack_entry_is_ignored():
    feeder = feeders.load("34bus")
    p, q = torch.tensor(feeder.pd_kw)[None], torch.tensor(feeder.qd_kvar)[None]
    p_slack, q_slack = p.clone(), q.clone()
    p_slack[0, 0], q_slack[0, 0] = 1e6, -1e6
    base = power_flow.solve(feeder, p, q).v_pu
    assert torch.equal(power_flow.solve(feeder, p_slack, q_slack).v_pu, base)


def test_float32_training_precision():
    feeder = feeders.load("34bus")
    p = torch.tensor(feeder.pd_kw, dtype=torch.float32)[None] * 1.25
    q = torch.tensor(feeder.qd_kvar, dtype=torch.float32)[None] * 1.25
    exact = power_flow.solve(feeder, p.double(), q.double()).vm_pu
    for requires_grad in (False, True):
        result = power_flow.solve(feeder, p.clone().requires_grad_(requires_grad), q)
        assert result.vm_pu.dtype == torch.float32
        assert result.all_converged
        assert (result.vm_pu.double() - exact).abs().max() < 1e-5


def test_fixed_iterations_mode():
    feeder = feeders.load("34bus")
    p, q = torch.tensor(feeder.pd_kw)[None], torch.tensor(feeder.qd_kvar)[None]
    exact = power_flow.solve(feeder, p, q, tol=1e-14).vm_pu
    for requires_grad in (False, True):
        p_in = p.clone().requires_grad_(requires_grad)
        few = power_flow.solve(feeder, p_in, q, iterations=3)
        assert few.iterations.tolist() == [3]
        assert not few.all_converged
        many = power_flow.solve(feeder, p_in, q, iterations=40)
        assert many.all_converged
        assert (many.vm_pu - exact).abs().max() < 1e-12
        assert (few.vm_pu - exact).abs().max() > 1e-6


def test_converged_scenarios_leave_the_batch_early():
    feeder = feeders.load("34bus")
    scale = torch.tensor([[0.1], [1.25]], dtype=torch.float64)
    p, q = torch.tensor(feeder.pd_kw) * scale, torch.tensor(feeder.qd_kvar) * scale
    result = power_flow.solve(feeder, p, q)
    light, heavy = result.iterations.tolist()
    assert light < heavy
    alone = power_flow.solve(feeder, p[:1], q[:1])
    assert alone.iterations.tolist() == [light]
    torch.testing.assert_close(alone.v_pu, result.v_pu[:1], rtol=0, atol=1e-14)


@pytest.mark.parametrize("kernel", ["numpy", "autograd"])
def test_absurd_load_is_flagged_not_returned_as_converged(kernel):
    feeder = feeders.load("34bus")
    scale = torch.tensor([[1.0], [30.0], [float("nan")]], dtype=torch.float64)
    p = (torch.tensor(feeder.pd_kw) * scale).requires_grad_(kernel == "autograd")
    q = torch.tensor(feeder.qd_kvar) * scale.nan_to_num(1.0)
    result = power_flow.solve(feeder, p, q, max_iter=60)
    assert result.converged.tolist() == [True, False, False]
    assert result.iterations[1] == 60
    with pytest.raises(power_flow.PowerFlowError, match="2 of 3 scenario"):
        result.raise_if_not_converged()


def test_shape_and_dtype_errors():
    feeder = feeders.load("34bus")
    with pytest.raises(ValueError, match=r"shape \[batch, 34\]"):
        power_flow.solve(feeder, np.zeros((2, 33)), np.zeros((2, 33)))
    with pytest.raises(ValueError, match=r"shape \[batch, 34\]"):
        power_flow.solve(feeder, np.zeros(34), np.zeros(34))
    with pytest.raises(TypeError, match="float32 or float64"):
        power_flow.solve(feeder, torch.zeros(1, 34, dtype=torch.complex64), torch.zeros(1, 34))


@pytest.mark.parametrize("iterations", [None, 40])
def test_gradients_match_finite_differences(iterations):
    feeder = feeders.load("34bus")
    rng = np.random.default_rng(3)
    p0 = torch.tensor(feeder.pd_kw * rng.uniform(0.5, 1.2, feeder.n_buses))[None]
    q0 = torch.tensor(feeder.qd_kvar * rng.uniform(0.5, 1.2, feeder.n_buses))[None]
    weights = torch.tensor(rng.normal(size=(1, feeder.n_buses)))

    def objective(p, q):
        return (power_flow.solve(feeder, p, q, tol=1e-14, iterations=iterations).vm_pu * weights).sum()[None]

    assert torch.autograd.gradcheck(
        objective, (p0.clone().requires_grad_(), q0.clone().requires_grad_()), eps=1e-3, atol=1e-9, rtol=1e-5
    )


def test_voltage_sensitivity_matches_pandapower_finite_differences(nets):
    feeder, net = nets["34bus"]
    p = feeder.pd_kw[None].copy()
    q = feeder.qd_kvar[None].copy()
    p_t = torch.tensor(p, requires_grad=True)
    vm = power_flow.solve(feeder, p_t, torch.tensor(q)).vm_pu
    bus = 33
    (grad,) = torch.autograd.grad(vm[0, bus], p_t)
    for k in (5, 20, 33):
        h = 1.0
        up, down = p.copy(), p.copy()
        up[0, k] += h
        down[0, k] -= h
        fd = (np.abs(solve_newton_raphson(net, up, q)[0, bus]) - np.abs(solve_newton_raphson(net, down, q)[0, bus])) / (
            2 * h
        )
        assert grad[0, k].item() == pytest.approx(fd, rel=1e-5)


@pytest.mark.parametrize("name", feeders.FEEDER_NAMES)
def test_implicit_voltage_sensitivities_match_pandapower_finite_differences(nets, name):
    """d|V|/dp of every bus at once (the oracle's and the MPC's linearisation), two operating points in a batch."""
    feeder, net = nets[name]
    p = np.stack([feeder.pd_kw * 0.9, feeder.pd_kw * 1.3 - 5.0])
    q = np.stack([feeder.qd_kvar * 0.9, feeder.qd_kvar * 1.3])
    vm, jacobian = power_flow.voltage_sensitivities(feeder, p, q)
    assert jacobian.shape == (2, feeder.n_buses, feeder.n_buses)
    assert np.all(jacobian[:, 0, :] == 0) and np.all(jacobian[:, :, 0] == 0)
    np.testing.assert_allclose(vm, np.abs(solve_newton_raphson(net, p, q)), atol=TOLERANCE)
    last = feeder.n_buses - 1
    for k in (1, last // 2, last):
        h = 1.0
        up, down = p.copy(), p.copy()
        up[:, k] += h
        down[:, k] -= h
        fd = (np.abs(solve_newton_raphson(net, up, q)) - np.abs(solve_newton_raphson(net, down, q))) / (2 * h)
        np.testing.assert_allclose(jacobian[:, :, k], fd, rtol=1e-4, atol=1e-11)


@pytest.mark.parametrize("name", feeders.FEEDER_NAMES)
def test_the_dense_and_the_sparse_solve_of_the_sensitivities_agree_to_rounding(nets, name, monkeypatch):
    """Below `DENSE_SENSITIVITY_UNKNOWNS` the system is solved dense, above it by SuperLU: each feeder both ways."""
    import weakref

    from simulator.physics import sensitivity_system

    feeder, _ = nets[name]
    p, q = np.stack([feeder.pd_kw * 0.9, feeder.pd_kw * 1.3]), np.stack([feeder.qd_kvar * 0.9, feeder.qd_kvar * 1.3])
    solved = {}
    for unknowns in (0, 10**6):  # every system sparse, every system dense
        monkeypatch.setattr(sensitivity_system, "DENSE_SENSITIVITY_UNKNOWNS", unknowns)
        monkeypatch.setattr(sensitivity_system, "_DERIVATIVE_SYSTEMS", weakref.WeakKeyDictionary())
        solved[unknowns] = power_flow.complex_voltage_sensitivities(feeder, p, q)[1]
    scale = np.abs(solved[0]).max()
    # Two LU factorisations of one well-conditioned system: equal to a few hundred ulps of the largest entry.
    np.testing.assert_allclose(solved[10**6], solved[0], rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("kernel", ["numpy", "autograd"])
def test_warm_start_reaches_the_same_solution_in_fewer_updates(nets, kernel):
    feeder, net = nets["34bus"]
    p, q = feeder.pd_kw[None] * 1.1, feeder.qd_kvar[None] * 1.1
    previous = power_flow.solve(feeder, feeder.pd_kw[None], feeder.qd_kvar[None])
    p_t = torch.tensor(p, requires_grad=kernel == "autograd")
    cold = power_flow.solve(feeder, p_t, q)
    warm = power_flow.solve(feeder, p_t, q, initial_v_pu=previous.v_pu)
    assert warm.all_converged and int(warm.iterations[0]) < int(cold.iterations[0])
    np.testing.assert_allclose(warm.v_pu.detach().numpy(), solve_newton_raphson(net, p, q), rtol=0, atol=TOLERANCE)
    with pytest.raises(ValueError, match="initial_v_pu"):
        power_flow.solve(feeder, p, q, initial_v_pu=previous.vm_pu)
