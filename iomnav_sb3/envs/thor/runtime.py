"""Start an ``ai2thor`` Controller safely: check the build and the display first, bound every wait.

``ai2thor`` itself would download a ~1 GB build when none is cached, and block forever on its FIFO
when the player dies before connecting; this module refuses the first and times out the second.
"""

from __future__ import annotations

import ctypes.util
import os
import select
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from iomnav_sb3.constants import DEFAULT_HORIZONS, GRID_SIZE, ROTATION_STEP, VISIBILITY_DISTANCE
from iomnav_sb3.envs.options import checked_horizons, from_options
from iomnav_sb3.envs.scenes import parse_scene

PLATFORMS = ("Linux64", "CloudRendering")
T = TypeVar("T")


class ThorSetupError(RuntimeError):
    """AI2-THOR cannot be started here: what is missing and how to provide it."""


@dataclass(frozen=True)
class ThorConfig:
    """Options of the live AI2-THOR backend (``backend="thor"``).

    :param local_executable_path: a Unity player to run (skips ai2thor's build lookup and download).
    :param platform: ``Linux64`` (X display) or ``CloudRendering`` (Vulkan, headless) for a build in the
        ai2thor cache; None tries CloudRendering, then Linux64.
    :param x_display: X display for Linux64, e.g. ``:0``; default ``$DISPLAY``.
    :param require_display: check the X display before starting (False for players that need none,
        such as the test stand-in; they are started with ``DISPLAY=x_display or :0``).
        width, height: frame size in pixels.
    :param horizons: camera horizons the agent may take (LookDown / LookUp beyond them fail).
    :param visibility_distance: AI2-THOR's ``visibilityDistance`` (m).
    :param encoder: ``fallback`` (8 x 8 RGB means, no dependency) or ``resnet18`` (torchvision).
    :param resnet_weights: a local ResNet18 state-dict file for ``encoder="resnet18"`` (never downloaded).
    :param image: ResNet18 output, ``pooled`` (512) or ``map`` (25088, flattened 512 x 7 x 7).
    :param start_timeout: seconds to wait for the player to connect and load the first scene.
    :param action_timeout: seconds to wait for any one answer of the player.
    :param check_timeout: seconds allowed to each pre-start check (e.g. connecting to the X display).
    """

    local_executable_path: str | None = None
    platform: str | None = None
    x_display: str | None = None
    require_display: bool = True
    width: int = 300
    height: int = 300
    horizons: tuple[int, ...] = DEFAULT_HORIZONS
    visibility_distance: float = VISIBILITY_DISTANCE
    encoder: str = "fallback"
    resnet_weights: str | None = None
    image: str = "pooled"
    start_timeout: float = 120.0
    action_timeout: float = 60.0
    check_timeout: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizons", checked_horizons(self.horizons))
        if self.platform not in (None, *PLATFORMS):
            raise ValueError(f"Unknown platform {self.platform!r}; choose from {PLATFORMS} or None.")
        for name in ("width", "height", "visibility_distance", "start_timeout", "action_timeout", "check_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}.")

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> ThorConfig:
        """Build from keyword options, rejecting unknown names with the list of known ones."""
        return from_options(cls, options, "thor backend")


def _bounded(check: Callable[[], T], timeout: float, what: str) -> T:
    """Run ``check`` in a daemon thread; ``ThorSetupError`` if it takes longer than ``timeout``."""
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["value"] = check()
        except BaseException as error:  # re-raised in the caller's thread
            result["error"] = error

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(timeout)
    if worker.is_alive():
        raise ThorSetupError(f"{what} did not finish within {timeout:g} s.")
    if "error" in result:
        raise result["error"]
    return result["value"]


def _cached_build(platform: str | None) -> dict[str, Any]:
    """Controller arguments selecting a build already in the ai2thor cache (never a download)."""
    import ai2thor.build
    import ai2thor.platform

    releases = Path.home() / ".ai2thor" / "releases"
    commit = ai2thor.build.COMMIT_ID
    for name in [platform] if platform else ["CloudRendering", "Linux64"]:
        build = ai2thor.build.Build(ai2thor.platform.STR_PLATFORM_MAP[name], commit, False, str(releases))
        if os.path.isfile(build.executable_path) and os.path.isfile(build.metadata_path):
            return {"commit_id": commit, "platform": build.platform}
    wanted = platform or "Linux64 or CloudRendering"
    raise ThorSetupError(
        f"No AI2-THOR build for ai2thor's commit {commit} ({wanted}) in {releases}; this backend never downloads one. "
        "Either pass local_executable_path=<path to a Unity player>, or fetch the build once on a machine with internet "
        '(python -c "from ai2thor.controller import Controller; Controller(download_only=True, platform=...)") and copy '
        f"its folder thor-<platform>-{commit} to {releases}."
    )


def _check_display(config: ThorConfig) -> str:
    """The X display to give the player; ``ThorSetupError`` when Linux64 cannot render on it."""
    display = config.x_display or os.environ.get("DISPLAY")
    if not config.require_display:
        return display or ":0"
    if not display:
        raise ThorSetupError(
            "AI2-THOR (Linux64) needs an X display and none is set: export DISPLAY=:0, pass x_display=':0', or start a "
            "virtual one (Xvfb :99 -screen 0 1024x768x24 &, then x_display=':99'); headless GPU machines can use "
            "platform='CloudRendering' (Vulkan) instead."
        )
    from ai2thor.platform import Linux64

    display = display if ":" in display else f":{display}"
    errors = _bounded(
        lambda: Linux64._validate_screen(display, config.width, config.height),
        config.check_timeout,
        f"Connecting to X display {display}",
    )
    if errors:
        raise ThorSetupError(
            f"X display {display} cannot run AI2-THOR: {'; '.join(errors)}. Start Xvfb or Xorg with GLX and 24-bit colour."
        )
    return display


def controller_arguments(config: ThorConfig, scene: str) -> dict[str, Any]:
    """Everything ``Controller(...)`` needs for ``scene``, after checking that it can start here."""
    if config.local_executable_path:
        player = Path(config.local_executable_path).expanduser()
        if not player.is_file():
            raise ThorSetupError(
                f"local_executable_path {player} does not exist; point it at an AI2-THOR Unity player."
            )
        if not os.access(player, os.X_OK):
            raise ThorSetupError(f"local_executable_path {player} is not executable (chmod +x {player}).")
        build: dict[str, Any] = {"local_executable_path": str(player)}
        platform = "Linux64"
    else:
        build = _bounded(
            lambda: _cached_build(config.platform), config.check_timeout, "Looking up cached AI2-THOR builds"
        )
        platform = build["platform"].name()
    if platform == "CloudRendering":
        if _bounded(lambda: ctypes.util.find_library("vulkan"), config.check_timeout, "Looking for Vulkan") is None:
            raise ThorSetupError(
                "platform CloudRendering needs the Vulkan loader (apt-get install libvulkan1) and an NVIDIA GPU with its "
                "Vulkan driver; use platform='Linux64' with an X display otherwise."
            )
        display = config.x_display
    else:
        display = _check_display(config)
    robothor = parse_scene(scene).dataset == "robothor"
    noise = {"movementGaussianSigma": 0.0, "rotateGaussianSigma": 0.0} if robothor else {}  # LoCoBot's default is noisy
    return {
        **noise,
        **build,
        "scene": scene,
        "width": config.width,
        "height": config.height,
        "x_display": display,
        "server_timeout": config.action_timeout,
        "server_start_timeout": config.start_timeout,
        "agentMode": "locobot" if robothor else "default",
        "gridSize": GRID_SIZE,
        "rotateStepDegrees": ROTATION_STEP,
        "snapToGrid": False,  # AI2-THOR refuses snapping with 45-degree turns: the grid is kept in Python
        "visibilityDistance": config.visibility_distance,
        "renderInstanceSegmentation": True,
    }


PLAYER_LOG = Path("~/.config/unity3d/Allen Institute for Artificial Intelligence/AI2-THOR/Player.log")


def _fifo_server_class() -> type:
    from ai2thor.fifo_server import FifoServer

    class EndAwareFifoServer(FifoServer):
        """ai2thor's FIFO server, except that a closed pipe (the player exited) ends a read at once:
        ai2thor's own read spins on it at 100% CPU until its timeout and then reports a timeout."""

        def _read_with_timeout(self, server_pipe: Any, message_size: int, timeout: float | None) -> bytes:
            deadline = None if timeout is None else time.monotonic() + timeout
            message = b""
            while len(message) < message_size:
                wait = None if deadline is None else max(deadline - time.monotonic(), 0.0)
                if not select.select([server_pipe], [], [], wait)[0]:
                    raise TimeoutError(f"Reading from AI2-THOR backend timed out (using {timeout}s) timeout.")
                part = os.read(server_pipe.fileno(), message_size - len(message))
                if not part:  # the player's end is closed: ai2thor reports the exit of an empty header
                    if message:
                        raise ConnectionError("The AI2-THOR player closed its pipe in the middle of a message.")
                    break
                message += part
            return message

    return EndAwareFifoServer


class _StartWatch:
    """Bounds a player's start to ``timeout``: once the player has exited, or ``timeout`` has passed
    (then it is killed), open the far end of any FIFO ai2thor still waits to open, so that its
    blocking ``open`` (it has no timeout) returns and the next read or write fails at once."""

    def __init__(self, timeout: float) -> None:
        self.timeout = timeout
        self.done = threading.Event()
        self.killed = False

    def start(self, server: Any) -> None:
        threading.Thread(target=self._watch, args=(server,), daemon=True).start()

    def _watch(self, server: Any) -> None:
        deadline = time.monotonic() + self.timeout
        while not self.done.wait(0.05):
            process = server.unity_proc
            late = time.monotonic() > deadline
            if late and process is not None and process.poll() is None:
                process.kill()
                self.killed = True
            if late or (process is not None and process.poll() is not None):
                for attribute, path, mode in (
                    ("server_pipe", server.server_pipe_path, os.O_WRONLY),
                    ("client_pipe", server.client_pipe_path, os.O_RDONLY),
                ):
                    if getattr(server, attribute) is None:
                        try:
                            os.close(os.open(path, mode | os.O_NONBLOCK))
                        except OSError:  # ai2thor is not waiting on it yet: try again
                            pass


def start_controller(config: ThorConfig, scene: str) -> Any:
    """A started ``ai2thor`` Controller showing ``scene``; ``ThorSetupError`` when it cannot start:
    at most ``start_timeout`` after starting the player, or as soon as the player exits.

    :param config: the backend's options.
    :param scene: the AI2-THOR scene to load first.
    """
    from ai2thor.controller import Controller
    from ai2thor.fifo_server import FifoServer

    watch = _StartWatch(config.start_timeout)
    server_class = _fifo_server_class()

    class GuardedController(Controller):
        def _build_server(self, host: str, port: int, width: int, height: int) -> None:
            if (
                self.server is None
                and self.server_class is FifoServer
                and FifoServer.server_type in self._build.server_types
            ):
                self.server = server_class(
                    width=width,
                    height=height,
                    timeout=self.server_timeout,
                    depth_format=self.depth_format,
                    add_depth_noise=self.add_depth_noise,
                )
                watch.start(self.server)
            super()._build_server(host, port, width, height)

    arguments = controller_arguments(config, scene)
    controller = None
    try:  # created before __init__ runs, so that a failed start can still stop the player
        controller = GuardedController.__new__(GuardedController)
        with warnings.catch_warnings():  # ai2thor hands Popen unity.log handles it never closes
            warnings.filterwarnings("ignore", message="unclosed file.*unity.log", category=ResourceWarning)
            controller.__init__(**arguments)
    except Exception as error:
        server = getattr(controller, "server", None)
        process = getattr(server, "unity_proc", None)
        if server is not None:
            server.stop()
        logs = f"See {Path(controller.log_dir) / 'unity.log'} and {PLAYER_LOG.expanduser()}."
        if watch.killed:
            raise ThorSetupError(
                f"The AI2-THOR player did not start scene {scene} within start_timeout={config.start_timeout:g} s "
                f"and was stopped; raise start_timeout if it is only slow. {logs}"
            ) from error
        if process is not None and process.poll() is not None:
            raise ThorSetupError(
                f"The AI2-THOR player exited with code {process.returncode} while starting scene {scene}. {logs}"
            ) from error
        raise ThorSetupError(
            f"The AI2-THOR player failed to start scene {scene} ({type(error).__name__}: {error}). {logs}"
        ) from error
    finally:
        watch.done.set()
    return controller
