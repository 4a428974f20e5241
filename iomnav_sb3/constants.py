"""Task constants shared by every backend: actions, categories, motion grid (see docs/method.md)."""

from __future__ import annotations

ACTIONS: tuple[str, ...] = ("MoveAhead", "RotateLeft", "RotateRight", "LookDown", "LookUp", "Done")
MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT, LOOK_DOWN, LOOK_UP, DONE = range(len(ACTIONS))
NUM_MOTION_ACTIONS = DONE  # every action but Done moves the simulator
TURNS = (ROTATE_LEFT, ROTATE_RIGHT)  # the actions that change the heading

TARGET_CATEGORIES: tuple[str, ...] = (
    "AlarmClock",
    "Book",
    "Bowl",
    "CellPhone",
    "Chair",
    "CoffeeMachine",
    "DeskLamp",
    "FloorLamp",
    "Fridge",
    "GarbageCan",
    "Kettle",
    "Laptop",
    "LightSwitch",
    "Microwave",
    "Pan",
    "Plate",
    "Pot",
    "RemoteControl",
    "Sink",
    "StoveBurner",
    "Television",
    "Toaster",
)
NUM_CATEGORIES = len(TARGET_CATEGORIES)
CATEGORY_INDEX: dict[str, int] = {name: i for i, name in enumerate(TARGET_CATEGORIES)}

GRID_SIZE = 0.25  # metres per MoveAhead along an axis
NUM_HEADINGS = 8  # world headings, 45 degrees apart; heading index = yaw / 45
ROTATION_STEP = 45  # degrees; RotateRight adds, RotateLeft subtracts
HORIZON_STEP = 30  # degrees; LookDown adds (positive looks down), LookUp subtracts
DEFAULT_HORIZONS: tuple[int, ...] = (0, 30)

# Unit grid step (dx, dz) of MoveAhead for each heading: yaw 0 faces +z, yaw 90 faces +x.
HEADING_STEPS: tuple[tuple[int, int], ...] = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))

# An IOM row: one code per world heading (+1 passable, -1 impassable, 0 unknown), then the cell's x, z.
IOM_CODES = slice(0, NUM_HEADINGS)
IOM_POSITION = slice(NUM_HEADINGS, NUM_HEADINGS + 2)
IOM_ROW_SIZE = NUM_HEADINGS + 2

IMAGE_SIZE = 300  # detector frame, pixels
CONFIDENCE_THRESHOLD = 0.4  # C: a detection enters the target memory above this
VISIBILITY_DISTANCE = 1.5  # metres, AI2-THOR's default
IOM_ROWS = 14  # e in a single room (the reference code's figure)
APARTMENT_IOM_ROWS = 32  # e in the RoboTHOR apartments, whose rooms the agent leaves and comes back to
MEMORY_SIZE = 27  # tau

ROOM_TYPES: tuple[str, ...] = ("kitchen", "living_room", "bedroom", "bathroom")

EPISODES_PER_ROOM_TYPE = 250  # evaluation protocol: episodes per room type and run
REFERENCE_AGENTS: tuple[str, ...] = ("random", "oracle")  # reference policies the evaluator knows
