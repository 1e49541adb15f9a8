"""Benchmark of one training step (an M-step of the EM models, a step of the MLE ones) at the three
tasks' shapes, this working tree against an earlier commit, measured in one run.

    python tasks/benchmarks/m_step_bench.py [--before 42b09fa] [--repeats 3] [--steps 15]
        [--min-seconds 1.0] [--only ball-OMGP ...] [--native] [--before-kernel-off]

The package of the commit ``--before`` is extracted (``git archive``) into a temporary folder;
every configuration is then timed in fresh subprocesses, alternating between that package and
this tree's (``--repeats`` times each), so both see the same machine load. A subprocess builds
the model on synthetic data of the task's shape, runs the E-step (EM models), and times
the step that :func:`cgp_gpytorch.fit` takes (``_Trainer._step``: objective, backward, gradient
check, Adam) after two warm-up steps, on one torch thread: at least ``--steps`` steps and at
least ``--min-seconds`` of them. Each step is timed in process CPU seconds (robust to the
time-slicing of a shared machine). Printed: the median step time of each side over all its
steps and the ratio after / before.

Shapes (the quick presets' models; the flows start at the identity, as in training):

* ball-shooting: N = 100, Dx = 1, D = 1; OMGP M = 3; CGP-Flow M = 2, cCNF 3 x 64 at 1e-4;
  GP and NGGP (3 x 64 at 1e-4);
* object-swiping: N = 250, Dx = 10, D = 2; CGP-Flow M = 3 and NGGP, cCNF 3 x 8 at 1e-2;
* grasping: N = 2000, Dx = 2, D = 4; OMGP M = 3 and CGP-Flow M = 2 (cCNF 2 x 64 at 1e-3) on
  mini-batches of 256, and the OMGP full-batch.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time

CONFIGS = {
    "ball-GP": {"shape": (100, 1, 1), "model": "ExactGPPolicy", "kwargs": {}, "lr": 0.05},
    "ball-OMGP": {"shape": (100, 1, 1), "model": "SparseOMGP",
                  "kwargs": {"num_modes": 3, "noise_std": 0.05}, "lr": 0.01},
    "ball-NGGP": {"shape": (100, 1, 1), "model": "NGGP",
                  "kwargs": {"hidden_dims": (64, 64, 64), "rtol": 1e-4, "atol": 1e-4}, "lr": 5e-3},
    "ball-CGPFlow": {"shape": (100, 1, 1), "model": "CGPFlow",
                     "kwargs": {"num_modes": 2, "hidden_dims": (64, 64, 64), "rtol": 1e-4,
                                "atol": 1e-4}, "lr": 5e-3},
    "swiping-NGGP": {"shape": (250, 10, 2), "model": "NGGP",
                     "kwargs": {"hidden_dims": (8, 8, 8), "rtol": 1e-2, "atol": 1e-2}, "lr": 1e-2},
    "swiping-CGPFlow": {"shape": (250, 10, 2), "model": "CGPFlow",
                        "kwargs": {"num_modes": 3, "hidden_dims": (8, 8, 8), "rtol": 1e-2,
                                   "atol": 1e-2}, "lr": 1e-2},
    "grasping-OMGP": {"shape": (2000, 2, 4), "model": "SparseOMGP",
                      "kwargs": {"num_modes": 3, "noise_std": 0.02}, "lr": 1e-2, "batch_size": 256},
    "grasping-OMGP-full": {"shape": (2000, 2, 4), "model": "SparseOMGP",
                           "kwargs": {"num_modes": 3, "noise_std": 0.02}, "lr": 1e-2},
    "grasping-CGPFlow": {"shape": (2000, 2, 4), "model": "CGPFlow",
                         "kwargs": {"num_modes": 2, "noise_std": 0.02, "base_lr_ratio": 1.0,
                                    "hidden_dims": (64, 64), "rtol": 1e-3, "atol": 1e-3},
                         "lr": 5e-3, "batch_size": 256},
}


def _data(n, dx, d, seed=0):
    import torch

    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dx, generator=gen, dtype=torch.float64) * 2 - 1
    branch = torch.randint(0, 3, (n, 1), generator=gen).to(torch.float64) - 1.0
    slopes = torch.linspace(0.5, 1.5, d, dtype=torch.float64)
    y = branch + torch.sin(x[:, :1] * 3 * slopes) * branch + 0.05 * torch.randn(
        n, d, generator=gen, dtype=torch.float64)
    return x, y


def child(name: str, steps: int, min_seconds: float) -> None:
    """Time ``steps`` training steps of configuration ``name`` with the importable package."""
    import torch

    import cgp_gpytorch as cg
    from cgp_gpytorch.training.loop import _adam, _Trainer

    torch.set_num_threads(1)
    if os.environ.get("CGP_BENCH_NATIVE") == "1":  # --native: this version's opt-in C++ solver
        cg.settings.native_solver(True).__enter__()  # for the rest of this child process
    if os.environ.get("CGP_BENCH_KERNEL_OFF") == "1":  # --before-kernel-off (a version that has it)
        cg.settings.native_dynamics(False).__enter__()
    config = CONFIGS[name]
    x, y = _data(*config["shape"])
    model = getattr(cg, config["model"])(x, y, **config["kwargs"])
    if model.training_procedure == "em":
        with torch.no_grad():
            model.e_step()
    opts = dict(model.fit_defaults)
    opts.update(batch_size=config.get("batch_size"), full_batch_rounds=0, seed=0, keep_best=False,
                lr=config["lr"], optimizer="adam")
    trainer = _Trainer(model, opts, False, None, 600.0, None)
    model.train()
    optimizer = _adam(model.parameter_groups(config["lr"]))
    last_good = model.snapshot()
    times = []
    step = 0
    while step < steps + 2 or sum(times[2:]) < min_seconds:
        start = time.process_time()
        trainer._step(optimizer, last_good, 0, step)
        times.append(time.process_time() - start)
        step += 1
        if step >= 5000:
            break
    print(json.dumps({"package": cg.__file__, "seconds": times[2:]}))


def _extract(rev: str, root: str, into: str) -> None:
    archive = os.path.join(into, "tree.tar")
    subprocess.run(["git", "archive", "--format=tar", "-o", archive, rev, "cgp_gpytorch"],
                   cwd=root, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")


def _run_child(tree: str, name: str, steps: int, min_seconds: float,
               native: bool = False, kernel_off: bool = False) -> list[float]:
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1",
               CGP_BENCH_NATIVE="1" if native else "0",
               CGP_BENCH_KERNEL_OFF="1" if kernel_off else "0")
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", name,
                          "--steps", str(steps), "--min-seconds", str(min_seconds)], cwd=tree, env=env, check=True,
                         capture_output=True, text=True).stdout
    record = json.loads(out.strip().splitlines()[-1])
    if not os.path.abspath(record["package"]).startswith(os.path.abspath(tree)):
        raise RuntimeError(f"the subprocess imported {record['package']}, not the package in {tree}")
    return record["seconds"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", default="42b09fa", help="the commit to compare against")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=15)
    parser.add_argument("--min-seconds", type=float, default=1.0)
    parser.add_argument("--only", nargs="+", choices=sorted(CONFIGS), default=None)
    parser.add_argument("--native", action="store_true",
                        help="time the working tree with its opt-in C++ solver "
                             "(cg.settings.native_solver; the [native] extra)")
    parser.add_argument("--before-kernel-off", action="store_true",
                        help="time the --before version with its C++ flow kernel off "
                             "(cg.settings.native_dynamics(False), for versions that have it): "
                             "both sides then solve the flow with tensor operations")
    parser.add_argument("--child", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.steps, args.min_seconds)
        return
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=os.path.dirname(
        os.path.abspath(__file__)), check=True, capture_output=True, text=True).stdout.strip()
    names = args.only or list(CONFIGS)
    with tempfile.TemporaryDirectory() as before:
        _extract(args.before, root, before)
        print(f"before: {args.before} (extracted"
              f"{', its C++ flow kernel off' if args.before_kernel_off else ''}), "
              f"after: the working tree at {root}{' with its opt-in C++ solver' if args.native else ''}")
        print(f"{'configuration':22s} {'before ms':>10s} {'after ms':>10s} {'after/before':>13s}"
              "   (CPU ms per step, medians)")
        for name in names:
            runs = {"before": [], "after": []}
            for _ in range(args.repeats):
                runs["before"] += _run_child(before, name, args.steps, args.min_seconds,
                                             kernel_off=args.before_kernel_off)
                runs["after"] += _run_child(root, name, args.steps, args.min_seconds,
                                            native=args.native)
            b, a = (statistics.median(runs[k]) for k in ("before", "after"))
            print(f"{name:22s} {1e3 * b:10.2f} {1e3 * a:10.2f} {a / b:13.3f}", flush=True)


if __name__ == "__main__":
    main()
