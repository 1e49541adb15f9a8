"""Fit every model tiny on CUDA and check that it trains, predicts, saves and loads there and
across devices. Exits non-zero on any failure; on a machine without CUDA it says so and exits 0.

Run from the repository root::

    python -m cgp_gpytorch_tasks.benchmarks.gpu_check [--device cuda:0]

For each of ``ExactGPPolicy``, ``SparseOMGP``, ``NGGP`` and ``CGPFlow`` (small nets, loose
tolerances, a few training steps, N = 64 two-mode points):

1. fit on the GPU; every parameter and buffer stays there;
2. ``predict``: ``log_prob`` and ``sample`` on the GPU and finite, their shapes the contract's;
3. ``save`` / ``cg.load(path, map_location=<gpu>)``: the same log-densities;
4. across devices: the GPU-trained checkpoint loaded on the CPU, and a CPU-trained one loaded on
   the GPU, each predicting what the original predicts (to float32 round-off: the flow nets run
   in float32);
5. the flow models move no tensor to the CPU: no torch call of an M-step (objective and
   backward) or of a prediction turns a CUDA tensor into a CPU tensor of more than one element
   (the solver's step control reads one scalar error ratio per step).

Prints one line per check with its seconds, and a summary.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch
from torch.overrides import TorchFunctionMode

#: (class name, constructor options, fit options)
MODELS = (
    ("ExactGPPolicy", {}, {"steps": 5}),
    ("SparseOMGP", {"num_modes": 2, "num_inducing": 8}, {"rounds": 1, "m_steps": 5}),
    ("NGGP", {"hidden_dims": (8, 8), "rtol": 1e-3, "atol": 1e-3}, {"steps": 5}),
    ("CGPFlow", {"num_modes": 2, "num_inducing": 8, "hidden_dims": (8, 8), "rtol": 1e-3,
                 "atol": 1e-3}, {"rounds": 1, "m_steps": 5}),
)


def _data(device, n: int = 64):
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1
    sign = torch.where(torch.rand(n, 1, generator=gen, dtype=torch.float64) < 0.5, 1.0, -1.0)
    y = sign * x + 0.05 * torch.randn(n, 1, generator=gen, dtype=torch.float64)
    return x.to(device), y.to(device)


def _on(module, device) -> list[str]:
    """Names of the parameters and buffers of ``module`` not on ``device``."""
    dev = torch.device(device)
    tensors = list(module.named_parameters()) + list(module.named_buffers())
    return [name for name, t in tensors if t.device.type != dev.type]


def _predictions(model, x, y):
    """``(samples [3, n, D], log_prob(y) [n])`` of ``model.predict(x)``."""
    with torch.no_grad():
        pred = model.predict(x)
        return pred.sample(torch.Size([3])), pred.log_prob(y)


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, (list, tuple)):
        for item in obj:
            yield from _tensors(item)
    elif isinstance(obj, dict):
        for item in obj.values():
            yield from _tensors(item)


class _HostCopies(TorchFunctionMode):
    """Records every torch call that takes a CUDA tensor and returns a CPU tensor of more than
    one element (a scalar read, ``float(t)``, returns no tensor and is not one)."""

    def __init__(self):
        super().__init__()
        self.found: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if any(t.is_cuda for t in _tensors((args, kwargs))):
            for t in _tensors(out):
                if t.device.type == "cpu" and t.numel() > 1:
                    self.found.append(getattr(func, "__name__", repr(func)))
        return out


def _host_copies(fn) -> list[str]:
    """The calls of ``fn`` that copied a CUDA tensor to the CPU."""
    with _HostCopies() as mode:
        fn()
    return mode.found


def check_model(cg, name: str, kwargs: dict, fit_kwargs: dict, device: str, tmp: Path) -> None:
    """The checks of the module's docstring for one model class on ``device``; raises
    ``AssertionError`` (or the model's own error) on the first that fails."""
    cls = getattr(cg, name)
    x, y = _data(device)
    model = cls(x, y, seed=0, **kwargs)
    cg.fit(model, progress=False, **fit_kwargs)
    stray = _on(model, device)
    assert not stray, f"after fit, not on {device}: {stray[:5]}"
    test_x, test_y = x[:7], y[:7]
    draws, lp = _predictions(model, test_x, test_y)
    assert draws.shape == (3, 7, 1) and lp.shape == (7,), (draws.shape, lp.shape)
    kind = torch.device(device).type
    assert draws.device.type == kind and lp.device.type == kind, (draws.device, lp.device)
    assert torch.isfinite(lp).all() and torch.isfinite(draws).all(), "non-finite predictions"
    path = tmp / f"{name}.pt"
    model.save(path)
    same = cg.load(path, map_location=device)
    assert not _on(same, device), f"the loaded model is not on {device}"
    torch.testing.assert_close(_predictions(same, test_x, test_y)[1], lp, rtol=1e-6, atol=1e-6)
    on_cpu = cg.load(path, map_location="cpu")
    assert not _on(on_cpu, "cpu"), "the model loaded on the CPU is not there"
    lp_cpu = _predictions(on_cpu, test_x.cpu(), test_y.cpu())[1]
    torch.testing.assert_close(lp_cpu, lp.cpu(), rtol=1e-4, atol=1e-4)
    cpu_model = cls(x.cpu(), y.cpu(), seed=0, **kwargs)
    cg.fit(cpu_model, progress=False, **fit_kwargs)
    cpu_path = tmp / f"{name}_cpu.pt"
    cpu_model.save(cpu_path)
    to_gpu = cg.load(cpu_path, map_location=device)
    assert not _on(to_gpu, device), f"the CPU checkpoint loaded on {device} is not there"
    torch.testing.assert_close(_predictions(to_gpu, test_x, test_y)[1].cpu(),
                               _predictions(cpu_model, test_x.cpu(), test_y.cpu())[1],
                               rtol=1e-4, atol=1e-4)
    if hasattr(model, "head"):  # the flow models: no tensor leaves the GPU in a solve
        model.train()
        copies = _host_copies(lambda: model.objective().backward())
        model.eval()
        copies += _host_copies(lambda: _predictions(model, test_x, test_y))
        assert not copies, f"CUDA tensors copied to the CPU in an M-step or a prediction: {copies}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda", help="the CUDA device (default: cuda)")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print(f"gpu_check: CUDA is not available here (torch {torch.__version__}, "
              f"CUDA build: {torch.version.cuda or 'none'}); nothing to check.")
        return 0
    import cgp_gpytorch as cg

    print(f"gpu_check on {torch.cuda.get_device_name(args.device)} (torch {torch.__version__})")
    failures = 0
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, kwargs, fit_kwargs in MODELS:
            t0 = time.perf_counter()
            try:
                check_model(cg, name, kwargs, fit_kwargs, args.device, Path(tmp))
            except Exception:  # noqa: BLE001 - report every model, then fail
                failures += 1
                print(f"  FAIL {name} ({time.perf_counter() - t0:.1f} s)")
                traceback.print_exc()
            else:
                print(f"  ok   {name}: fit, predict, save/load on the GPU and across devices "
                      f"({time.perf_counter() - t0:.1f} s)")
    total = time.perf_counter() - start
    print(f"gpu_check: {len(MODELS) - failures} of {len(MODELS)} models passed in {total:.1f} s")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
