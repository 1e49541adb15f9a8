"""The expert: mode look-up between grid points, sampling, and its success in the simulator."""

import numpy as np
import pytest

from cgp_gpytorch_tasks.ball_shooting.expert import Expert, Mode
from cgp_gpytorch_tasks.ball_shooting.simulate import simulate_shots


@pytest.fixture(scope="module")
def expert():
    return Expert()


def test_rule_for_the_mode_count_changing_between_grid_points(expert):
    # between x0 = 8.0 (far-wall L 1.0 deg wide) and 8.5 (no L): the L mode is dropped
    assert [m.path for m in expert.modes(8.2)] == ["R", "D"]
    assert [m.path for m in Expert(min_width_deg=0.5).modes(8.0)] == ["R", "D", "L"]
    # nearest-neighbour look-up instead copies the nearer grid point
    near = Expert(interpolation="nearest")
    assert near.modes(4.2) == near.modes(4.0) and near.modes(4.3) == near.modes(4.5)


def test_mode_counts_and_labels(expert):
    def labels(x):
        return [m.path for m in expert.modes(x)]

    assert labels(0.0) == ["R", "L"]
    assert labels(5.0) == ["R", "D", "L"]
    assert labels(10.0) == ["R", "D"]
    assert labels(-10.0) == ["D", "L"]
    assert labels(3.75) == ["R", "L"]  # D only at the 4.0 neighbour (1.6 deg there): dropped
    assert all(m.width >= 2.0 for x in np.linspace(-15, 15, 121) for m in expert.modes(x))


def test_grid_points_give_the_table_rows(expert):
    for i in (0, 20, 30, 41, 60):
        want = [m for m in expert.grid_modes(i) if m.width >= 2.0]
        assert expert.modes(expert.x_grid[i]) == sorted(want, key=lambda m: m.lo)


def test_linear_interpolation_of_the_edges(expert):
    i = 43  # x0 = 6.5 .. 7.0 has the same labels at both ends
    w = 0.25
    x = (1 - w) * expert.x_grid[i] + w * expert.x_grid[i + 1]
    left = {m.path: m for m in expert.grid_modes(i)}
    right = {m.path: m for m in expert.grid_modes(i + 1)}
    got = expert.modes(x)
    assert [m.path for m in got] == ["R", "D", "L"]
    for m in got:
        assert m.lo == pytest.approx((1 - w) * left[m.path].lo + w * right[m.path].lo)
        assert m.hi == pytest.approx((1 - w) * left[m.path].hi + w * right[m.path].hi)


@pytest.mark.parametrize("interpolation", ["linear", "nearest"])
def test_off_grid_mode_centres_succeed_in_the_simulator(interpolation):
    e = Expert(interpolation=interpolation)
    # off-grid points, several near the mode-count changes (|x0| ~ 4 and ~ 8 cm)
    xs = [-13.37, -8.2, -7.8, -4.3, -1.1, 0.2, 3.9, 4.2, 4.4, 6.6, 7.7, 9.9, 14.8]
    sx, sa, sp = [], [], []
    for x in xs:
        for m in e.modes(x):
            sx.append(x), sa.append(m.centre), sp.append(m.path)
    r = simulate_shots(sx, sa)
    assert list(r.path[r.success]) == list(np.array(sp)[r.success])
    assert r.success.all(), [(x, a) for x, a, ok in zip(sx, sa, r.success, strict=True) if not ok]


def test_expert_success_at_one_degree_noise():
    e = Expert(noise_deg=1.0)
    rng = np.random.default_rng(7)
    xs = rng.uniform(-15, 15, 100)
    a, paths = e.sample_with_paths(xs, rng=rng)
    r = simulate_shots(xs, a)
    assert r.success.mean() >= 0.97
    assert (r.path[r.success] == paths[r.success]).all()


def test_sampling_is_uniform_over_modes_and_gaussian_around_centres(expert):
    rng = np.random.default_rng(0)
    a, p = expert.sample_with_paths(np.full(3000, 5.0), rng=rng, noise_deg=1.0)
    modes = {m.path: m for m in expert.modes(5.0)}
    for label in ("R", "D", "L"):
        sel = p == label
        assert abs(sel.mean() - 1 / 3) < 0.03
        dev = a[sel] - modes[label].centre
        assert abs(dev.mean()) < 0.1 and abs(dev.std() - 1.0) < 0.07
    a0 = expert.sample(np.full(50, 5.0), rng=rng, noise_deg=0.0)
    assert set(np.round(a0, 9)) <= {round(m.centre, 9) for m in modes.values()}


def test_sampling_is_deterministic_under_a_seed():
    xs = np.linspace(-15, 15, 20)
    a1 = Expert(seed=3).sample(xs)
    a2 = Expert(seed=3).sample(xs)
    a3 = Expert(seed=4).sample(xs)
    assert np.array_equal(a1, a2) and not np.array_equal(a1, a3)
    e = Expert()
    assert np.array_equal(e.sample(xs, rng=np.random.default_rng(9)),
                          e.sample(xs, rng=np.random.default_rng(9)))


def test_call_returns_an_env_action(expert):
    act = expert(np.array([2.0], dtype=np.float32))
    assert act.shape == (1,) and act.dtype == np.float32 and 0 <= act[0] <= 180


def test_mode_properties():
    m = Mode("R", 40.0, 46.0)
    assert m.centre == 43.0 and m.width == 6.0


@pytest.mark.parametrize(
    "kwargs, name",
    [(dict(noise_deg=-1.0), "noise_deg"), (dict(min_width_deg=np.nan), "min_width_deg"),
     (dict(interpolation="cubic"), "interpolation"), (dict(table={"x": []}), "table"),
     (dict(table="/nonexistent/table.json"), "table")],
)
def test_bad_constructor_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Expert(**kwargs)


@pytest.mark.parametrize("x0", [15.5, -20.0, np.nan, "left"])
def test_bad_x0(expert, x0):
    with pytest.raises(ValueError, match="x0"):
        expert.modes(x0)


def test_bad_rng(expert):
    with pytest.raises(ValueError, match="rng"):
        expert.sample([0.0], rng=42)
