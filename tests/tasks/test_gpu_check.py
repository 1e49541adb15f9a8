"""The CUDA check script: its no-CUDA exit and its checks, run on the CPU."""

from __future__ import annotations

import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.benchmarks import gpu_check


def test_without_cuda_it_says_so_and_exits_0(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gpu_check.main([]) == 0
    assert "CUDA is not available" in capsys.readouterr().out


def test_the_checks_pass_on_the_cpu(tmp_path):
    for name, kwargs, fit_kwargs in gpu_check.MODELS:
        gpu_check.check_model(cg, name, kwargs, fit_kwargs, "cpu", tmp_path)


def test_a_host_copy_of_a_cuda_tensor_is_found():
    class FakeCuda(torch.Tensor):  # a CPU tensor that reports itself as on CUDA
        @property
        def is_cuda(self):
            return True

    x = torch.randn(4).as_subclass(FakeCuda)
    found = gpu_check._host_copies(lambda: torch.mul(x, 2))
    assert found
    assert not gpu_check._host_copies(lambda: float(x.sum()))
