"""Behaviour measures on hand-made trajectories with known answers."""

import numpy as np
import pytest

from eval.behaviour import episode_measures, summarise_measures


def _traj(cup_xyz, up=None, grip=None):
    cup = np.asarray(cup_xyz, float)[None]
    t = cup.shape[1]
    up = np.tile([0.0, 0.0, 1.0], (1, t, 1)) if up is None else np.asarray(up, float)[None]
    grip = cup + [0.0, 0.0, 0.0] if grip is None else np.asarray(grip, float)[None]
    return {"features/cup_pos": cup, "features/cup_up": up, "features/gripper_pos": grip}


def test_carried_versus_slid():
    xs = np.linspace(0, 0.3, 11)
    carried = _traj([[x, 0, 0.05 + (0.05 if 0 < i < 10 else 0.0)] for i, x in enumerate(xs)])
    slid = _traj([[x, 0, 0.05] for x in xs])
    m_c, m_s = episode_measures(carried), episode_measures(slid)
    assert m_c["lifted_fraction"][0] > 0.8
    assert m_s["lifted_fraction"][0] == 0.0
    assert m_s["cup_path_m"][0] == pytest.approx(0.3)
    assert m_s["path_efficiency"][0] == pytest.approx(1.0)


def test_detour_tilt_jerk_and_time_to_place():
    detour = _traj([[0, 0, 0.05], [0.1, 0.1, 0.05], [0.2, 0, 0.05]])
    assert episode_measures(detour)["path_efficiency"][0] == pytest.approx(0.2 / (2 * 0.1414),
                                                                          rel=1e-3)
    tipped = _traj([[0, 0, 0.05]] * 3, up=[[0, 0, 1], [0, 0.7071, 0.7071], [0, 1, 0]])
    m = episode_measures(tipped)
    assert m["max_tilt_deg"][0] == pytest.approx(90.0) and m["knocked_over"][0] == 1.0
    smooth = _traj([[0, 0, 0.05]] * 6, grip=[[0.01 * i, 0, 0.1] for i in range(6)])
    jerky = _traj([[0, 0, 0.05]] * 6, grip=[[0.01 * (i % 2), 0, 0.1] for i in range(6)])
    assert episode_measures(smooth)["gripper_jerk"][0] == pytest.approx(0.0, abs=1e-9)
    assert episode_measures(jerky)["gripper_jerk"][0] > 10.0
    arr = {**smooth, "metrics/success": np.array([[0, 0, 1, 1, 1]])}
    assert episode_measures(arr)["time_to_place_s"][0] == pytest.approx(0.3)
    never = {**smooth, "metrics/success": np.zeros((1, 5))}
    summary = summarise_measures(episode_measures(never))
    assert np.isnan(summary["time_to_place_s"])


def test_missing_field_named():
    with pytest.raises(KeyError, match="cup_up"):
        episode_measures({"features/cup_pos": np.zeros((1, 3, 3))})
