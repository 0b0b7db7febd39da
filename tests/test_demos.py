"""Expert demonstrations: recorded with the scripted policy, saved and loaded with metadata."""

import numpy as np
import pytest

from trend_core.demos import Demos, collect_demos


def test_demos_succeed_and_round_trip_through_a_file(tmp_path):
    demos = collect_demos("button-press-v3", 1, seed=5)
    assert demos.successes == [True] and len(demos.actions[0]) == 500
    assert np.abs(demos.actions[0]).max() <= 1.0
    path = tmp_path / "bp.demos"
    demos.save(path)
    back = Demos.load(path, "button-press-v3")
    assert back.seeds == demos.seeds and back.task == "button-press-v3"
    np.testing.assert_array_equal(back.obs[0], demos.obs[0])
    np.testing.assert_array_equal(back.actions[0], demos.actions[0])
    t = back.transitions()
    assert t["obs"].shape == (500, 39) and t["act"].shape == (500, 4)
    np.testing.assert_array_equal(t["next_obs"][:-1], t["obs"][1:])


def test_loading_demos_of_another_task_is_refused(tmp_path):
    path = tmp_path / "bp.npz"
    collect_demos("button-press-v3", 1, seed=5).save(path)
    with pytest.raises(ValueError, match="button-press-v3"):
        Demos.load(path, "hammer-v3")
