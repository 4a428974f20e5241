"""A stand-in for the AI2-THOR Unity player, for tests: no Unity, no GPU, no download.

The real ``ai2thor.controller.Controller`` starts it through ``local_executable_path`` (via a small
wrapper script) exactly as it starts Unity: command line ``-screen-width W -screen-height H ...``,
FIFO paths in ``AI2THOR_FIFO_SERVER_PIPE_PATH`` / ``AI2THOR_FIFO_CLIENT_PIPE_PATH``. It speaks the
protocol of ``ai2thor/fifo_server.py`` (``!BI`` headers, msgpack metadata, raw image buffers, an
end-of-message header) and answers from the embedded procedural scene of the same name: poses,
collisions, visibility (per object), instance segmentation, shortest paths.

``STAND_IN_FAULT`` makes it misbehave on purpose: ``exit`` (dies before connecting), ``hang``
(never connects).
"""

from __future__ import annotations

import json
import os
import struct
import sys
import time

import msgpack
import numpy as np
from ai2thor.fifo_server import FieldType

from iomnav_sb3.constants import CATEGORY_INDEX, DONE, MOVE_AHEAD, NUM_HEADINGS, ROTATION_STEP
from iomnav_sb3.envs.offline.export import procedural_objects
from iomnav_sb3.envs.offline.format import grid_key, object_id
from iomnav_sb3.envs.scenes import DATASETS, SPLITS, split_scenes
from iomnav_sb3.envs.simulator import SimulatorConfig, load_scene
from iomnav_sb3.envs.simulator.perception import line_of_sight, project_item

HEADER = "!BI"
AGENT_Y = 0.9
DRIFT = 2e-4  # metres: Unity's MoveAhead lands near, not exactly on, grid points


def _scene_names() -> list[str]:
    names = {name for dataset in DATASETS for split in SPLITS for name in split_scenes(split, dataset)}
    return sorted(f"{name}_physics" if "_" not in name else name for name in names)


class World:
    """The procedural scene behind the player and the agent's pose in it."""

    def __init__(self, name: str, config: SimulatorConfig):
        self.name, self.config = name, config
        self.scene = load_scene(name, config)
        self.horizons = config.horizons
        per_position = NUM_HEADINGS * len(self.horizons)
        self.positions = self.scene.poses[::per_position, :2].astype(np.float64)
        self.index = {grid_key(p): s for s, p in enumerate(self.scene.poses)}
        visible = procedural_objects(self.scene, config)
        layout = self.scene.layout
        self.objects = []
        for number, (item, (identifier, seen)) in enumerate(zip(_unique_items(layout.layout.items), visible.items())):
            view = project_item(item, self.positions, config)
            in_frame = view["in_view"] & line_of_sight(self.positions, item, layout.raster, config)[:, None, None]
            self.objects.append(
                {
                    "id": identifier,
                    "type": item.category,
                    "position": (item.x, item.y, item.z),
                    "visible": seen,
                    "in_frame": in_frame.reshape(-1),
                    "box": view["box"].reshape(-1, 4),
                    "color": [(37 * (number + 1)) % 256, (91 * (number + 1)) % 256, (53 * (number + 1) + 1) % 256],
                }
            )
        self.state = 0
        self.drift = np.zeros(2)

    def find(self, x: float, z: float, yaw: float, horizon: float) -> int | None:
        return self.index.get(grid_key((x, z, yaw, horizon)))

    def shortest_path(self, object_type: str, x: float, z: float, yaw: float) -> list[dict] | None:
        category = CATEGORY_INDEX.get(object_type)
        start = self.find(x, z, round(yaw / ROTATION_STEP) * ROTATION_STEP, self.horizons[0])
        if category is None or start is None or self.scene.optimal_length[start, category] == 0:
            return None
        state, corners = start, []
        while True:
            px, pz = (float(v) for v in self.scene.poses[state, :2])
            if not corners or (corners[-1]["x"], corners[-1]["z"]) != (px, pz):
                corners.append({"x": px, "y": AGENT_Y, "z": pz})
            action = self.scene.optimal_action[state, category]
            if action == DONE:
                return corners
            state = int(self.scene.next_state[state, action])


def _unique_items(items):
    """Items in the order ``procedural_objects`` lists their ids (the first of any duplicate id)."""
    seen, out = set(), []
    for item in items:
        identifier = object_id(item.category, item.x, item.y, item.z)
        if identifier not in seen:
            seen.add(identifier)
            out.append(item)
    return out


class Player:
    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self.world: World | None = None
        self.settings: dict = {}

    # --------------------------------------------------------------------------- answers
    def metadata(self, action: dict, success: bool = True, error: str = "", code: str = "", value=None) -> dict:
        agent = {
            "position": {"x": 0.0, "y": AGENT_Y, "z": 0.0},
            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "cameraHorizon": 0.0,
            "isStanding": True,
        }
        objects, colors = [], []
        world = self.world
        if world is not None:
            x, z, yaw, horizon = (float(v) for v in world.scene.poses[world.state])
            agent["position"] = {"x": x + world.drift[0], "y": AGENT_Y, "z": z + world.drift[1]}
            agent["rotation"]["y"], agent["cameraHorizon"] = yaw, horizon
            for obj in world.objects:
                ox, oy, oz = obj["position"]
                objects.append(
                    {
                        "objectId": obj["id"],
                        "objectType": obj["type"],
                        "name": obj["id"],
                        "visible": bool(obj["visible"][world.state]),
                        "position": {"x": ox, "y": oy, "z": oz},
                        "rotation": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "distance": float(np.sqrt((ox - x) ** 2 + (oy - AGENT_Y) ** 2 + (oz - z) ** 2)),
                    }
                )
                colors.append({"name": obj["id"], "color": obj["color"]})
        return {
            "screenWidth": self.width,
            "screenHeight": self.height,
            "sceneName": world.name if world else "",
            "lastAction": action.get("action", ""),
            "lastActionSuccess": success,
            "errorMessage": error,
            "errorCode": code,
            "actionReturn": value,
            "agent": agent,
            "objects": objects,
            "colors": colors,
            "thirdPartyCameras": [],
            "depthFormat": "Meters",
            "fov": self.world.config.field_of_view if world else 90.0,
        }

    def frames(self) -> dict[FieldType, bytes]:
        rgb = np.zeros((self.height, self.width, 3), dtype=np.uint8)
        ids = np.zeros_like(rgb)
        world = self.world
        if world is not None:
            image = world.scene.image_features(world.state).reshape(4, -1)  # depth, wall, tall, low per ray
            columns = np.minimum((np.arange(self.width) * image.shape[1]) // self.width, image.shape[1] - 1)
            shade = (255 * (1.0 - image[0, columns])).astype(np.uint8)
            rgb[:] = np.stack(
                [
                    shade,
                    (shade * (1 - 0.5 * image[2, columns])).astype(np.uint8),
                    (shade * (1 - 0.5 * image[3, columns])).astype(np.uint8),
                ],
                axis=1,
            )[None]
            x, z = world.scene.poses[world.state, :2]
            order = sorted(world.objects, key=lambda o: -np.hypot(o["position"][0] - x, o["position"][2] - z))
            for obj in order:  # far to near: nearer objects cover farther ones
                if not obj["in_frame"][world.state]:
                    continue
                x0, y0, x1, y1 = obj["box"][world.state] * [self.width, self.height, self.width, self.height]
                rows = slice(int(y0), max(int(np.ceil(y1)), int(y0) + 1))
                cols = slice(int(x0), max(int(np.ceil(x1)), int(x0) + 1))
                ids[rows, cols] = obj["color"]
                rgb[rows, cols] = obj["color"]
        fields = {FieldType.RGB_IMAGE: np.flipud(rgb).tobytes()}  # Unity buffers run bottom-up
        if self.settings.get("renderInstanceSegmentation"):
            fields[FieldType.IDS_IMAGE] = np.flipud(ids).tobytes()
        return fields

    def act(self, action: dict) -> dict:
        name = action.get("action")
        world = self.world
        if name == "GetScenesInBuild":
            return self.metadata(action, value=_scene_names())
        if name == "Reset":
            scene = action["sceneName"].removesuffix("_physics")
            self.world = World(scene, SimulatorConfig(visibility_distance=self.settings.get("visibilityDistance", 1.5)))
            return self.metadata(action)
        if name == "Initialize":
            self.settings.update(action)
            if action.get("snapToGrid", True) and action.get("rotateStepDegrees", 90) % 90:
                return self.metadata(
                    action,
                    False,
                    "Invalid combination: snapToGrid=True needs rotateStepDegrees of 90.",
                    "InvalidArgument",
                )
            if abs(action.get("gridSize", 0.25) - 0.25) > 1e-9:
                return self.metadata(action, False, "The stand-in player only has a 0.25 m grid.", "InvalidArgument")
            if world is not None and world.config.visibility_distance != action.get("visibilityDistance", 1.5):
                self.world = World(
                    world.name, SimulatorConfig(visibility_distance=action.get("visibilityDistance", 1.5))
                )
            return self.metadata(action, value={"cameraNearPlane": 0.1, "cameraFarPlane": 20.0})
        if name == "ChangeResolution":
            self.width, self.height = int(action["x"]), int(action["y"])
            return self.metadata(action)
        if world is None:
            return self.metadata(action, False, "No scene loaded: call Reset first.", "InvalidAction")
        if name == "Pass":
            return self.metadata(action)
        if name == "GetReachablePositions":
            return self.metadata(
                action, value=[{"x": float(x), "y": AGENT_Y, "z": float(z)} for x, z in world.positions]
            )
        if name in ("Teleport", "TeleportFull"):
            pose = world.scene.poses[world.state]
            position = action.get("position", {"x": pose[0], "z": pose[1]})
            target = world.find(
                position["x"],
                position["z"],
                action.get("rotation", {}).get("y", pose[2]),
                action.get("horizon", pose[3]),
            )
            if target is None:
                return self.metadata(action, False, f"Teleport: {position} is not a reachable pose.")
            world.state, world.drift = target, np.zeros(2)
            return self.metadata(action)
        if name == "MoveAhead":
            x, z, yaw, horizon = world.scene.poses[world.state]
            diagonal = int(yaw) % 90 != 0
            expected = 0.25 * (np.sqrt(2) if diagonal else 1.0)
            if abs(action.get("moveMagnitude", 0.25) - expected) > 1e-3:
                return self.metadata(
                    action, False, f"moveMagnitude {action.get('moveMagnitude')} would leave the grid."
                )
            target = int(world.scene.next_state[world.state, MOVE_AHEAD])
            if target == world.state:
                return self.metadata(action, False, "Collided with an obstacle.")
            world.state, world.drift = target, np.array([DRIFT, -DRIFT])
            return self.metadata(action)
        if name in ("RotateRight", "RotateLeft", "LookDown", "LookUp"):
            x, z, yaw, horizon = world.scene.poses[world.state]
            sign = 1 if name in ("RotateRight", "LookDown") else -1
            if name.startswith("Rotate"):
                yaw = (yaw + sign * action.get("degrees", self.settings.get("rotateStepDegrees", 90))) % 360
            else:
                horizon = horizon + sign * action.get("degrees", 30)
            target = world.find(x, z, yaw, horizon)
            if target is None:
                return self.metadata(action, False, f"{name}: pose out of range.")
            world.state = target
            return self.metadata(action)
        if name == "GetShortestPath":
            position = action["position"]
            yaw = action.get("rotation", {}).get("y", world.scene.poses[world.state, 2])
            corners = world.shortest_path(action.get("objectType", ""), position["x"], position["z"], yaw)
            if corners is None:
                return self.metadata(action, False, f"No path to an object of type {action.get('objectType')!r}.")
            return self.metadata(action, value={"corners": corners})
        return self.metadata(action, False, f"Invalid action: {name}", "InvalidAction")


def _read(pipe, size: int) -> bytes:
    data = b""
    while len(data) < size:
        part = pipe.read(size - len(data))
        if not part:
            raise EOFError
        data += part
    return data


def _send(pipe, sequence: int, metadata: dict, frames: dict[FieldType, bytes]) -> None:
    body = msgpack.dumps({"agents": [metadata], "sequenceId": sequence, "activeAgentId": 0, "thirdPartyCameras": []})
    message = struct.pack(HEADER, FieldType.METADATA, len(body)) + body
    for field, data in frames.items():
        message += struct.pack(HEADER, field, len(data)) + data
    pipe.write(message + struct.pack(HEADER, FieldType.END_OF_MESSAGE, 0))
    pipe.flush()


def main(argv: list[str]) -> int:
    fault = os.environ.get("STAND_IN_FAULT", "")
    if fault == "exit":
        return 3
    if fault == "hang":
        time.sleep(3600)
    width = int(argv[argv.index("-screen-width") + 1]) if "-screen-width" in argv else 300
    height = int(argv[argv.index("-screen-height") + 1]) if "-screen-height" in argv else 300
    player = Player(width, height)
    with open(os.environ["AI2THOR_FIFO_SERVER_PIPE_PATH"], "wb") as server:
        _send(server, 0, player.metadata({}), {})  # the controller waits for a first message
        with open(os.environ["AI2THOR_FIFO_CLIENT_PIPE_PATH"], "rb") as client:
            while True:
                try:
                    field, length = struct.unpack(HEADER, _read(client, struct.calcsize(HEADER)))
                    action = json.loads(_read(client, length)) if field == FieldType.ACTION else {}
                    _read(client, struct.calcsize(HEADER))  # end of message
                except EOFError:
                    return 0
                metadata = player.act(action)
                _send(server, action.get("sequenceId", 0), metadata, player.frames())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
