"""The reward mechanism (RM) of the paper, ours with costs on known collisions and on wrong Dones, and the sparse
baseline reward."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

STEP_PENALTY = -0.01
EXPLORATION_BONUS = 0.01
APPROACH_BONUS = 0.01
COLLISION_PENALTY = -0.01
AVOIDANCE_BONUS = 0.02
SUCCESS_REWARD = 5.0
REPEAT_COLLISION_PENALTY = -0.1  # ours: a bump into an obstacle the IOM already holds
WRONG_DONE_PENALTY = -1.0  # ours: a Done without the target visible
MASKED_WRONG_DONE_PENALTY = -2.0  # ours: the same for a policy with the known-blocked mask


@dataclass(frozen=True)
class StepOutcome:
    """What one step did, as the reward functions need it.

    :param moved: a MoveAhead changed the agent's position.
    :param collided: a MoveAhead was blocked.
    :param success: Done was issued with the target visible.
    :param target_found: the target had entered the target memory before this step.
    :param approached: the distance to the nearest target instance decreased.
    :param escaped_obstacle: a MoveAhead succeeded from a position whose IOM row holds an impassable heading.
    :param repeated_collision: a MoveAhead was blocked at a position and heading that the IOM already held as
        impassable.
    :param stopped: Done was issued (a success or not).
    """

    moved: bool
    collided: bool
    success: bool
    target_found: bool
    approached: bool
    escaped_obstacle: bool
    repeated_collision: bool = False
    stopped: bool = False


def iom_reward(outcome: StepOutcome) -> float:
    """The paper's RM: the six terms below, summed."""
    reward = STEP_PENALTY  # 1. every step costs
    if outcome.moved and not outcome.target_found:
        reward += EXPLORATION_BONUS  # 2. explore: move forward while the target is not found yet
    if outcome.target_found and outcome.approached:
        reward += APPROACH_BONUS  # 3. approach the found target
    if outcome.collided:
        reward += COLLISION_PENALTY  # 4. bump into an obstacle
    if outcome.escaped_obstacle:
        reward += AVOIDANCE_BONUS  # 5. get past a known obstacle
    if outcome.success:
        reward += SUCCESS_REWARD  # 6. succeed
    return reward


def iom_repeat_reward(outcome: StepOutcome) -> float:
    """Ours (docs/method.md, "Known collisions"): the paper's RM, and a bump that repeats one the IOM holds
    costs ``REPEAT_COLLISION_PENALTY`` more."""
    return iom_reward(outcome) + (REPEAT_COLLISION_PENALTY if outcome.repeated_collision else 0.0)


def iom_repeat_done_reward(outcome: StepOutcome) -> float:
    """Ours (docs/method.md, "Wrong Dones"): :func:`iom_repeat_reward`, and a Done without success costs
    ``WRONG_DONE_PENALTY`` more."""
    return _with_wrong_done_cost(outcome, WRONG_DONE_PENALTY)


def iom_repeat_done2_reward(outcome: StepOutcome) -> float:
    """Ours (docs/method.md, "The known-blocked mask"): :func:`iom_repeat_reward`, and a Done without success
    costs ``MASKED_WRONG_DONE_PENALTY`` more: with the mask, -1 left more wrong Dones than without it."""
    return _with_wrong_done_cost(outcome, MASKED_WRONG_DONE_PENALTY)


def _with_wrong_done_cost(outcome: StepOutcome, penalty: float) -> float:
    wrong_done = outcome.stopped and not outcome.success
    return iom_repeat_reward(outcome) + (penalty if wrong_done else 0.0)


def sparse_reward(outcome: StepOutcome) -> float:
    """The baseline: a step penalty and the success reward only."""
    return STEP_PENALTY + (SUCCESS_REWARD if outcome.success else 0.0)


REWARDS: dict[str, Callable[[StepOutcome], float]] = {
    "iom": iom_reward,
    "iom_repeat": iom_repeat_reward,
    "iom_repeat_done": iom_repeat_done_reward,
    "iom_repeat_done2": iom_repeat_done2_reward,
    "sparse": sparse_reward,
}
