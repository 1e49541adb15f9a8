"""Speed of the cCNF (``cgp_gpytorch.flows``): medians over repeats, CPU, one thread.

Run from the repository root::

    python -m tasks.benchmarks.flows_bench [--repeats 7] [--train-steps 150]

1. One batched solve of N = 100 points, D = 1, 3x256 SiLU, dopri5 with rtol = atol = 1e-5:
   time and NFE of the forward solve (the inverse direction, y -> l, with log-det, as in
   training) and of the backward pass, for a fresh flow and for flows briefly trained on a
   bimodal conditional target without and with RNODE(kinetic=0.1, jacobian=0.1).
2. Exact trace at D = 4 (N = 100, 3x256 SiLU): the library's forward-mode JVP (hand-written,
   all D columns in one pass), ``torch.func.vmap(jvp)``, and an autograd loop over the D
   output dims; per evaluation (with backward, and under no_grad) and per full solve + backward.
3. Integrators on the same trained flow (section 1's RNODE flow): the built-in end-point dopri5
   (``integrator="auto"``) against torchdiffeq's (``integrator="torchdiffeq"``): training solve +
   backward at N = 100, and sampling one state (no trace, no gradients).
4. Fused evaluations (``cgp_gpytorch.flows.fused``, the default) against the per-operation
   autograd path (``cg.settings.fused_dynamics(False)``): a training solve + backward at the
   three tasks' shapes (ball shooting N = 100, D = 1, 3x256, tol 1e-5; grasping mini-batch
   N = 256, D = 4, 2x180, tol 1e-5; object swiping N = 250, D = 2, 3x8 with a 5-D condition,
   tol 1e-4), the two alternating, medians.
5. The exact trace against Hutchinson's estimator (one Rademacher probe per solve), both fused,
   at the two multi-dimensional shapes of section 4: a training solve + backward.
6. The whole dopri5 solve in C++ (``native_dopri5``, the default for nets of at most
   ``MAX_WIDTH`` units), the Python integrator around the C++ kernel of the fused evaluations
   (``cg.settings.native_solver(False)``) and the tensor-operation path
   (``cg.settings.native_dynamics(False)``): a training solve + backward, a density solve
   without gradients and a sampling solve (the state alone) at the object-swiping shape, and the
   training solve at wider nets (where the kernel's crossover lies).
7. The same three paths over a whole object-swiping CGP-Flow training (one EM round of
   ``--train-steps`` M-steps; CPU seconds).
8. Nets wider than ``MAX_WIDTH`` (the tensor path's products): their layers' elementwise steps
   by the kernel (``NativeLayerSteps``, the default) against tensor operations
   (``native_dynamics(False)``), a training solve + backward at the wide shapes of section 4
   (grasping with both traces) and at NGGP's full batch on grasping (N = 2000).

Section 2's library variant solves with fused evaluations, the other two per operation (their
replacement trace is only seen by that path).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cgp_gpytorch import settings  # noqa: E402
from cgp_gpytorch.flows import RNODE, ConditionalODEFlow  # noqa: E402
from cgp_gpytorch.flows.dynamics import _func_tangents  # noqa: E402

torch.set_num_threads(1)


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bimodal_data(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=gen) * 2 - 1
    sign = torch.randint(0, 2, (n, 1), generator=gen) * 2 - 1
    y = sign * (1.0 + 0.5 * x) + 0.1 * torch.randn(n, 1, generator=gen)
    return x, y


def train(flow: ConditionalODEFlow, x, y, steps: int, lr: float = 5e-3) -> None:
    opt = torch.optim.Adam(flow.parameters(), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        lat, logdet_inv = flow.inverse(y, x)
        nll = -(-0.5 * lat.pow(2).sum(-1) + logdet_inv).mean()
        loss = nll + flow.regularization_loss()
        loss.backward()
        opt.step()


def solve_stats(flow: ConditionalODEFlow, x, y, repeats: int) -> dict[str, float]:
    fwd_t, bwd_t, fwd_n, bwd_n = [], [], [], []
    for _ in range(repeats):
        flow.zero_grad()
        flow.reset_nfe()
        t0 = time.perf_counter()
        lat, logdet_inv = flow.inverse(y, x)
        loss = -(-0.5 * lat.pow(2).sum(-1) + logdet_inv).mean() + flow.regularization_loss()
        t1 = time.perf_counter()
        loss.backward()
        t2 = time.perf_counter()
        fwd_t.append(t1 - t0)
        bwd_t.append(t2 - t1)
        fwd_n.append(flow.nfe_forward)
        bwd_n.append(flow.nfe_backward)
    med = statistics.median
    return {
        "fwd_ms": 1e3 * med(fwd_t),
        "bwd_ms": 1e3 * med(bwd_t),
        "nfe_f": med(fwd_n),
        "nfe_b": med(bwd_n),
    }


def bench_integrators(repeats: int, steps: int) -> None:
    print(f"== 3. integrators, the RNODE flow of section 1 ({steps} training steps), {repeats} repeats")
    x, y = bimodal_data(100)
    torch.manual_seed(0)
    flow = ConditionalODEFlow(1, 1, regularization=RNODE(0.1, 0.1))
    train(flow, x, y, steps)
    one_l, one_c = torch.zeros(1, 1), torch.zeros(1, 1)
    results = {}
    for integrator in ("torchdiffeq", "auto", "torchdiffeq", "auto"):  # interleaved
        flow.integrator = integrator
        stats = solve_stats(flow, x, y, repeats)
        with torch.no_grad():
            flow.reset_nfe()
            flow(one_l, one_c, logdet=False)
            nfe_one = flow.nfe_forward
            one = median_time(lambda: flow(one_l, one_c, logdet=False), 10 * repeats)
        results.setdefault(integrator, []).append((stats["fwd_ms"] + stats["bwd_ms"], stats["nfe_f"],
                                                   stats["nfe_b"], 1e3 * one, nfe_one))
    for integrator, runs in results.items():
        med = [statistics.median(r[i] for r in runs) for i in range(5)]
        print(f"  {integrator:12s} solve+backward {med[0]:7.1f} ms (NFE {med[1]:.0f}/{med[2]:.0f})   "
              f"one state, sample {med[3]:6.2f} ms (NFE {med[4]:.0f})")
    ratio = [statistics.median(r[0] for r in results["torchdiffeq"]) /
             statistics.median(r[0] for r in results["auto"]),
             statistics.median(r[3] for r in results["torchdiffeq"]) /
             statistics.median(r[3] for r in results["auto"])]
    print(f"  built-in speed-up: {ratio[0]:.2f}x per training solve, {ratio[1]:.2f}x per sample")


def bench_solves(repeats: int, steps: int) -> None:
    print(
        f"== 1. N=100, D=1, 3x256 SiLU, dopri5 tol 1e-5 (inverse solve + backward), {repeats} repeats"
    )
    x, y = bimodal_data(100)
    rows = []
    for label, reg, n_steps in [
        ("fresh flow (near identity)", None, 0),
        (f"trained {steps} steps, no RNODE", None, steps),
        (f"trained {steps} steps, RNODE(0.1, 0.1)", RNODE(0.1, 0.1), steps),
    ]:
        torch.manual_seed(0)
        flow = ConditionalODEFlow(1, 1, regularization=reg)
        t0 = time.perf_counter()
        train(flow, x, y, n_steps)
        train_s = time.perf_counter() - t0
        stats = solve_stats(flow, x, y, repeats)
        rows.append((label, stats, train_s))
        # the same trained flow evaluated without the regulariser states (prediction cost)
        if reg is not None:
            with torch.no_grad():
                flow.reset_nfe()
                flow.inverse(y, x)
            stats["nfe_nograd"] = flow.nfe_forward
    for label, s, train_s in rows:
        print(
            f"  {label:38s} fwd {s['fwd_ms']:7.1f} ms (NFE {s['nfe_f']:4.0f})   "
            f"bwd {s['bwd_ms']:7.1f} ms (NFE {s['nfe_b']:4.0f})   [training took {train_s:5.1f} s]"
        )


def autograd_loop_trace(flow: ConditionalODEFlow):
    """Replacement of ``odefunc.trace_and_jacobian``: one ``autograd.grad`` per output dim."""
    func = flow.odefunc

    def trace_and_jacobian(t, x, context, trace="exact", noise=None, bound=None):
        create = torch.is_grad_enabled()
        with torch.enable_grad():
            xx = x if x.requires_grad else x.detach().requires_grad_(True)
            g = func.dynamics(t, xx, context)
            cols = []
            for i in range(x.shape[-1]):
                (row,) = torch.autograd.grad(
                    g[:, i].sum(), xx, create_graph=create, retain_graph=True
                )
                cols.append(row)
        jac_rows = torch.stack(cols, dim=-2)  # [N, D(out), D(in)]
        if not create:
            g, jac_rows = g.detach(), jac_rows.detach()
        tr = jac_rows.diagonal(dim1=-2, dim2=-1).sum(-1)
        return g, tr, jac_rows.transpose(-1, -2)

    return trace_and_jacobian


def vmap_jvp_trace(flow: ConditionalODEFlow):
    func = flow.odefunc

    def trace_and_jacobian(t, x, context, trace="exact", noise=None, bound=None):
        g, u = _func_tangents(func.dynamics, t, x, context, None)
        return g, u.diagonal(dim1=-2, dim2=-1).sum(-1), u

    return trace_and_jacobian


def bench_trace(repeats: int) -> None:
    print(f"== 2. exact trace, D=4, N=100, 3x256 SiLU, {repeats * 3} repeats per evaluation")
    torch.manual_seed(0)
    dim, n = 4, 100
    x = torch.randn(n, dim)
    c = torch.randn(n, 1)
    t = torch.tensor(0.5)
    results = {}
    for name in ("forward-mode JVP (library)", "torch.func vmap(jvp)", "autograd loop over dims"):
        flow = ConditionalODEFlow(dim, 1)
        torch.manual_seed(1)
        flow.dynamics.layers[-1].linear.reset_parameters()  # non-trivial dynamics
        if name.startswith("torch.func"):
            flow.odefunc.trace_and_jacobian = vmap_jvp_trace(flow)
        elif name.startswith("autograd"):
            flow.odefunc.trace_and_jacobian = autograd_loop_trace(flow)
        func = flow.odefunc

        def eval_grad(func=func, flow=flow):
            flow.zero_grad()
            with func.solving(c) as f:
                g, tr, _ = f.trace_and_jacobian(t, x)
            (g.sum() + tr.sum()).backward()

        def eval_nograd(func=func):
            with torch.no_grad(), func.solving(c) as f:
                f.trace_and_jacobian(t, x)

        library = name.endswith("(library)")  # the replaced traces only run per operation

        def solve(flow=flow, fused=library):
            flow.zero_grad()
            with settings.fused_dynamics(fused):
                y, logdet = flow(x, c)
            (y.pow(2).sum() + logdet.sum()).backward()

        eval_grad(), eval_nograd()  # warm-up
        flow.reset_nfe()
        solve()
        nfe = flow.nfe_forward
        results[name] = (
            1e3 * median_time(eval_grad, 3 * repeats),
            1e3 * median_time(eval_nograd, 3 * repeats),
            1e3 * median_time(solve, repeats),
            nfe,
        )
    base = results["autograd loop over dims"]
    for name, (eg, en, so, nfe) in results.items():
        print(
            f"  {name:28s} eval+bwd {eg:6.2f} ms ({base[0] / eg:4.2f}x)  eval no_grad {en:6.2f} ms "
            f"({base[1] / en:4.2f}x)  solve+bwd {so:7.1f} ms ({base[2] / so:4.2f}x, NFE {nfe})"
        )
    print("  (speed-ups relative to the autograd loop)")


#: (name, N, D, condition dim, hidden dims, tolerance) of section 4
TASK_SHAPES = (("ball shooting", 100, 1, 1, (256, 256, 256), 1e-5),
               ("grasping", 256, 4, 2, (180, 180), 1e-5),
               ("object swiping", 250, 2, 5, (8, 8, 8), 1e-4))


def _timed_solve(flow: ConditionalODEFlow, y: torch.Tensor, c: torch.Tensor, fused: bool,
                 native: bool = True, solver: bool = True) -> float:
    """Seconds of one training solve (y -> l with log-det) and its backward pass (``solver``:
    the C++ dopri5 where it applies, else the Python integrator)."""
    flow.zero_grad()
    flow.reset_nfe()
    t0 = time.perf_counter()
    with (settings.fused_dynamics(fused), settings.native_dynamics(native),
          settings.native_solver(solver)):
        lat, logdet = flow.inverse(y, c)
        (lat.pow(2).sum() + logdet.sum()).backward()
    return time.perf_counter() - t0


def _timed_sample(flow: ConditionalODEFlow, lat: torch.Tensor, c: torch.Tensor,
                  native: bool, solver: bool = True) -> float:
    """Seconds of one density solve without gradients (l -> y with log-det)."""
    t0 = time.perf_counter()
    with torch.no_grad(), settings.native_dynamics(native), settings.native_solver(solver):
        flow(lat, c)
    return time.perf_counter() - t0


def _timed_state_solve(flow: ConditionalODEFlow, lat: torch.Tensor, c: torch.Tensor,
                       native: bool, solver: bool = True) -> float:
    """Seconds of one sampling solve (l -> y alone: no trace, no gradients)."""
    t0 = time.perf_counter()
    with torch.no_grad(), settings.native_dynamics(native), settings.native_solver(solver):
        flow(lat, c, logdet=False)
    return time.perf_counter() - t0


def bench_fused(repeats: int) -> None:
    print(f"== 4. fused evaluations vs per-operation autograd, training solve + backward, "
          f"{repeats} alternating repeats")
    for name, n, dim, cdim, hidden, tol in TASK_SHAPES:
        torch.manual_seed(0)
        flow = ConditionalODEFlow(dim, cdim, hidden, "silu", rtol=tol, atol=tol)
        flow.dynamics.layers[-1].linear.reset_parameters()  # non-trivial dynamics
        y, c = torch.randn(n, dim), torch.randn(n, cdim)
        _timed_solve(flow, y, c, True), _timed_solve(flow, y, c, False)  # warm-up
        times = {True: [], False: []}
        for _ in range(repeats):
            for fused in (True, False):
                times[fused].append(_timed_solve(flow, y, c, fused))
        fused, plain = (1e3 * statistics.median(times[k]) for k in (True, False))
        print(f"  {name:15s} fused {fused:7.1f} ms  per-operation {plain:7.1f} ms  "
              f"({plain / fused:4.2f}x, NFE {flow.nfe_forward} + {flow.nfe_backward})")


def bench_trace_estimators(repeats: int) -> None:
    print(f"== 5. exact trace vs Hutchinson (one Rademacher probe per solve), fused, training "
          f"solve + backward, {repeats} alternating repeats")
    for name, n, dim, cdim, hidden, tol in TASK_SHAPES:
        if dim < 2:  # one dimension: the exact trace is the only column
            continue
        flows = {}
        for trace in ("exact", "hutchinson"):
            torch.manual_seed(0)
            flows[trace] = ConditionalODEFlow(dim, cdim, hidden, "silu", rtol=tol, atol=tol, trace=trace)
            flows[trace].dynamics.layers[-1].linear.reset_parameters()  # non-trivial dynamics
        flows["hutchinson"].load_state_dict(flows["exact"].state_dict())
        y, c = torch.randn(n, dim), torch.randn(n, cdim)
        times = {k: [] for k in flows}
        for flow in flows.values():
            _timed_solve(flow, y, c, True)  # warm-up
        for _ in range(repeats):
            for trace, flow in flows.items():
                times[trace].append(_timed_solve(flow, y, c, True))
        exact, hutch = (1e3 * statistics.median(times[k]) for k in ("exact", "hutchinson"))
        nfe = {k: f"{f.nfe_forward} + {f.nfe_backward}" for k, f in flows.items()}
        print(f"  {name:15s} exact {exact:7.1f} ms (NFE {nfe['exact']})  Hutchinson {hutch:7.1f} ms "
              f"(NFE {nfe['hutchinson']})  ({exact / hutch:4.2f}x)")


#: section 6's and 7's variants: (name, native_dynamics, native_solver)
_NATIVE_VARIANTS = (("C++ solve", True, True), ("kernel", True, False), ("tensor ops", False, False))


def bench_native(repeats: int) -> None:
    from cgp_gpytorch.flows import native

    print(f"== 6. the C++ solve (``native_dopri5``, the default) against the Python dopri5 around "
          f"the C++ kernel (``cg.settings.native_solver(False)``) and the tensor-operation path "
          f"(``native_dynamics(False)``), {repeats} alternating repeats; the library uses the "
          f"kernel for nets up to {native.MAX_WIDTH} units (it is forced on here for the wider "
          "ones, to show where that limit comes from)")
    if not native.native_available():
        print("  the kernel does not build here (see the warning); nothing to compare")
        return
    limit, native.MAX_WIDTH = native.MAX_WIDTH, 128
    try:
        _bench_native_shapes(repeats)
    finally:
        native.MAX_WIDTH = limit


def _medians(timed, repeats: int) -> list[float]:
    """The median of ``timed(native, solver)`` (seconds) for each of _NATIVE_VARIANTS."""
    times: list[list[float]] = [[] for _ in _NATIVE_VARIANTS]
    for _, native, solver in _NATIVE_VARIANTS:
        timed(native, solver)  # warm-up (and the kernel's build)
    for _ in range(repeats):
        for i, (_, native, solver) in enumerate(_NATIVE_VARIANTS):
            times[i].append(timed(native, solver))
    return [statistics.median(t) for t in times]


def _line(medians: list[float]) -> str:
    solve, kernel, plain = (1e3 * m for m in medians)
    return (f"C++ solve {solve:7.2f} ms  kernel {kernel:7.2f} ms  tensor ops {plain:7.2f} ms "
            f"(C++ solve {kernel / solve:4.2f}x the kernel's speed, {plain / solve:4.2f}x the "
            f"tensor path's)")


def _bench_native_shapes(repeats: int) -> None:
    shapes = [("object swiping", 250, 2, 5, (8, 8, 8), 1e-4)]
    shapes += [(f"width {w}", 250, 2, 5, (w, w, w), 1e-4) for w in (16, 32, 64, 128)]
    for name, n, dim, cdim, hidden, tol in shapes:
        torch.manual_seed(0)
        flow = ConditionalODEFlow(dim, cdim, hidden, "silu", rtol=tol, atol=tol)
        flow.dynamics.layers[-1].linear.reset_parameters()  # non-trivial dynamics
        y, c = torch.randn(n, dim), torch.randn(n, cdim)
        medians = _medians(functools.partial(_timed_solve, flow, y, c, True), repeats)
        print(f"  {name:15s} training solve (NFE {flow.nfe_forward} + {flow.nfe_backward}): "
              f"{_line(medians)}")
        if name == "object swiping":
            medians = _medians(functools.partial(_timed_sample, flow, y, c), repeats)
            print(f"  {name:15s} density solve, no grad:  {_line(medians)}")
            # the state alone has no kernel path: the Python integrator runs tensor operations
            solve, python = (1e3 * m for m in _medians(
                functools.partial(_timed_state_solve, flow, y, c), repeats)[:2])
            print(f"  {name:15s} sampling solve (the state alone): C++ solve {solve:7.2f} ms  "
                  f"Python dopri5 {python:7.2f} ms ({python / solve:4.2f}x)")


def bench_native_mstep(repeats: int, steps: int) -> None:
    """CPU seconds of a whole object-swiping CGP-Flow training by the three paths."""
    from dataclasses import replace

    from cgp_gpytorch.flows.native import native_available
    from tasks.evaluation import train_policy
    from tasks.object_swiping.condition import RemainingObjectsCondition
    from tasks.object_swiping.dataset import make_dataset
    from tasks.object_swiping.study import PRESETS, cell_spec

    print(f"== 7. an object-swiping M-step (CGP-Flow M = 3, depth 3, tol 1e-2, one round of {steps} "
          f"steps) by the three paths of section 6, CPU seconds, {repeats} alternating repeats")
    if not native_available():
        print("  the kernel does not build here (see the warning); nothing to compare")
        return
    states, actions = make_dataset(50, seed=0)[:2]
    spec = cell_spec("CGP-Flow", 3, 1e-2, 3, PRESETS["paper"])
    spec = replace(spec, model_kwargs={**spec.model_kwargs,
                                       "condition": RemainingObjectsCondition("mask")},
                   fit_kwargs={**spec.fit_kwargs, "rounds": 1, "m_steps": steps})
    objectives = {}

    def timed(native: bool, solver: bool) -> float:
        with settings.native_dynamics(native), settings.native_solver(solver):
            start = time.process_time()
            _, history, _ = train_policy(spec, states, actions, seed=0, progress=False)
            objectives[native, solver] = history.objective[-1]
            return time.process_time() - start

    solve, kernel, plain = _medians(timed, repeats)
    print(f"  C++ solve {solve:6.2f} s  kernel {kernel:6.2f} s  tensor ops {plain:6.2f} s (C++ "
          f"solve {kernel / solve:4.2f}x the kernel's speed, {plain / solve:4.2f}x the tensor "
          f"path's); final objectives " + ", ".join(f"{v:.4f}" for v in objectives.values()))


#: section 8's shapes: (name, N, D, condition dim, hidden dims, trace)
WIDE_SHAPES = (("grasping, Hutchinson", 256, 4, 2, (180, 180), "hutchinson"),
               ("grasping, exact", 256, 4, 2, (180, 180), "exact"),
               ("grasping NGGP, N = 2000", 2000, 4, 2, (180, 180), "exact"),
               ("ball shooting", 100, 1, 1, (256, 256, 256), "exact"))


def bench_wide_layer_steps(repeats: int) -> None:
    from cgp_gpytorch.flows import native

    print(f"== 8. nets wider than {native.MAX_WIDTH} units: the kernel's elementwise layer steps "
          f"(the default) against tensor operations (``native_dynamics(False)``), training solve + "
          f"backward at tol 1e-5, {repeats} alternating repeats")
    if not native.native_available():
        print("  the kernel does not build here (see the warning); nothing to compare")
        return
    for name, n, dim, cdim, hidden, trace in WIDE_SHAPES:
        torch.manual_seed(0)
        flow = ConditionalODEFlow(dim, cdim, hidden, "silu", rtol=1e-5, atol=1e-5, trace=trace)
        flow.dynamics.layers[-1].linear.reset_parameters()  # non-trivial dynamics
        y, c = torch.randn(n, dim), torch.randn(n, cdim)
        times: dict[bool, list[float]] = {True: [], False: []}
        for kernel in times:  # warm-up (and the kernel's build)
            _timed_solve(flow, y, c, True, kernel)
        for _ in range(repeats):
            for kernel in times:
                times[kernel].append(_timed_solve(flow, y, c, True, kernel))
        steps, plain = (1e3 * statistics.median(times[k]) for k in (True, False))
        print(f"  {name:24s} layer steps {steps:7.1f} ms  tensor ops {plain:7.1f} ms "
              f"({plain / steps:4.2f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--train-steps", type=int, default=150)
    parser.add_argument("--only", type=int, nargs="*", default=None, help="sections to run (1 2 3 4 5 6 7 8)")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float32, CPU")
    sections = {1: lambda: bench_solves(args.repeats, args.train_steps),
                2: lambda: bench_trace(args.repeats),
                3: lambda: bench_integrators(args.repeats, args.train_steps),
                4: lambda: bench_fused(args.repeats),
                5: lambda: bench_trace_estimators(args.repeats),
                6: lambda: bench_native(args.repeats),
                7: lambda: bench_native_mstep(min(args.repeats, 3), args.train_steps),
                8: lambda: bench_wide_layer_steps(args.repeats)}
    for number, run in sections.items():
        if args.only is None or number in args.only:
            run()


if __name__ == "__main__":
    main()
