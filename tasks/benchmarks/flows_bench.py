"""The flow's default path against another version of the library, in one run.

Run from the repository root (a git checkout)::

    python -m cgp_gpytorch_tasks.benchmarks.flows_bench [--before 42b09fa] [--rounds 3] [--repeats 7]
        [--only swiping grasping ball] [--no-native]

``--before REF`` is extracted with ``git archive`` into a temporary folder (``--before none``:
this checkout alone); each measurement runs
in a fresh subprocess that imports the package from that folder or from this checkout, the two
alternating ``--rounds`` times. Each subprocess builds a CGP-Flow at the three tasks' shapes
(object swiping: N = 250, 5-D state, D = 2, M = 4, 3 × 8 SiLU, tol 1e-3; grasping: N = 2000,
2-D state, D = 4, M = 3, 2 × 180, tol 1e-5, M-steps on mini-batches of 256; ball shooting:
N = 100, 1-D state, D = 1, M = 2, 3 × 256, tol 1e-5) with the same weights in every version (the
flow's last layer re-drawn from a fixed seed, so that the dynamics are not near the identity),
and times

* one M-step: the objective J_L (on a mini-batch for grasping), its backward pass and an Adam
  step on all parameters;
* one sampled action: ``model.predict(one state).sample()``.

It prints the medians over the rounds of each subprocess's medians over ``--repeats``, the
ratio of this checkout's to the other version's, and the number of tensor operations (ATen
operators reaching the dispatcher, backward pass included) of one M-step and one sampled action. Times are CPU times of the one-thread process
(``time.process_time``: on a shared machine, wall time also counts the waits for a core). A version whose settings have
``native_dynamics`` (a C++ kernel on by default) is also measured with it switched off
("C++ off"); one with the opt-in extension :mod:`cgp_gpytorch.native` also with
``cg.settings.native_solver(True)`` ("C++ opt-in"). One torch thread.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: (name, N, state dim, D, M, hidden dims, tolerance, mini-batch)
SHAPES = (("swiping 3x8", 250, 5, 2, 4, (8, 8, 8), 1e-3, None),
          ("grasping 2x180", 2000, 2, 4, 3, (180, 180), 1e-5, 256),
          ("ball shooting 3x256", 100, 1, 1, 2, (256, 256, 256), 1e-5, None))


def _data(n: int, dx: int, d: int, seed: int = 0):
    import torch

    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dx, generator=gen, dtype=torch.float64) * 2 - 1
    sign = (torch.randint(0, 2, (n, 1), generator=gen) * 2 - 1).to(torch.float64)
    y = sign * (0.5 + x[:, :1]) + 0.3 * torch.sin(3 * x.sum(-1, keepdim=True))
    y = y.expand(n, d) + 0.05 * torch.randn(n, d, generator=gen, dtype=torch.float64)
    return x, y.contiguous()


def _median_ms(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return 1e3 * statistics.median(times)


def _count_ops(fn) -> int:
    """The ATen operators that one call of ``fn`` dispatches (its backward pass included)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Counter(TorchDispatchMode):
        count = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Counter.count += 1
            return func(*args, **(kwargs or {}))

    with Counter():
        fn()
    return Counter.count


def _measure(shape, repeats: int) -> dict[str, float]:
    import torch

    import cgp_gpytorch as cg

    name, n, dx, d, m, hidden, tol, batch = shape
    x, y = _data(n, dx, d)
    model = cg.CGPFlow(x, y, num_modes=m, hidden_dims=hidden, rtol=tol, atol=tol, seed=0)
    last = model.head.flow.dynamics.layers[-1]
    torch.manual_seed(1)
    last.linear.reset_parameters()
    last.hyper_bias.reset_parameters()
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(2)

    def m_step():
        optimizer.zero_grad(set_to_none=True)
        rows = None if batch is None else torch.randperm(n, generator=gen)[:batch]
        objective = model.objective() if rows is None else model.objective(batch=rows)
        (-objective / n).backward()
        optimizer.step()

    step_ms = _median_ms(m_step, repeats)
    step_ops = _count_ops(m_step)
    model.eval()
    state = x[:1]

    def sample():
        model.predict(state).sample()

    sample_ms = _median_ms(sample, 3 * repeats, warmup=3)
    return {"m_step_ms": step_ms, "sample_ms": sample_ms, "m_step_ops": step_ops,
            "sample_ops": _count_ops(sample)}


def worker(repeats: int, only: list[str], native: bool) -> None:
    import torch

    torch.set_num_threads(1)
    from cgp_gpytorch import settings

    variants = [("default", None)]
    if hasattr(settings, "native_dynamics"):  # a version whose default is its C++ kernel
        variants.append(("C++ off", settings.native_dynamics(False)))
    elif native and importlib.util.find_spec("cgp_gpytorch.native") is not None:
        from cgp_gpytorch import native as extension

        try:  # the opt-in extension, where it builds
            extension._extension()
            variants.append(("C++ opt-in", settings.native_solver(True)))
        except RuntimeError as error:
            print(f"(the opt-in extension is not measured: {error})", file=sys.stderr)
    shapes = [shape for shape in SHAPES if not only or any(shape[0].startswith(o) for o in only)]
    out = {}
    for variant, context in variants:
        for shape in shapes:
            if context is None:
                result = _measure(shape, repeats)
            else:
                with context:
                    result = _measure(shape, repeats)
            out[f"{variant}|{shape[0]}"] = result
    print("RESULT " + json.dumps(out))


def _run_worker(tree: Path, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
    extra = (["--only", *args.only] if args.only else []) + (["--no-native"] if args.no_native else [])
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker",
                           "--repeats", str(args.repeats), *extra], env=env, cwd=str(tree),
                          capture_output=True, text=True, check=False)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"the measurement in {tree} failed:\n{proc.stdout}\n{proc.stderr}")
    return json.loads(line[len("RESULT "):])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", default="42b09fa", help="git ref of the other version")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--only", nargs="+", default=[],
                        help="shapes whose names start so (swiping, grasping, ball)")
    parser.add_argument("--no-native", action="store_true",
                        help="do not measure the opt-in C++ extension")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.repeats, args.only, not args.no_native)
        return
    root = Path(__file__).resolve().parents[2]
    with tempfile.TemporaryDirectory(prefix="flows_before_") as tmp:
        trees = {"after": root}
        if args.before != "none":
            archive = subprocess.run(["git", "archive", args.before], cwd=root,
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
            trees = {"before": Path(tmp), "after": root}
        runs: dict[str, list[dict]] = {label: [] for label in trees}
        for _ in range(args.rounds):
            for label, tree in trees.items():
                runs[label].append(_run_worker(tree, args))
    print(f"before = {args.before}, after = this checkout; medians of {args.rounds} alternating "
          f"rounds of medians of {args.repeats} (samples: of {3 * args.repeats}); CPU ms")
    for label in runs:
        for key in runs[label][0]:
            variant, shape = key.split("|")
            med = {q: statistics.median(r[key][q] for r in runs[label])
                   for q in ("m_step_ms", "sample_ms")}
            ref = f"default|{shape}"
            ratio = ""
            if label == "after" and "before" in runs and ref in runs["before"][0]:
                before = {q: statistics.median(r[ref][q] for r in runs["before"])
                          for q in ("m_step_ms", "sample_ms")}
                ratio = (f"   after/before: M-step {med['m_step_ms'] / before['m_step_ms']:.2f}x, "
                         f"sample {med['sample_ms'] / before['sample_ms']:.2f}x")
            ops = runs[label][0][key]
            print(f"  {label:6s} {variant:10s} {shape:20s} M-step {med['m_step_ms']:8.2f}   "
                  f"sampled action {med['sample_ms']:7.2f}{ratio}   tensor ops: M-step "
                  f"{ops['m_step_ops']}, sampled action {ops['sample_ops']}")


if __name__ == "__main__":
    main()
