"""The pose history a job's scene steps through, without viser.

One :class:`Step` per pose the pipeline reported (the input, the coarse estimates, each fine iteration,
the final pose), which step is shown, whether the view follows new steps, each step's error against the
ground truth, and the fine stage's loss rows. :class:`app.scene.JobScene` draws what it holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from gegs import metrics


@dataclass
class Step:
    """One entry of the pose history the slider walks."""

    label: str
    T: np.ndarray  # (4, 4) src -> tgt
    iteration: int = 0  # fine iteration (0 before the fine stage)
    renders: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    loss_total: float | None = None


def _nan(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return f


def _finite(v: Any) -> float | None:
    f = _nan(v)
    return f if np.isfinite(f) else None


def coarse_label(method: str, n_inliers: int, kept: bool | None) -> str:
    """A CoarsePose's step label; a Gaussian step whose pose was not kept says so (its seed pose is shown)."""
    label = {"gaussian": "coarse (Gaussian registration, eq. 6-9)"}.get(method, f"coarse ({method})")
    if kept is False:  # shown as what happened: the step ran, its pose was not kept
        label += " - not kept (no tighter than its seed; seed pose shown)"
    return f"{label}: {n_inliers} inliers"


class StepHistory:
    """The steps, the shown one (``shown``, -1 before any), ``follow`` (show each new step as it
    arrives, until the user picks an earlier one), ``T_gt`` (with it every step has an error) and the
    fine stage's loss rows ``(iteration, total, photo, geo)``, NaN where a term was not computed."""

    def __init__(self) -> None:
        self.steps: list[Step] = []
        self.shown = -1
        self.follow = True
        self.T_gt: np.ndarray | None = None
        self.losses: list[tuple[int, float, float, float]] = []

    def __len__(self) -> int:
        return len(self.steps)

    def add(self, step: Step) -> int | None:
        """Append ``step``; returns the index to show now (the new last one) when following, else None."""
        self.steps.append(step)
        return len(self.steps) - 1 if self.follow else None

    def choose(self, k: int) -> None:
        """The user picked step ``k``: new steps are followed again only when ``k`` is the last one."""
        self.follow = k >= len(self.steps) - 1

    def show(self, k: int) -> tuple[int, Step]:
        """Make step ``k`` (clipped into range) the shown one; returns ``(k, step)``. ``IndexError``
        while there are no steps."""
        if not self.steps:
            raise IndexError("the scene has no steps yet")
        k = int(np.clip(k, 0, len(self.steps) - 1))
        step = self.steps[k]
        self.shown = k
        return k, step

    @property
    def current(self) -> Step | None:
        return self.steps[self.shown] if 0 <= self.shown < len(self.steps) else None

    def pose(self) -> np.ndarray:
        """The shown step's pose (the identity before any step)."""
        step = self.current
        return step.T if step is not None else np.eye(4)

    def labels(self) -> list[str]:
        return [s.label for s in self.steps]

    def error(self, step: Step) -> tuple[float, float] | None:
        """(RRE deg, RTE cm) of a step's pose when the ground truth is known, so a step that makes the
        pose worse shows at once."""
        if self.T_gt is None:
            return None
        return float(metrics.rre(step.T, self.T_gt)), float(metrics.rte(step.T, self.T_gt) * 100)

    def errors(self) -> list[tuple[float, float] | None]:
        return [self.error(s) for s in self.steps]

    def renders_for(self, step: Step) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
        """``step``'s renders; for a step without any (before the fine stage, the final pose) those of the
        nearest step at or before the shown one that has some."""
        if step.renders is not None:
            return step.renders
        for s in reversed(self.steps[: self.shown + 1]):
            if s.renders:
                return s.renders
        return None

    def ends_elsewhere(self, T: Any) -> bool:
        """Whether a run's final pose ``T`` differs from the last step's (then it is one more step)."""
        return T is not None and bool(self.steps) and not np.allclose(np.asarray(T, np.float64), self.steps[-1].T)

    def final_step(self, T: Any, polished: bool, coarse_kept: bool = False) -> Step:
        """The run's final pose as a step (at the last step's fine iteration): the coarse pose when the
        refinement slid off the matches (``details.fine.kept_coarse``), the colored-ICP polish's pose when
        it was kept, else the best iterate."""
        label = ("final (the coarse pose: the refinement left the matches)" if coarse_kept
                 else "final (1 cm colored-ICP polish, kept)" if polished else "final (best iterate)")
        return Step(label, np.asarray(T, np.float64), self.steps[-1].iteration)

    def add_loss(self, iteration: int, total: Any, photo: Any, geo: Any) -> None:
        self.losses.append((int(iteration), _nan(total), _nan(photo), _nan(geo)))

    def loss_table(self) -> tuple[np.ndarray, list[int]] | None:
        """The loss rows as an (n, 4) array and the columns to plot: the iteration and each term that was
        computed at every iteration (a series holding NaN draws nothing). None before the fine stage."""
        if not self.losses:
            return None
        a = np.asarray(self.losses, np.float64)
        return a, [0] + [i for i in (1, 2, 3) if np.isfinite(a[:, i]).all()]
