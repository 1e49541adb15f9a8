"""Sampling a policy's actions where one draw's solve may fail: the others are kept."""

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.evaluation.sampling import sample_actions_or_nan


class FlakyPolicy:
    """Actions ``x[:, :2] + noise``; a batch holding a state with ``x[:, 2] > 0`` fails its
    "solve" as a flow's sample would, and a state with ``x[:, 2] < -1`` samples NaN."""

    num_outputs = 2

    def __init__(self):
        self.calls = []

    def predict(self, x):
        self.calls.append(len(x))

        class Dist:
            def sample(self):
                if bool((x[:, 2] > 0).any()):
                    raise cg.SolverError("non-finite values in the dynamics")
                a = x[:, :2] + 0.01 * torch.randn(len(x), 2, dtype=x.dtype)
                return torch.where((x[:, 2:3] < -1).expand(-1, 2), float("nan"), a)

        return Dist()


def _states(marks):
    x = torch.zeros(len(marks), 3, dtype=torch.float64)
    x[:, 0] = torch.arange(len(marks), dtype=torch.float64)
    x[:, 2] = torch.tensor(marks, dtype=torch.float64)
    return x


def test_a_batch_that_samples_is_one_call_and_the_plain_sample():
    policy, x = FlakyPolicy(), _states([0.0, -0.5, 0.0])
    torch.manual_seed(3)
    actions, failed = sample_actions_or_nan(policy, x)
    torch.manual_seed(3)
    direct = (x[:, :2] + 0.01 * torch.randn(3, 2, dtype=torch.float64)).numpy()
    assert policy.calls == [3] and not failed.any()
    np.testing.assert_array_equal(actions, direct)


def test_a_failing_batch_is_sampled_row_by_row_and_only_the_failing_rows_are_nan():
    policy, x = FlakyPolicy(), _states([0.0, 1.0, 0.0, -2.0, 0.0])
    torch.manual_seed(0)
    actions, failed = sample_actions_or_nan(policy, x)
    assert policy.calls == [5, 1, 1, 1, 1, 1]
    assert failed.tolist() == [False, True, False, True, False]  # the solve's failure, then NaN
    assert np.isnan(actions[failed]).all() and actions.shape == (5, 2)
    np.testing.assert_allclose(actions[~failed], x[~torch.as_tensor(failed), :2].numpy(), atol=0.1)
    torch.manual_seed(0)
    again, _ = sample_actions_or_nan(FlakyPolicy(), x)
    np.testing.assert_array_equal(again, actions)  # deterministic given the seed


def test_every_row_failing_still_gives_the_batch_shape():
    actions, failed = sample_actions_or_nan(FlakyPolicy(), _states([1.0, 2.0]))
    assert failed.all() and actions.shape == (2, 2) and np.isnan(actions).all()


def test_a_bad_batch_shape_is_refused():
    with pytest.raises(ValueError, match="`x`"):
        sample_actions_or_nan(FlakyPolicy(), torch.zeros(3))
