"""History's summary repr and its record export."""

import math

from cgp_gpytorch import History


def test_repr_is_a_one_line_summary_not_the_records():
    h = History(objective=[float(i) for i in range(5000)], round_seconds=[1.0, 2.0],
                extras={"nfe_forward": [10, 20]}, total_seconds=3.04, total_cpu_seconds=2.96,
                best_round=1, stopped_early="no improvement")
    text = repr(h)
    assert "\n" not in text and len(text) < 250
    assert text == ("History(steps=5000, rounds=2, final_objective=4999, best_round=1, "
                    "total_seconds=3.0, total_cpu_seconds=3.0, extras=['nfe_forward'], "
                    "stopped_early='no improvement')")


def test_repr_of_an_empty_history_and_to_dict_keeps_every_record():
    h = History(total_cpu_seconds=math.nan)
    assert repr(h) == "History(steps=0, rounds=0, total_seconds=0.0, total_cpu_seconds=nan)"
    h.record_extra("nfe_forward", 7)
    assert h.to_dict()["extras"] == {"nfe_forward": [7]}
    assert set(h.to_dict()) >= {"objective", "e_step_bounds", "round_seconds", "best_round"}
