"""A trivial adaptation method: learns nothing, plans the straight line from start to goal.

The floor every method should beat: it ignores the correction, so it meets the preference only
where the straight path happens to. It shows the whole method contract in a few lines.
"""
from __future__ import annotations

from typing import Sequence

from policies.baselines import AdaptationMethod, AdaptReport, Budget, PlanningScene
from policies.planning.trajopt import Trajectory, straight_line


class StraightLine(AdaptationMethod):
    name = "my_straight"
    n_perturbations = 1  # corrections it is given (it reads none of them)
    WORK_COST_S = {}  # no work units: adaptation is free

    def adapt(self, scene: PlanningScene, perturbations: Sequence, budget: Budget) -> AdaptReport:
        self._check_perturbations(perturbations)
        return AdaptReport.of("none", 0.0, 0.0, 0, budget)

    def plan(self, scene: PlanningScene) -> Trajectory:
        # TCP poses, world frame, metres; `scene.steps` waypoints from scene.start to scene.goal
        return straight_line(scene.start, scene.goal, scene.steps)
