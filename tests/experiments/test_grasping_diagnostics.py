"""The grasping diagnostics of ``experiments/grasping/`` on tiny trained runs of the grasping
study."""

import numpy as np
import pytest
import torch

import cgp_gpytorch as cg
from cgp_gpytorch_tasks.grasping.reproduce import reproduce


def test_gate_diagnostics_report_a_gated_run_and_leave_its_gate_as_trained(tmp_path, capsys):
    """``python -m experiments.grasping.gate_diagnostics``: the gate's weights by number of modes and
    the held-out fits of a tiny gated run with a final gate fit; the fits start from the
    trained gate each time and put it back."""
    from cgp_gpytorch_tasks.grasping.dataset import load_dataset
    from experiments.grasping import gate_diagnostics

    reproduce("tiny", out=str(tmp_path), models=["CGP-Flow (M=2)"], mixing="state",
              gate_fit_iterations=5, progress=False, figures=False)
    assert gate_diagnostics.main([str(tmp_path), "--iterations", "0", "5"]) == 0
    printed = capsys.readouterr().out
    assert "mode(s)" in printed and printed.count("fit_gate(") == 2
    model = cg.load(str(tmp_path / "checkpoints" / "CGP-Flow_M_2_seed0.pt"))
    assert model.base.strategy.gating.fit_iterations == 5
    before = model.mixing_matrix(model.train_x)
    rows = gate_diagnostics.held_out_fit(model, [0, 5])
    assert rows[0]["iterations"] == 0 and rows[1]["fitted_rows"] >= rows[0]["fitted_rows"]
    torch.testing.assert_close(model.mixing_matrix(model.train_x), before)
    states = load_dataset(str(tmp_path / "demonstrations_seed0.npz"))["states"]
    by_modes = gate_diagnostics.weights_by_num_modes(model, states)
    assert sum(v["count"] for v in by_modes.values()) == model.num_data
    for v in by_modes.values():
        assert sum(v["gate"]) == pytest.approx(1.0) and sum(v["responsibilities"]) == pytest.approx(1.0)


def test_mode_diagnostics_flag_modes_at_removed_legs_and_bound_the_gate(tmp_path, capsys):
    """``python -m experiments.grasping.mode_diagnostics``: hand-made mode samples at the expert's legs
    and at the leg the obstacle removes are told apart, the oracle gate switches off exactly
    the latter (and then every grasp is an expert one), and a threshold that flags nothing
    leaves the success as it was, draw for draw; the command runs on a tiny trained run."""
    from cgp_gpytorch_tasks.grasping.expert import candidate_grasps, modes
    from cgp_gpytorch_tasks.grasping.scene import leg_azimuths
    from experiments.grasping import mode_diagnostics as md

    states = np.array([[10.0, leg_azimuths(10.0)[k]] for k in range(4)])  # obstacle at leg k
    actions = np.zeros((2, 4, 2, 4))
    for i, state in enumerate(states):
        grasps, _, _ = candidate_grasps(state)
        actions[:, i, 0] = modes(state)[0]  # mode 0: a leg the expert offers
        actions[:, i, 1] = grasps[i]  # mode 1: the leg the obstacle removes
    share, invalid = md.invalid_modes(states, actions)
    np.testing.assert_array_equal(share, [[0.0, 1.0]] * 4)
    weights = np.full((4, 2), 0.5)
    off = md.switch_off(weights, invalid)
    np.testing.assert_array_equal(off, [[1.0, 0.0]] * 4)
    assert md.gated_success(states, actions, off, seed=0, repeats=2) == 1.0
    _, none = md.invalid_modes(states, actions, invalid_fraction=1.0)
    assert not none.any()
    assert (md.gated_success(states, actions, md.switch_off(weights, none), seed=3)
            == md.gated_success(states, actions, weights, seed=3))
    with pytest.raises(ValueError, match="invalid_fraction"):
        md.invalid_modes(states, actions, invalid_fraction=1.5)
    with pytest.raises(ValueError, match="repeats"):
        md.gated_success(states, actions, weights, seed=0, repeats=3)

    reproduce("tiny", out=str(tmp_path), models=["CGP-Flow (M=2)"], mixing="state",
              progress=False, figures=False)
    assert md.main([str(tmp_path), "--samples", "3", "--repeats", "2", "--executions", "12"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("demonstrations at leg") == 4 and "oracle gate" in printed
    from cgp_gpytorch_tasks.grasping.dataset import load_dataset
    demos = load_dataset(str(tmp_path / "demonstrations_seed0.npz"))
    model = cg.load(str(tmp_path / "checkpoints" / "CGP-Flow_M_2_seed0.pt"))
    table = md.mode_legs(model, demos["states"], demos["actions"])
    assert table.shape == (4, 2) and table.sum() == model.num_data


def test_action_gate_starts_as_the_trained_gate_and_its_fit_lowers_the_cross_entropy(tmp_path, capsys):
    """``python -m experiments.grasping.action_gate``: the landing points are the base means pushed
    through the flow (the draws of a nearly zero-temperature policy), the zero correction is
    the trained gate, fitting it lowers the cross-entropy on its rows, bad settings are
    refused, and the command runs on a tiny trained run."""
    from experiments.grasping import action_gate as ag
    from experiments.grasping.mode_diagnostics import load_policy

    reproduce("tiny", out=str(tmp_path), models=["CGP-Flow (M=2)"], mixing="state",
              progress=False, figures=False)
    path = str(tmp_path / "checkpoints" / "CGP-Flow_M_2_seed0.pt")
    model, _, _ = load_policy(path, str(tmp_path), 0)
    x = model.train_x
    log_weights, context, landing = ag.gate_features(model, x)
    n = x.shape[0]
    assert log_weights.shape == (n, 2) and context.shape[0] == n and landing.shape == (n, 2, 4)
    with torch.no_grad():
        torch.testing.assert_close(log_weights.exp(), model.base.mixing_matrix(model.train_inputs))
        cold = model.predict(x[:7], temperature=1e-9)
        drawn = cold.component_sample(torch.Size([1]))[0]
    torch.testing.assert_close(drawn, landing[:7] * cold.scale + cold.shift, rtol=1e-4, atol=1e-4)

    r = model.responsibilities.double()
    rows = torch.arange(n)
    torch.manual_seed(11)
    expected = torch.rand(3)
    torch.manual_seed(11)
    start = ag.fit_correction((log_weights, context, landing), r, rows, 0)
    torch.testing.assert_close(torch.rand(3), expected)  # the caller's random stream is kept
    with torch.no_grad():
        torch.testing.assert_close(torch.softmax(start(log_weights, context, landing), -1),
                                   log_weights.exp())
        fitted = ag.fit_correction((log_weights, context, landing), r, rows, 20)
        before = ag.cross_entropy(start, (log_weights, context, landing), r, rows)
        assert ag.cross_entropy(fitted, (log_weights, context, landing), r, rows) < before
    # smoothing: rows of probabilities; with one neighbour each fitted row keeps its own
    smooth = ag.smoothed_responsibilities(context, r, rows[::2], 3)
    torch.testing.assert_close(smooth.sum(-1), torch.ones(n, dtype=r.dtype))
    torch.testing.assert_close(ag.smoothed_responsibilities(context, r, rows[::2], 1)[::2], r[::2])
    with pytest.raises(ValueError, match="neighbours"):
        ag.smoothed_responsibilities(context, r, rows[::2], n)
    with pytest.raises(ValueError, match="iterations"):
        ag.fit_correction((log_weights, context, landing), r, rows, -1)
    with pytest.raises(ValueError, match="l2"):
        ag.fit_correction((log_weights, context, landing), r, rows, 5, l2=-1.0)

    assert ag.main([str(tmp_path), "--iterations", "0", "5", "--l2", "0", "--samples", "3",
                    "--repeats", "2", "--executions", "12", "--neighbours", "4", "--every-fit"]) == 0
    printed = capsys.readouterr().out
    assert "chosen:" in printed and "action gate" in printed and "oracle gate" in printed
    assert printed.count("fit with") == 2  # 0 and 5 iterations
    with pytest.raises(SystemExit):  # no CGP-Flow checkpoints there
        ag.main([str(tmp_path / "checkpoints")])
    assert "no CGP-Flow checkpoints under" in capsys.readouterr().err
