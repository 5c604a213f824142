"""The scene's pose history (app/scene/history.py) on its own: no viser server is started (or imported)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from app.scene.history import Step, StepHistory, coarse_label


def _T(tx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = tx
    return T


def _img(v: int) -> np.ndarray:
    return np.full((2, 2, 3), v, np.uint8)


def test_new_steps_are_followed_until_the_user_picks_an_earlier_one():
    h = StepHistory()
    assert h.current is None and h.shown == -1 and np.array_equal(h.pose(), np.eye(4))
    with pytest.raises(IndexError):
        h.show(0)
    assert h.add(Step("input", np.eye(4))) == 0
    h.show(0)
    assert h.add(Step("coarse", _T(1.0))) == 1
    h.show(1)
    h.choose(0)  # the user went back: new steps no longer move the view
    h.show(0)
    assert not h.follow and h.add(Step("fine iteration 1", _T(2.0), 1)) is None
    assert h.shown == 0 and np.array_equal(h.pose(), np.eye(4))
    h.choose(2)  # back on the last step: following again
    assert h.follow and h.add(Step("fine iteration 2", _T(3.0), 2)) == 3
    assert h.labels() == ["input", "coarse", "fine iteration 1", "fine iteration 2"]
    assert len(h) == 4


def test_show_clips_into_range():
    h = StepHistory()
    for i in range(3):
        h.add(Step(f"s{i}", _T(float(i))))
    assert h.show(10)[0] == 2 and h.shown == 2 and h.pose()[0, 3] == 2.0
    k, step = h.show(-5)
    assert k == 0 and step.label == "s0" and h.current is step


def test_errors_need_the_ground_truth():
    h = StepHistory()
    h.add(Step("input", np.eye(4)))
    h.add(Step("coarse", _T(0.05)))
    assert h.errors() == [None, None]
    h.T_gt = _T(0.05)
    (rre0, rte0), (rre1, rte1) = h.errors()
    assert rre0 == pytest.approx(0.0, abs=1e-6) and rte0 == pytest.approx(5.0)  # cm
    assert rre1 == pytest.approx(0.0, abs=1e-6) and rte1 == pytest.approx(0.0, abs=1e-9)


def test_a_step_without_renders_shows_the_nearest_earlier_ones():
    h = StepHistory()
    r1, r2 = {"view0": (_img(1), _img(2))}, {"view0": (_img(3), _img(4))}
    h.add(Step("input", np.eye(4)))
    h.add(Step("fine iteration 1", _T(1.0), 1, r1))
    h.add(Step("fine iteration 2", _T(2.0), 2, r2))
    h.add(Step("final", _T(2.5), 2))
    h.show(3)
    assert h.renders_for(h.current) is r2
    h.show(1)
    assert h.renders_for(h.steps[3]) is r1  # searched back from the shown step, not from the step given
    h.show(0)
    assert h.renders_for(h.current) is None
    assert h.renders_for(h.steps[2]) is r2  # a step's own renders win


def test_the_final_pose_is_a_step_only_where_it_moved():
    h = StepHistory()
    assert not h.ends_elsewhere(_T(1.0))  # no step yet
    h.add(Step("fine iteration 7", _T(1.0), 7))
    assert not h.ends_elsewhere(None) and not h.ends_elsewhere(_T(1.0) + 1e-12)
    assert h.ends_elsewhere(_T(1.01).tolist())
    s = h.final_step(_T(1.01).tolist(), polished=True)
    assert s.label.startswith("final (1 cm colored-ICP polish") and s.iteration == 7 and s.T[0, 3] == 1.01
    assert h.final_step(_T(1.01), polished=False).label == "final (best iterate)"


def test_coarse_labels_say_when_a_pose_was_not_kept():
    assert coarse_label("lgr", 42, None) == "coarse (lgr): 42 inliers"
    kept = coarse_label("gaussian", 9, True)
    assert kept.startswith("coarse (Gaussian registration, eq. 6-9)") and "not kept" not in kept
    assert "not kept" in coarse_label("gaussian", 9, False)


def test_the_loss_table_plots_only_terms_computed_at_every_iteration():
    h = StepHistory()
    assert h.loss_table() is None
    h.add_loss(1, 0.5, float("nan"), 0.2)
    h.add_loss(2, "0.4", None, 0.1)  # not a number -> NaN
    a, cols = h.loss_table()
    assert a.shape == (2, 4) and cols == [0, 1, 3]  # the photometric term was never computed
    assert a[1, 1] == pytest.approx(0.4) and np.isnan(a[1, 2])


def test_the_history_imports_without_viser():
    code = "import sys, app.scene.history; print('viser' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"



def test_the_final_step_says_when_the_coarse_pose_was_kept():
    h = StepHistory()
    h.add(Step("fine iteration 7", _T(1.4), 7))
    s = h.final_step(_T(1.0), polished=True, coarse_kept=True)  # the refinement slid off the matches
    assert s.label == "final (the coarse pose: the refinement left the matches)" and s.T[0, 3] == 1.0
