"""A live AI2-THOR scene behind the :class:`Scene` protocol.

* States: every pose (reachable grid position from ``GetReachablePositions``, 8 headings, the
  configured horizons), numbered (position, heading, horizon) as in the embedded simulator. The grid
  is kept in Python: MoveAhead is sent with ``moveMagnitude`` 0.25 (0.25 * sqrt 2 diagonally) and
  ``snapToGrid=False``, and succeeds when Unity lands within ``POSITION_TOLERANCE`` and
  ``ANGLE_TOLERANCE`` of the pose ahead, which is then snapped exactly (landing farther off is
  undone, a failure); an action whose target pose is off the grid or beyond the horizons fails in
  Python, without a Unity call. Done is never sent to Unity.
* Perception of a state (read once, then cached: navigation does not change the scene): visibility
  from the objects' ``visible`` metadata; detections from ``instance_detections2D`` (every target
  instance with pixels in the frame, confidence 1, the largest box per category, divided by the
  frame size); image features from the frame encoder.
* Optimal path length: ``GetShortestPath`` to the category (``get_shortest_path_to_object_type``),
  converted to the offline state count (:func:`path_in_states`).
* Start states: every state of a category present in the scene (visibility from a state is only
  known once the state has been rendered).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np

from iomnav_sb3.constants import (
    ACTIONS,
    CATEGORY_INDEX,
    DONE,
    GRID_SIZE,
    HORIZON_STEP,
    LOOK_DOWN,
    LOOK_UP,
    MOVE_AHEAD,
    NUM_CATEGORIES,
    NUM_HEADINGS,
    ROTATE_LEFT,
    ROTATE_RIGHT,
    ROTATION_STEP,
    TARGET_CATEGORIES,
)
from iomnav_sb3.envs.offline.format import grid_key, next_pose
from iomnav_sb3.envs.scene_graph import UNREACHABLE
from iomnav_sb3.envs.scenes import parse_scene
from iomnav_sb3.envs.thor.encoders import FrameEncoder, make_encoder
from iomnav_sb3.envs.thor.runtime import ThorConfig, start_controller

POSITION_TOLERANCE = 0.05  # metres: how far off the grid point an action may land (then snapped)
ANGLE_TOLERANCE = 5.0  # degrees, for yaw and horizon
_DEGREES = {ROTATE_LEFT: ROTATION_STEP, ROTATE_RIGHT: ROTATION_STEP, LOOK_DOWN: HORIZON_STEP, LOOK_UP: HORIZON_STEP}


class ThorError(RuntimeError):
    """The player answered something the backend cannot use."""


@dataclass
class Perception:
    """What the agent perceives at one state."""

    visible: np.ndarray  # (C,) bool
    detection: np.ndarray  # (C, 5) float32
    image: np.ndarray
    visible_objects: frozenset[str]


def _turns(heading: int, wanted: int) -> tuple[int, int]:
    """Fewest 45-degree turns from ``heading`` to ``wanted`` (degrees) and the first turn action."""
    steps = ((wanted - heading) // ROTATION_STEP) % NUM_HEADINGS
    return (steps, ROTATE_RIGHT) if steps <= NUM_HEADINGS // 2 else (NUM_HEADINGS - steps, ROTATE_LEFT)


def _area(box: np.ndarray) -> float:
    return float((box[2] - box[0]) * (box[3] - box[1]))


def _heading(dx: float, dz: float) -> int:
    return int(round(math.degrees(math.atan2(dx, dz)) / ROTATION_STEP) * ROTATION_STEP) % 360


def path_in_states(corners: list[dict[str, float]], yaw: float, targets: np.ndarray, reach: float) -> tuple[int, int]:
    """Offline-convention optimal length (states, Done included) and first action of a navmesh path.

    The path is walked in grid moves (a segment takes max(|dx|, |dz|) / 0.25 moves, each after turning
    to the segment's nearest 45-degree heading) until the agent is within ``reach`` metres of one of
    ``targets`` (K x 2 x, z); then it turns to face the nearest target, and Done. Horizon changes are
    not counted, and the path ends before the target is necessarily visible: an estimate.
    """
    heading, moves, turns, first = int(round(yaw)) % 360, 0, 0, None
    points = [np.array([c["x"], c["z"]], dtype=np.float64) for c in corners]
    position = points[0] if points else None

    def near(point: np.ndarray) -> bool:
        return bool(np.hypot(*(targets - point).T).min() <= reach)

    for end in points[1:]:
        if near(position):
            break
        steps = int(round(max(abs(end - position)) / GRID_SIZE))
        if steps == 0:
            continue
        count, turn = _turns(heading, _heading(*(end - position)))
        first = first if first is not None else (turn if count else MOVE_AHEAD)
        turns, heading, start = turns + count, _heading(*(end - position)), position
        for k in range(1, steps + 1):
            moves, position = moves + 1, start + (end - start) * k / steps
            if near(position):
                break
    if position is not None:
        nearest = targets[np.argmin(np.hypot(*(targets - position).T))]
        count, turn = _turns(heading, _heading(*(nearest - position)))
        turns += count
        first = first if first is not None else (turn if count else MOVE_AHEAD)
    return moves + turns + 1, (first if first is not None else DONE)


class ThorSession:
    """One Controller shared by the scenes of a loader; switches scene on demand."""

    def __init__(self, config: ThorConfig):
        self.config = config
        self.controller: Any = None
        self.scene: str | None = None

    def step(self, action: str, **arguments: Any) -> Any:
        return self.controller.step(action=action, **arguments)

    def show(self, scene: str) -> bool:
        """Make ``scene`` the player's scene (starting the player on first use); whether it was (re)loaded."""
        if self.scene == scene:
            return False
        if self.controller is None:
            self.controller = start_controller(self.config, scene)
        else:
            self.controller.reset(scene)
        self.scene = scene
        return True

    def close(self) -> None:
        if self.controller is not None:
            self.controller.stop()
        self.controller, self.scene = None, None


class ThorScene:
    """Scene ``name`` of a live AI2-THOR player (see the module docstring)."""

    def __init__(self, session: ThorSession, name: str, encoder: FrameEncoder):
        self.session, self.name, self.encoder = session, name, encoder
        self.room_type = parse_scene(name).room_type
        self.image_shape = tuple(encoder.shape)
        self.image_high = encoder.high
        self.layout = None
        config = session.config
        session.show(name)
        positions: dict[int, list[tuple[float, float]]] = {}
        for obj in session.controller.last_event.metadata["objects"]:
            if obj["objectType"] in CATEGORY_INDEX:
                positions.setdefault(CATEGORY_INDEX[obj["objectType"]], []).append(
                    (obj["position"]["x"], obj["position"]["z"])
                )
        self._targets = {category: np.array(points, dtype=np.float64) for category, points in positions.items()}
        points = self.session.step("GetReachablePositions").metadata["actionReturn"] or []
        if not points:
            raise ThorError(f"Scene {name}: GetReachablePositions returned no position.")
        points = sorted(points, key=lambda p: (p["x"], p["z"]))
        self._heights = np.repeat([p["y"] for p in points], NUM_HEADINGS * len(config.horizons))
        poses = [
            (p["x"], p["z"], h * ROTATION_STEP, v) for p in points for h in range(NUM_HEADINGS) for v in config.horizons
        ]
        self.poses = np.array(poses, dtype=np.float32)
        self._index = {grid_key(pose): state for state, pose in enumerate(poses)}
        self._perception: dict[int, Perception] = {}
        self._paths: dict[tuple[int, int], tuple[int, int]] = {}
        self._current: int | None = None

    @property
    def num_states(self) -> int:
        return len(self.poses)

    # ------------------------------------------------------------------------ moving
    def _record(self, state: int, event: Any) -> None:
        self._current = state
        if state not in self._perception:
            self._perception[state] = self._perceive(event)

    def _teleport(self, state: int) -> Any:
        x, z, yaw, horizon = (float(v) for v in self.poses[state])
        event = self.session.step(
            "Teleport",
            position={"x": x, "y": float(self._heights[state]), "z": z},
            rotation={"x": 0.0, "y": yaw, "z": 0.0},
            horizon=horizon,
        )
        if not event.metadata["lastActionSuccess"]:
            raise ThorError(
                f"Scene {self.name}: teleport to reachable pose {(x, z, yaw, horizon)} failed: {event.metadata['errorMessage']}"
            )
        self._record(state, event)
        return event

    def _go_to(self, state: int) -> None:
        if self.session.show(self.name):
            self._current = None  # the player reloaded the scene: the agent is elsewhere
        if self._current != state:
            self._teleport(state)

    def target_state(self, state: int, action: int) -> int | None:
        """The state motion ``action`` aims at from ``state``, or None off the grid / beyond the horizons."""
        return self._index.get(grid_key(next_pose(self.poses[state], action)))

    def transition(self, state: int, action: int) -> int:
        self._go_to(state)
        target = self.target_state(state, action)
        if target is None:
            return state
        if action == MOVE_AHEAD:
            dx, dz = self.poses[target, :2] - self.poses[state, :2]
            event = self.session.step("MoveAhead", moveMagnitude=float(np.hypot(dx, dz)))
        else:
            event = self.session.step(ACTIONS[action], degrees=_DEGREES[action])
        if not event.metadata["lastActionSuccess"]:
            self._current = state
            return state
        agent = event.metadata["agent"]
        landed = np.array(
            [agent["position"]["x"], agent["position"]["z"], agent["rotation"]["y"] % 360, agent["cameraHorizon"]]
        )
        error = np.abs(landed - self.poses[target])
        error[2] = min(error[2], 360 - error[2])
        if error[:2].max() > POSITION_TOLERANCE or error[2:].max() > ANGLE_TOLERANCE:
            self._teleport(state)  # Unity moved somewhere off the grid: undo
            return state
        if error.max() > 1e-3:
            self._teleport(target)  # snap exactly onto the grid point
        else:
            self._record(target, event)
        return target

    # ------------------------------------------------------------------------ perceiving
    def _perceive(self, event: Any) -> Perception:
        visible = np.zeros(NUM_CATEGORIES, dtype=bool)
        detection = np.zeros((NUM_CATEGORIES, 5), dtype=np.float32)
        boxes = event.instance_detections2D
        if boxes is None:
            raise ThorError(
                f"Scene {self.name}: no instance segmentation in the player's answer (renderInstanceSegmentation)."
            )
        if event.frame is None:
            raise ThorError(f"Scene {self.name}: no RGB frame in the player's answer (is it running headless?).")
        size = np.array([event.screen_width, event.screen_height] * 2, dtype=np.float32)
        seen = set()
        for obj in event.metadata["objects"]:
            category = CATEGORY_INDEX.get(obj["objectType"])
            if obj["visible"]:
                seen.add(obj["objectId"])
            if category is None:
                continue
            visible[category] |= bool(obj["visible"])
            box = boxes[obj["objectId"]] if obj["objectId"] in boxes else None
            if box is None:
                continue
            box = np.array(box, dtype=np.float32) / size
            if _area(box) >= _area(detection[category]):
                detection[category] = [*box, 1.0]
        return Perception(visible, detection, self.encoder(event.frame), frozenset(seen))

    def perception(self, state: int) -> Perception:
        """What the agent perceives at ``state`` (rendered on first request)."""
        if state not in self._perception:
            self._go_to(state)
        return self._perception[state]

    def pose(self, state: int) -> np.ndarray:
        return self.poses[state]

    def image_features(self, state: int) -> np.ndarray:
        return self.perception(state).image

    def detection(self, state: int) -> np.ndarray:
        return self.perception(state).detection

    def is_visible(self, state: int, category: int) -> bool:
        return bool(self.perception(state).visible[category])

    def distance_to(self, state: int, category: int) -> float:
        targets = self._targets.get(category)
        if targets is None:
            return math.inf
        return float(np.hypot(*(targets - self.poses[state, :2]).T).min())

    # ------------------------------------------------------------------------ episodes
    def _path(self, state: int, category: int) -> tuple[int, int]:
        key = (state, category)
        if key not in self._paths:
            from ai2thor.util.metrics import get_shortest_path_to_object_type

            if category not in self._targets:
                self._paths[key] = (UNREACHABLE, -1)
            elif self.is_visible(state, category):
                self._paths[key] = (1, DONE)
            else:
                x, z, yaw, _ = (float(v) for v in self.poses[state])
                try:
                    corners = get_shortest_path_to_object_type(
                        self.session.controller,
                        TARGET_CATEGORIES[category],
                        {"x": x, "y": float(self._heights[state]), "z": z},
                        {"x": 0.0, "y": yaw, "z": 0.0},
                    )
                except ValueError:
                    self._paths[key] = (UNREACHABLE, -1)
                else:
                    self._paths[key] = path_in_states(
                        corners, yaw, self._targets[category], self.session.config.visibility_distance
                    )
        return self._paths[key]

    def optimal_length_from(self, state: int, category: int) -> int:
        return self._path(state, category)[0]

    def optimal_action_from(self, state: int, category: int) -> int:
        return self._path(state, category)[1]

    def categories_present(self) -> np.ndarray:
        return np.array(sorted(self._targets), dtype=np.int64)

    def start_states(self, category: int) -> np.ndarray:
        return np.arange(self.num_states) if category in self._targets else np.empty(0, dtype=np.int64)

    def close(self) -> None:
        """Stop the player (shared by every scene of the same loader)."""
        self.session.close()


class ThorSceneLoader:
    """Scene name -> :class:`ThorScene`, all on one player started on first use and stopped by
    :meth:`close` or when the loader is garbage-collected (e.g. with the environment holding it)."""

    def __init__(self, config: ThorConfig):
        self.config = config
        self.encoder = make_encoder(config)
        self.session = ThorSession(config)
        self._scenes: dict[str, ThorScene] = {}
        weakref.finalize(self, self.session.close)

    def __call__(self, name: str) -> ThorScene:
        if name not in self._scenes:
            self._scenes[name] = ThorScene(self.session, parse_scene(name).name, self.encoder)
        return self._scenes[name]

    def close(self) -> None:
        self.session.close()

    def __getstate__(self) -> dict[str, Any]:
        return {"config": self.config}  # a copy starts its own player when first used

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["config"])


def make_thor_loader(**options: Any) -> ThorSceneLoader:
    """The loader of ``backend="thor"``; ``options`` are :class:`ThorConfig` fields."""
    return ThorSceneLoader(ThorConfig.from_options(options))
