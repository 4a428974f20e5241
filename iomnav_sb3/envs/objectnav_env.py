"""``ObjectNav-IOM-v0``: object-goal navigation with the implicit obstacle map and target memory."""

from __future__ import annotations

import inspect
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from iomnav_sb3.constants import (
    ACTIONS,
    APARTMENT_IOM_ROWS,
    CATEGORY_INDEX,
    CONFIDENCE_THRESHOLD,
    DONE,
    IOM_ROW_SIZE,
    IOM_ROWS,
    MEMORY_SIZE,
    MOVE_AHEAD,
    NUM_CATEGORIES,
    NUM_HEADINGS,
    ROTATION_STEP,
    TARGET_CATEGORIES,
    TURNS,
)
from iomnav_sb3.envs.backends import SceneLoader, make_scene_loader
from iomnav_sb3.envs.memories import (
    MEMORY_ROW_SIZE,
    TURN_MEMORY_CAP,
    TURN_MEMORY_SIZE,
    ImplicitObstacleMap,
    TargetMemory,
    TurnMemory,
)
from iomnav_sb3.envs.metrics import actions_short, episode_ending, sae, spl
from iomnav_sb3.envs.rewards import REWARDS, StepOutcome
from iomnav_sb3.envs.scene_graph import Scene
from iomnav_sb3.envs.scenes import APARTMENT, parse_scene, split_scenes

POSITION_LIMIT = 50.0  # metres from the episode start; bounds of every position in the observation
LONG_ROOM_TYPES = ("living_room", APARTMENT)
DEFAULT_MAX_STEPS, LONG_MAX_STEPS = 100, 200
CELL_KEYS = ("heading", "iom_current")  # where the agent is on the IOM: its heading and its cell's row
_HEADINGS = np.eye(NUM_HEADINGS, dtype=np.float32)  # row k: the one-hot ``heading`` observation of heading k


def _box(low: Any, high: Any, shape: tuple[int, ...]) -> spaces.Box:
    return spaces.Box(
        np.broadcast_to(np.asarray(low, np.float32), shape).copy(),
        np.broadcast_to(np.asarray(high, np.float32), shape).copy(),
        dtype=np.float32,
    )


class ObjectNavEnv(gym.Env):
    """Find an instance of a target category and issue Done while it is visible.

    Actions: ``Discrete(6)``: MoveAhead, RotateLeft, RotateRight, LookDown, LookUp, Done.
    Observation (a Dict of float32 Boxes): ``image`` features; ``objects`` (22 x [bbox/300, confidence,
    is-target]); ``iom`` (``iom_rows`` x [8 heading codes, x, z]); ``target_memory`` (``memory_size`` x
    D_t); ``target_mask``; ``pose`` (x, z from the episode start in metres, yaw, pitch in radians);
    ``heading`` (one-hot world heading index k: yaw k x 45 degrees); ``iom_mask`` (1 for the filled IOM
    rows); ``iom_current`` (1 for the IOM row of the agent's cell); ``goal`` (one-hot target category);
    ``turn_memory`` (what the agent did at its current cell: headings faced, turns, steps since it moved,
    visits; see :class:`~iomnav_sb3.envs.memories.TurnMemory`).

    :param dataset: ``"ithor"`` or ``"robothor"``: which scene names ``split`` means (and the IOM's
        default rows).
    :param split: ``"train"``, ``"val"`` or ``"test"`` (ignored when ``scenes`` is given).
    :param scenes: explicit scene names to draw episodes from.
    :param room_types: restrict an iTHOR split to these room types.
    :param targets: restrict target categories to these names.
    :param reward: ``"iom"`` (the paper's RM), ``"iom_repeat"`` (ours: the RM, and a repeated collision
        costs more), ``"iom_repeat_done"`` (ours: ``"iom_repeat"``, and a Done without success costs more),
        ``"iom_repeat_done2"`` (ours: the same with twice that cost) or ``"sparse"`` (the baseline).
    :param max_steps: step limit; None: 100, or 200 in living rooms and apartments.
    :param iom_rows: e, rows of the implicit obstacle map; None: 14, or 32 in the RoboTHOR apartments.
    :param iom_retention: ``"nearest"`` (the paper) or ``"recent"`` (the reference code).
    :param memory_size: tau, rows of the target memory.
    :param memory_eviction: ``"farthest"`` (the paper) or ``"fifo"`` (the reference code).
    :param confidence_threshold: C, detections above it enter the target memory.
    :param backend: ``"procedural"`` (embedded simulator), another name in ``backends.BACKENDS``, or a
        function from scene name to ``Scene`` (then ``scenes`` names are passed to it as they are).
    :param render_mode: None or ``"rgb_array"`` (a top-down picture).
    :param backend_options: passed to the backend (for ``procedural``: ``SimulatorConfig`` fields).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        dataset: str = "ithor",
        split: str = "train",
        scenes: list[str] | tuple[str, ...] | None = None,
        room_types: tuple[str, ...] | list[str] | None = None,
        targets: tuple[str, ...] | list[str] | None = None,
        reward: str = "iom",
        max_steps: int | None = None,
        iom_rows: int | None = None,
        iom_retention: str = "nearest",
        memory_size: int = MEMORY_SIZE,
        memory_eviction: str = "farthest",
        confidence_threshold: float = CONFIDENCE_THRESHOLD,
        backend: str | SceneLoader = "procedural",
        render_mode: str | None = None,
        **backend_options: Any,
    ) -> None:
        _check_arguments(reward, render_mode, self.metadata["render_modes"], max_steps, room_types, targets)
        if callable(backend) and scenes is None:
            raise ValueError("A callable backend needs an explicit scenes=[...] list.")
        if scenes is not None:
            if isinstance(scenes, str) or len(scenes) == 0:
                raise ValueError(f"scenes must be a non-empty list of scene names, got {scenes!r}.")
            self.scene_names = list(scenes) if callable(backend) else [parse_scene(name).name for name in scenes]
        else:
            self.scene_names = split_scenes(split, dataset, tuple(room_types) if room_types is not None else None)
        self.target_filter = None if targets is None else np.array(sorted(CATEGORY_INDEX[t] for t in targets))
        self.reward_name = reward
        self._reward_fn = REWARDS[reward]
        self.max_steps = max_steps
        self.render_mode = render_mode
        self._load_scene = make_scene_loader(backend, **backend_options)
        self._scenes: dict[str, Scene] = {}
        self._targets_by_scene: dict[str, np.ndarray] = {}
        if iom_rows is None:
            iom_rows = default_iom_rows(dataset)
        self.iom = ImplicitObstacleMap(iom_rows, iom_retention)
        self.target_memory = TargetMemory(memory_size, memory_eviction, confidence_threshold)
        self.turn_memory = TurnMemory()

        first = self._scene(self.scene_names[0])
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = _observation_space(first, iom_rows, memory_size)
        self.scene: Scene = first
        self.state = 0
        self.target = 0
        self._goal = np.zeros(NUM_CATEGORIES, dtype=np.float32)
        self._origin = np.zeros(2, dtype=np.float32)
        self._pose = np.zeros(4, dtype=np.float32)
        self._heading = 0  # world heading index of the current state
        self.trajectory: list[int] = []
        self._ended = False
        self._reset_counters()

    # ----------------------------------------------------------------------------- episodes
    def _scene(self, name: str) -> Scene:
        scene = self._scenes.get(name)
        if scene is None:
            scene = self._scenes[name] = self._load_scene(name)
        return scene

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without the compiled scenes (they may hold open files); they reload by name."""
        state = self.__dict__.copy()
        state["_scenes"] = {}
        state["scene"] = self.scene.name
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.scene = self._scene(state["scene"])

    def load_scenes(self) -> None:
        """Compile (or read) every scene this env draws from now, rather than at first use."""
        for name in self.scene_names:
            self._scene(name)

    def _eligible_targets(self, scene: Scene) -> np.ndarray:
        """Categories of ``scene`` (within ``targets``) that some start state can reach."""
        eligible = self._targets_by_scene.get(scene.name)
        if eligible is None:
            present = scene.categories_present()
            if self.target_filter is not None:
                present = np.intersect1d(present, self.target_filter)
            eligible = np.array([c for c in present if len(scene.start_states(int(c)))], dtype=np.int64)
            self._targets_by_scene[scene.name] = eligible
        return eligible

    def _reset_counters(self) -> None:
        self.steps = 0
        self.collisions = 0
        self.repeat_collisions = 0  # collisions at a (cell, heading) the IOM already marked impassable
        self.move_aheads = 0
        self.outcomes: list[str] = []  # per step: "moved", "collided" or "turned" (see metrics.episode_ending)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``options`` may fix ``scene``, ``target`` (a category name) and ``start_state``."""
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"scene", "target", "start_state"}
        if unknown:
            raise ValueError(f"Unknown reset option(s) {sorted(unknown)}; known: ['scene', 'start_state', 'target'].")
        self.scene, self.target = self._draw_scene_and_target(options)
        if "start_state" in options:
            start = int(options["start_state"])
            if not 0 <= start < self.scene.num_states or self.scene.optimal_length_from(start, self.target) == 0:
                raise ValueError(
                    f"start_state {start} is not a state of {self.scene.name} from which "
                    f"{TARGET_CATEGORIES[self.target]} can be reached."
                )
            self.state = start
        else:
            starts = self.scene.start_states(self.target)
            self.state = int(starts[self.np_random.integers(len(starts))])
        self._goal = np.zeros(NUM_CATEGORIES, dtype=np.float32)
        self._goal[self.target] = 1.0
        pose = self.scene.pose(self.state)
        self._origin = np.array(pose[:2], dtype=np.float32)
        self._update_pose()
        self.iom.reset(0.0, 0.0)
        self.turn_memory.reset(0.0, 0.0, self._heading)
        self.target_memory.reset()
        self._remember_target()
        self._reset_counters()
        self.optimal_length = self.scene.optimal_length_from(self.state, self.target)
        self.trajectory = [self.state]
        self._ended = False
        observation = self._observe()
        return observation, {
            "is_success": False,
            "collided": False,
            "scene": self.scene.name,
            "target": TARGET_CATEGORIES[self.target],
        }

    def _draw_scene_and_target(self, options: dict[str, Any]) -> tuple[Scene, int]:
        if "scene" in options:
            if options["scene"] not in self.scene_names:
                parse_scene(options["scene"])  # names the valid scenes if the name is not one
            scene = self._scene(options["scene"])
            candidates = self._eligible_targets(scene)
        else:
            order = self.np_random.permutation(len(self.scene_names))
            for index in order:
                scene = self._scene(self.scene_names[index])
                candidates = self._eligible_targets(scene)
                if len(candidates):
                    break
        if "target" in options:
            name = options["target"]
            if name not in CATEGORY_INDEX:
                raise ValueError(f"Unknown target {name!r}; choose from {TARGET_CATEGORIES}.")
            if CATEGORY_INDEX[name] not in set(candidates.tolist()):
                present = [TARGET_CATEGORIES[c] for c in candidates]
                raise ValueError(
                    f"Target {name!r} is not in scene {scene.name} (or cannot be reached); targets there: {present}."
                )
            return scene, CATEGORY_INDEX[name]
        if not len(candidates):
            raise ValueError(
                f"No reachable target category in scene(s) {self.scene_names if 'scene' not in options else scene.name}."
            )
        return scene, int(candidates[self.np_random.integers(len(candidates))])

    # ----------------------------------------------------------------------------- stepping
    def _update_pose(self) -> None:
        """The observed pose and the world heading index (yaw / 45 degrees) of the current state."""
        pose = self.scene.pose(self.state)
        self._pose[0] = pose[0] - self._origin[0]
        self._pose[1] = pose[1] - self._origin[1]
        self._pose[2] = np.radians(pose[2])
        self._pose[3] = np.radians(pose[3])
        self._heading = int(round(float(pose[2]) / ROTATION_STEP)) % NUM_HEADINGS

    @property
    def episode_ended(self) -> bool:
        """Whether the current episode has ended (terminated or truncated) and ``reset`` is due."""
        return self._ended

    @property
    def max_episode_steps(self) -> int:
        if self.max_steps is not None:
            return int(self.max_steps)
        return LONG_MAX_STEPS if self.scene.room_type in LONG_ROOM_TYPES else DEFAULT_MAX_STEPS

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        if not self.trajectory:
            raise RuntimeError("Call reset() before step().")
        if self._ended:
            raise RuntimeError("The episode has ended (terminated or truncated): call reset() before step().")
        action = self._checked_action(action)
        self.steps += 1
        target_found = self.target_memory.count > 0
        distance = self.scene.distance_to(self.state, self.target)
        moved = collided = escaped = repeated = success = False
        if action == DONE:
            success = self.scene.is_visible(self.state, self.target)
        else:
            previous, x, z = self.state, float(self._pose[0]), float(self._pose[1])
            self.state = self.scene.transition(previous, action)
            self._update_pose()
            heading = self._heading  # after the action (a MoveAhead keeps it)
            new_x, new_z = float(self._pose[0]), float(self._pose[1])
            if action == MOVE_AHEAD:
                self.move_aheads += 1
                moved = self.state != previous
                collided = not moved
                escaped = moved and self.iom.has_impassable(x, z)
                repeated = collided and self.iom.is_impassable(x, z, heading)
                self.repeat_collisions += repeated
                self.iom.record_move(x, z, heading, new_x, new_z, moved)
                self.collisions += collided
            self.trajectory.append(self.state)
            self._remember_target()
            self.turn_memory.record(new_x, new_z, heading, moved, collided, turned=action in TURNS)
        self.outcomes.append("moved" if moved else "collided" if collided else "turned")
        approached = self.scene.distance_to(self.state, self.target) < distance
        observation = self._observe()
        outcome = StepOutcome(moved, collided, success, target_found, approached, escaped, repeated, action == DONE)
        reward = self._reward_fn(outcome)
        terminated = action == DONE
        truncated = not terminated and self.steps >= self.max_episode_steps
        info: dict[str, Any] = {"is_success": success, "collided": collided}
        if terminated or truncated:
            info["episode_metrics"] = self.episode_metrics(success, truncated)
            self._ended = True
        return observation, reward, terminated, truncated, info

    @staticmethod
    def _checked_action(action: Any) -> int:
        if isinstance(action, np.ndarray) and action.shape in ((), (1,)):
            action = action.reshape(())[()]
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool) and 0 <= action < len(ACTIONS):
            return int(action)
        raise ValueError(
            f"Invalid action {action!r}: expected an integer in 0..{len(ACTIONS) - 1} ({', '.join(ACTIONS)})."
        )

    def episode_metrics(self, success: bool, truncated: bool = False) -> dict[str, Any]:
        """Per-episode figures from which SR, SPL, SAE and the failure figures follow (see ``metrics.summarize``)."""
        return {
            "success": bool(success),
            "spl": spl(success, self.optimal_length, self.steps),
            "sae": sae(success, self.move_aheads, self.steps),
            "path_length": self.steps,
            "optimal_length": self.optimal_length,
            "collisions": self.collisions,
            "repeat_collisions": self.repeat_collisions,
            "ending": episode_ending(success, truncated, self.outcomes),
            "actions_short": actions_short(self.scene.optimal_length_from(self.state, self.target)),
            "move_aheads": self.move_aheads,
            "room_type": self.scene.room_type,
            "scene": self.scene.name,
            "target": TARGET_CATEGORIES[self.target],
        }

    def _remember_target(self) -> None:
        """Offer the current state's target detection D_t (with the pose) to the target memory, which keeps it if
        it is confident enough."""
        self.target_memory.add(np.concatenate([self.scene.detection(self.state)[self.target], self._pose]))

    def _observe(self) -> dict[str, np.ndarray]:
        """The observation of the current state; the memories are already updated (in ``reset``/``step``)."""
        objects = np.empty((NUM_CATEGORIES, 6), dtype=np.float32)
        objects[:, :5] = self.scene.detection(self.state)
        objects[:, 5] = self._goal
        return {
            "image": np.array(self.scene.image_features(self.state), dtype=np.float32),
            "objects": objects,
            "iom": self.iom.table.copy(),
            "iom_mask": self.iom.mask.copy(),
            "iom_current": self.iom.current(),
            "target_memory": self.target_memory.table.copy(),
            "target_mask": self.target_memory.mask.copy(),
            "pose": self._pose.copy(),
            "heading": _HEADINGS[self._heading].copy(),
            "goal": self._goal.copy(),
            "turn_memory": self.turn_memory.features.copy(),
        }

    def close(self) -> None:
        """Release what the backend holds (a live simulator process), if it holds anything."""
        close = getattr(self._load_scene, "close", None)
        if close is not None:
            close()

    # ----------------------------------------------------------------------------- oracle, rendering
    def optimal_action(self) -> int:
        """The first action of a shortest path from the current state (Done where the target is visible)."""
        return self.scene.optimal_action_from(self.state, self.target)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from iomnav_sb3.envs.rendering import render_top_down

        return render_top_down(self)


def _check_arguments(
    reward: str,
    render_mode: str | None,
    render_modes: list[str],
    max_steps: int | None,
    room_types: tuple[str, ...] | list[str] | None,
    targets: tuple[str, ...] | list[str] | None,
) -> None:
    """``ValueError`` naming the first of the env's arguments that is not one it takes."""
    if reward not in REWARDS:
        raise ValueError(f"Unknown reward {reward!r}; choose from {tuple(REWARDS)}.")
    if render_mode not in (None, *render_modes):
        raise ValueError(f"Unknown render_mode {render_mode!r}; choose from {render_modes} or None.")
    if max_steps is not None and (not isinstance(max_steps, (int, np.integer)) or max_steps < 1):
        raise ValueError(f"max_steps must be a positive integer or None, got {max_steps!r}.")
    for name, values in (("room_types", room_types), ("targets", targets)):
        if values is not None and (isinstance(values, str) or len(values) == 0):
            raise ValueError(f"{name} must be a non-empty list, or None for all, got {values!r}.")
    unknown = [t for t in (targets or ()) if t not in CATEGORY_INDEX]
    if unknown:
        raise ValueError(f"Unknown target categories {unknown}; choose from {TARGET_CATEGORIES}.")


def default_iom_rows(dataset: str) -> int:
    """The IOM's rows where ``iom_rows`` is not given: more in the apartments (docs/method.md, "How many rows")."""
    return APARTMENT_IOM_ROWS if dataset == "robothor" else IOM_ROWS


def iom_rows_of(env_kwargs: dict[str, Any]) -> int:
    """The IOM rows an env made with ``env_kwargs`` has."""
    rows = env_kwargs.get("iom_rows")
    return default_iom_rows(env_kwargs.get("dataset", "ithor")) if rows is None else rows


NOT_RECORDED = ("render_mode",)  # how an env is shown, not what an agent is trained on


def recorded_env_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``env_kwargs`` with each named ``ObjectNavEnv`` parameter they leave out at its default, and ``iom_rows``
    as the rows they give: what a run records, so that a later change of a default leaves it as it was trained.

    :param env_kwargs: ``ObjectNavEnv`` kwargs.
    """
    defaults = {
        name: parameter.default
        for name, parameter in inspect.signature(ObjectNavEnv.__init__).parameters.items()
        if parameter.default is not inspect.Parameter.empty and name not in NOT_RECORDED
    }
    return {**defaults, **env_kwargs, "iom_rows": iom_rows_of(env_kwargs)}


def cell_spaces(iom_rows: int) -> dict[str, spaces.Box]:
    """The spaces of the keys ``CELL_KEYS``, which say where the agent is on the IOM."""
    return dict(zip(CELL_KEYS, (_box(0.0, 1.0, (NUM_HEADINGS,)), _box(0.0, 1.0, (iom_rows,)))))


def _observation_space(scene: Scene, iom_rows: int, memory_size: int) -> spaces.Dict:
    """The observation space (see :class:`ObjectNavEnv`); ``scene`` gives the image feature's shape and bound."""
    pose_low = [-POSITION_LIMIT, -POSITION_LIMIT, 0.0, -np.pi / 2]
    pose_high = [POSITION_LIMIT, POSITION_LIMIT, 2 * np.pi, np.pi / 2]
    iom_low = [-1.0] * NUM_HEADINGS + [-POSITION_LIMIT] * 2
    iom_high = [1.0] * NUM_HEADINGS + [POSITION_LIMIT] * 2
    return spaces.Dict(
        {
            "image": _box(0.0, scene.image_high, tuple(scene.image_shape)),
            "objects": _box(0.0, 1.0, (NUM_CATEGORIES, 6)),
            "iom": _box(iom_low, iom_high, (iom_rows, IOM_ROW_SIZE)),
            "iom_mask": _box(0.0, 1.0, (iom_rows,)),
            "target_memory": _box([0.0] * 5 + pose_low, [1.0] * 5 + pose_high, (memory_size, MEMORY_ROW_SIZE)),
            "target_mask": _box(0.0, 1.0, (memory_size,)),
            "pose": _box(pose_low, pose_high, (4,)),
            "goal": _box(0.0, 1.0, (NUM_CATEGORIES,)),
            "turn_memory": _box(0.0, TURN_MEMORY_CAP, (TURN_MEMORY_SIZE,)),
            **cell_spaces(iom_rows),
        }
    )
