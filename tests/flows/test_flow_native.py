"""The C++ kernel of the fused dynamics (flows/native.py) against the tensor-operation path."""

import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch.flows.dynamics import ConditionalDynamics
from cgp_gpytorch.flows.fused import augmented_dynamics
from cgp_gpytorch.flows.native import native_available

pytestmark = pytest.mark.skipif(not native_available(), reason="the C++ kernel does not build here")


def _evaluate(dyn, context, t, l, noise, kinetic, jacobian, native):  # noqa: E741
    """The augmented derivative and the gradients of a fixed random functional of it."""
    dyn.zero_grad()
    l = l.clone().requires_grad_(True)  # noqa: E741
    with cg.settings.native_dynamics(native):
        out = augmented_dynamics(dyn.bind(context), t, l, noise, kinetic, jacobian)
    weights = torch.linspace(-1.0, 2.0, out.numel(), dtype=out.dtype).reshape(out.shape)
    (out * weights).sum().backward()
    grads = [l.grad] + [p.grad if p.grad is not None else torch.zeros_like(p)
                        for p in dyn.parameters()]
    return out.detach(), grads


def _assert_equal_to_round_off(native, plain):
    """Values and gradients of two float64 paths: ``(value, [gradients])`` each."""
    torch.testing.assert_close(native[0], plain[0], rtol=1e-12, atol=1e-12)
    for g_native, g_plain in zip(native[1], plain[1], strict=True):
        torch.testing.assert_close(g_native, g_plain, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("activation", ["silu", "tanh", "softplus", "relu", "elu"])
@pytest.mark.parametrize("case", ["exact", "hutchinson", "no-context", "regularised", "one-dim"])
def test_kernel_matches_tensor_path(activation, case):
    torch.manual_seed(0)
    dim = 1 if case == "one-dim" else 3
    cdim = 0 if case == "no-context" else 4
    n = 21  # not a multiple of the kernel's block of 16 points
    dyn = ConditionalDynamics(dim, cdim, (8, 5, 16), activation, init_scale=1.0).double()
    l = torch.randn(n, dim, dtype=torch.float64)  # noqa: E741
    context = torch.randn(n, cdim, dtype=torch.float64) if cdim else None
    noise = torch.randn(n, dim, dtype=torch.float64).sign() if case == "hutchinson" else None
    regularised = case == "regularised"
    native = _evaluate(dyn, context, 0.37, l, noise, regularised, regularised, True)
    plain = _evaluate(dyn, context, 0.37, l, noise, regularised, regularised, False)
    _assert_equal_to_round_off(native, plain)


@pytest.mark.parametrize("activation", ["silu", "tanh", "softplus", "relu", "elu"])
@pytest.mark.parametrize("case", ["exact", "hutchinson", "no-context", "regularised"])
def test_wide_layer_steps_match_tensor_path(activation, case):
    """A net too wide for the kernel (products by BLAS) runs its layers' elementwise steps by
    the kernel: the same values and gradients as the tensor operations."""
    from cgp_gpytorch.flows.native import MAX_WIDTH, native_function, native_layer_steps

    torch.manual_seed(4)
    dim, cdim, n = 3, 0 if case == "no-context" else 4, 21
    dyn = ConditionalDynamics(dim, cdim, (MAX_WIDTH + 3, 7), activation, init_scale=1.0).double()
    l = torch.randn(n, dim, dtype=torch.float64)  # noqa: E741
    context = torch.randn(n, cdim, dtype=torch.float64) if cdim else None
    noise = torch.randn(n, dim, dtype=torch.float64).sign() if case == "hutchinson" else None
    bound = dyn.bind(context)
    assert native_function(bound, l) is None and native_layer_steps(bound, l) is not None
    regularised = case == "regularised"
    native = _evaluate(dyn, context, 0.37, l, noise, regularised, regularised, True)
    plain = _evaluate(dyn, context, 0.37, l, noise, regularised, regularised, False)
    _assert_equal_to_round_off(native, plain)


def test_wide_layer_steps_gradcheck_and_float32():
    """The wide path's backward against finite differences of its forward (float64), and its
    float32 values (the kernel's fast exp) against the tensor operations'."""
    from cgp_gpytorch.flows.native import MAX_WIDTH

    torch.manual_seed(5)
    dyn = ConditionalDynamics(2, 3, (MAX_WIDTH + 1,), "silu", init_scale=1.0).double()
    context = torch.randn(5, 3, dtype=torch.float64)
    l = torch.randn(5, 2, dtype=torch.float64, requires_grad=True)  # noqa: E741
    noise = torch.randn(5, 2, dtype=torch.float64).sign()

    def f(l, *_params):  # noqa: E741 - the parameters enter through dyn, bound afresh
        return augmented_dynamics(dyn.bind(context), 0.6, l, noise, True, True)

    with cg.settings.native_dynamics(True):
        assert torch.autograd.gradcheck(f, (l, *dyn.parameters()), eps=1e-6, atol=1e-6)
    dyn = dyn.float()
    l32, c32 = torch.randn(9, 2), torch.randn(9, 3)  # noqa: E741
    native = _evaluate(dyn, c32, 0.4, l32, None, True, True, True)
    plain = _evaluate(dyn, c32, 0.4, l32, None, True, True, False)
    torch.testing.assert_close(native[0], plain[0], rtol=1e-5, atol=1e-5)
    for a, b in zip(native[1], plain[1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def _swiping_flow(tol: float, n: int):
    """A float32 flow of the object-swiping shape (3 x 8, D = 2, a 5-D condition) with
    non-trivial dynamics, and ``n`` random targets and conditions."""
    torch.manual_seed(1)
    flow = cg.flows.ConditionalODEFlow(2, 5, (8, 8, 8), "silu", rtol=tol, atol=tol)
    flow.dynamics.layers[-1].linear.reset_parameters()
    return flow, torch.randn(n, 2), torch.randn(n, 5)


def test_kernel_float32_and_a_solve():
    """float32 (the fast exp at its float precision) and a whole training solve."""
    flow, y, c = _swiping_flow(1e-5, 37)
    results = []
    for native in (True, False):
        flow.zero_grad()
        with cg.settings.native_dynamics(native):
            latent, log_det = flow.inverse(y, c)
            loss = latent.square().sum() + log_det.sum()
        loss.backward()
        results.append((loss.detach(), [p.grad.clone() for p in flow.parameters()]))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-4, atol=1e-3)
    for a, b in zip(results[0][1], results[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_kernel_gradcheck():
    """The kernel's backward against finite differences of its own forward (float64)."""
    torch.manual_seed(2)
    dyn = ConditionalDynamics(2, 3, (6, 6), "silu", init_scale=1.0).double()
    context = torch.randn(5, 3, dtype=torch.float64)
    l = torch.randn(5, 2, dtype=torch.float64, requires_grad=True)  # noqa: E741
    params = list(dyn.parameters())

    def f(l, *_params):  # noqa: E741 - the parameters enter through dyn, bound afresh
        return augmented_dynamics(dyn.bind(context), 0.6, l, None, True, True)

    with cg.settings.native_dynamics(True):
        assert torch.autograd.gradcheck(f, (l, *params), eps=1e-6, atol=1e-6)


def test_kernel_applies_only_where_it_pays():
    """Small float nets on CPU go to the kernel; wider nets keep the tensor path's products
    (with the kernel's elementwise steps); other dtypes, or the setting off, the tensor path."""
    from cgp_gpytorch.flows.native import MAX_WIDTH, native_function, native_layer_steps

    l = torch.randn(4, 2)  # noqa: E741
    small = ConditionalDynamics(2, 0, (8, 8)).bind(None)
    wide = ConditionalDynamics(2, 0, (8, MAX_WIDTH + 1)).bind(None)
    assert native_function(small, l) is not None
    assert native_function(wide, l) is None
    assert native_layer_steps(wide, l) is not None  # its elementwise steps still by the kernel
    assert native_function(small, l.to(torch.bfloat16)) is None
    assert native_layer_steps(wide, l.to(torch.bfloat16)) is None
    with cg.settings.native_dynamics(False):
        assert native_function(small, l) is None
        assert native_layer_steps(wide, l) is None


def test_broadcast_condition_terms_take_the_tensor_path():
    """A condition of one row against many points broadcasts; the kernel reads rows, so it
    declines and the tensor path gives the (same) answer."""
    from cgp_gpytorch.flows.native import native_function

    torch.manual_seed(3)
    dyn = ConditionalDynamics(2, 3, (8, 8), init_scale=1.0).double()
    l = torch.randn(6, 2, dtype=torch.float64)  # noqa: E741
    one_row = dyn.bind(torch.randn(1, 3, dtype=torch.float64))
    assert native_function(one_row, l) is None
    out = augmented_dynamics(one_row, 0.2, l, None, False, False)
    with cg.settings.native_dynamics(False):
        plain = augmented_dynamics(one_row, 0.2, l, None, False, False)
    torch.testing.assert_close(out, plain)


def _training_solve(flow, y, context, native_solver, reverse=True, seed=5):
    """A solve with a loss on everything it returns: the loss, all gradients and the NFE."""
    flow.zero_grad()
    y = y.clone().requires_grad_(True)
    torch.manual_seed(seed)  # the Hutchinson probe
    flow.odefunc.reset_nfe()
    with cg.settings.native_solver(native_solver):
        out, log_det = (flow.inverse if reverse else flow.forward)(y, context)
        weights = torch.linspace(-1.0, 2.0, out.numel(), dtype=out.dtype).reshape(out.shape)
        loss = (out * weights).sum() + log_det.square().sum() + flow.regularization_loss()
    loss.backward()
    grads = [y.grad] + [p.grad for p in flow.parameters()]
    return loss.detach(), grads, (flow.odefunc.nfe_forward, flow.odefunc.nfe_backward)


@pytest.mark.parametrize("case", ["exact", "hutchinson", "regularised", "no-context", "one-dim",
                                  "forward"])
def test_native_solve_matches_the_python_integrator(case):
    """The C++ dopri5 takes the Python integrator's steps (the same NFE each way) and gives its
    end point and gradients to round-off (float64)."""
    torch.manual_seed(0)
    dim = 1 if case == "one-dim" else 2
    cdim = 0 if case == "no-context" else 5
    flow = cg.flows.ConditionalODEFlow(
        dim, cdim, (8, 5, 8), "silu", rtol=1e-6, atol=1e-6,
        trace="hutchinson" if case == "hutchinson" else "exact",
        regularization=cg.flows.RNODE(0.1, 0.1) if case == "regularised" else None).double()
    with torch.no_grad():  # strong dynamics: many steps, some of them rejected
        for layer in flow.dynamics.layers:
            layer.linear.weight.normal_(0.0, 1.5)
    y = torch.randn(21, dim, dtype=torch.float64)
    context = torch.randn(21, cdim, dtype=torch.float64) if cdim else None
    reverse = case != "forward"
    native = _training_solve(flow, y, context, True, reverse)
    plain = _training_solve(flow, y, context, False, reverse)
    nfe_forward, nfe_backward = native[2]
    assert native[2] == plain[2]
    assert nfe_backward >= 30  # 5+ accepted steps
    if case == "exact":
        assert nfe_forward - 2 > nfe_backward  # and rejected ones
    _assert_equal_to_round_off(native, plain)


def test_native_solve_float32_and_without_grad():
    """float32 within round-off of the Python integrator, with a gradient and under no_grad."""
    flow, y, c = _swiping_flow(1e-4, 250)
    native, plain = (_training_solve(flow, y, c, flag) for flag in (True, False))
    assert native[2] == plain[2]
    torch.testing.assert_close(native[0], plain[0], rtol=1e-5, atol=1e-4)
    for a, b in zip(native[1], plain[1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    with torch.no_grad():
        native_values = flow.inverse(y, c)
        with cg.settings.native_solver(False):
            plain_values = flow.inverse(y, c)
    for a, b in zip(native_values, plain_values, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_native_solve_is_used_and_declines(monkeypatch):
    """The solve goes to C++ for a small net with dopri5; rk4, a wide net or the setting off
    keep the Python integrator."""
    from cgp_gpytorch.flows import native
    from cgp_gpytorch.flows.native import MAX_WIDTH

    calls = []
    apply = native._NativeDopri5.apply
    monkeypatch.setattr(native._NativeDopri5, "apply", lambda *a: calls.append(1) or apply(*a))
    y = torch.randn(9, 2)

    def solves(**kwargs):
        calls.clear()
        flow = cg.flows.ConditionalODEFlow(2, 0, kwargs.pop("hidden", (8, 8)), **kwargs)
        flow.inverse(y)[1].sum().backward()
        return len(calls)

    assert solves() == 1
    assert solves(hidden=(8, MAX_WIDTH + 1)) == 0
    assert solves(method="rk4", step_size=0.25, regularization=cg.flows.RNODE(0.1, 0.1)) == 0
    with cg.settings.native_solver(False):
        assert solves() == 0


def test_native_solve_failures_are_solver_errors():
    """Too many steps and non-finite dynamics raise the flow's SolverError, as on the Python
    integrator."""
    torch.manual_seed(2)
    flow = cg.flows.ConditionalODEFlow(2, 0, (8, 8), rtol=1e-9, atol=1e-9, max_num_steps=3)
    flow.dynamics.layers[-1].linear.reset_parameters()
    y = torch.randn(9, 2)
    with pytest.raises(cg.SolverError, match="max_num_steps exceeded"):
        flow.inverse(y)
    broken = cg.flows.ConditionalODEFlow(2, 0, (8, 8))
    with torch.no_grad():
        broken.dynamics.layers[-1].linear.bias.fill_(float("nan"))
    with pytest.raises(cg.SolverError):
        broken.inverse(y)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_native_state_solve_matches_the_python_integrator(dtype):
    """Sampling's solve of the state alone (no trace): the C++ dopri5 takes the Python
    integrator's steps and lands on its end point; with a gradient needed it declines."""
    from cgp_gpytorch.flows import native

    torch.manual_seed(4)
    flow = cg.flows.ConditionalODEFlow(2, 5, (8, 5, 8), "silu", rtol=1e-6, atol=1e-6).to(dtype)
    with torch.no_grad():
        for layer in flow.dynamics.layers:
            layer.linear.weight.normal_(0.0, 1.5)
    latent, context = torch.randn(21, 2, dtype=dtype), torch.randn(21, 5, dtype=dtype)
    results = []
    for flag in (True, False):
        flow.odefunc.reset_nfe()
        with torch.no_grad(), cg.settings.native_solver(flag):
            results.append((flow(latent, context, logdet=False)[0], flow.odefunc.nfe_forward))
    (native_y, native_nfe), (plain_y, plain_nfe) = results
    assert native_nfe == plain_nfe > 20
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(native_y, plain_y, rtol=tol, atol=tol)
    bound = flow.dynamics.bind(context)
    with torch.no_grad():
        assert native.native_state_dopri5(bound, latent, 0.0, 1.0, rtol=1e-3, atol=1e-3,
                                          max_num_steps=100) is not None
    assert native.native_state_dopri5(bound, latent, 0.0, 1.0, rtol=1e-3, atol=1e-3,
                                      max_num_steps=100) is None  # parameters need a gradient


def test_the_build_message_is_shown_when_a_build_will_run(tmp_path, monkeypatch):
    """The first-use message says why a training pauses: no cached build, or one older than the
    C++ source (which ninja rebuilds), but not for a current build."""
    import os

    import torch.utils.cpp_extension as cpp_extension

    from cgp_gpytorch.flows import native

    monkeypatch.setattr(cpp_extension, "_get_build_directory", lambda name, verbose: str(tmp_path))
    assert not native._is_built("kernel")  # nothing cached
    built = tmp_path / "kernel.so"
    built.write_bytes(b"")
    source_time = os.path.getmtime(native._SOURCE)
    os.utime(built, (source_time - 10, source_time - 10))
    assert not native._is_built("kernel")  # older than the source: ninja rebuilds it
    os.utime(built, (source_time + 10, source_time + 10))
    assert native._is_built("kernel")
