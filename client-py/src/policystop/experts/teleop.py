"""Keyboard teleoperation: a person drives the tool through the arm's IK and keeps episodes.

    TeleopExpert(env, seed)        a WaypointExpert whose commanded tool pose moves by keys;
                                   act() is the demonstrators' own IK step (WaypointExpert.act,
                                   here without action noise)
    Teleoperation(task, out, ...)  a session: the task in a pybullet GUI window, the key map and
                                   the episode's status on screen, episodes seeded seed_start,
                                   seed_start + 1, ...; the ones the user keeps go to a store
        .run() -> TeleopReport

Keys (read with pybullet.getKeyboardEvents from the window; `key_help`): the arrows or W/S/A/D move
the tool horizontally along the world axis nearest to the view's forward and right directions
(the robot base's axes are the world's in every task), Q/PageUp and E/PageDown up and down,
Z/C turn it about the vertical; K keeps the episode, X or Backspace discards it, R restarts the
same seed, Esc (or closing the window) quits. A motion key held moves the commanded pose
`speed` m/s; each control step (10 Hz, the env's rate, paced in real time) turns it into the
joint-delta action. An episode starts with its first motion key and stops at the task's success
or the step limit, waiting for K or X.

Kept episodes are written in the demonstrations' format (docs/dataset-format.md): state and
action per step, `seed` and `success` per episode, committed one by one; the store's attributes
say `source: "teleop"`. A person's keys are not reproducible, but an episode is: the env is
seeded by its seed, so replaying its recorded actions from reset(seed) gives its states again.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb

from policystop.data import Episode, EpisodeStore, EpisodeWriter
from policystop.data.store import StoreError
from policystop.envs.base import SUB_STEPS, TIME_STEP, CaregivingEnv, quat_multiply
from policystop.envs.registry import TASKS, env_id_of, make_env
from policystop.experts.base import WaypointExpert
from policystop.horizon import MAX_EPISODE_STEPS

GENERATOR = "keyboard-teleop"
SOURCE = "teleop"
CONTROL_PERIOD = TIME_STEP * SUB_STEPS  # s: the env's control step, 10 Hz
DEFAULT_SPEED = 0.1  # m/s of the commanded tool position while a motion key is held
TURN_SPEED = 0.6  # rad/s about the vertical while Z or C is held
MAX_LEAD = 0.05  # m: the commanded position stays this close to the tool (a blocked arm)

ESCAPE = 27
# key code -> motion in view axes (forward, right, up) or a turn (+1 anticlockwise from above)
MOTION_KEYS = {
    pb.B3G_UP_ARROW: (1, 0, 0), ord("w"): (1, 0, 0),
    pb.B3G_DOWN_ARROW: (-1, 0, 0), ord("s"): (-1, 0, 0),
    pb.B3G_RIGHT_ARROW: (0, 1, 0), ord("d"): (0, 1, 0),
    pb.B3G_LEFT_ARROW: (0, -1, 0), ord("a"): (0, -1, 0),
    pb.B3G_PAGE_UP: (0, 0, 1), ord("q"): (0, 0, 1),
    pb.B3G_PAGE_DOWN: (0, 0, -1), ord("e"): (0, 0, -1),
}
TURN_KEYS = {ord("z"): 1, ord("c"): -1}
COMMAND_KEYS = {ord("k"): "keep", ord("x"): "discard", pb.B3G_BACKSPACE: "discard",
                ord("r"): "retry", ESCAPE: "quit"}

# The window's view of each scene at the start (the user may turn it with the mouse, and the
# motion keys follow): the wheelchair from the person's front-right, the bed from its head end.
CAMERAS = {
    "sitting": {"distance": 1.2, "yaw": 60.0, "pitch": -20.0, "target": (0.1, -0.15, 1.0)},
    "lying": {"distance": 1.5, "yaw": 90.0, "pitch": -35.0, "target": (-0.1, 0.3, 0.7)},
}


def view_axes(yaw_degrees: float) -> tuple[np.ndarray, np.ndarray]:
    """(forward, right): the horizontal world axes nearest to a view's forward and right.

    pybullet's camera with yaw 0 looks along +y; the yaw turns it anticlockwise seen from above.
    """
    quarter = round(math.radians(yaw_degrees + 90.0) / (math.pi / 2)) % 4
    forward = np.array([(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0)][quarter], float)
    right = np.array([forward[1], -forward[0], 0.0])
    return forward, right


def axis_name(vector: np.ndarray) -> str:
    index = int(np.argmax(np.abs(vector)))
    return ("+" if vector[index] > 0 else "-") + "xyz"[index]


def key_help(yaw_degrees: float) -> list[str]:
    """The key map, naming the world axis each motion key moves along in the current view."""
    forward, right = view_axes(yaw_degrees)
    return [
        f"Up/W, Down/S: forward/back ({axis_name(forward)}/{axis_name(-forward)})",
        f"Left/A, Right/D: left/right ({axis_name(-right)}/{axis_name(right)})",
        "Q/PageUp, E/PageDown: up/down (+z/-z)",
        "Z/C: turn the tool left/right   Ctrl + mouse drag: turn the view",
        "K: keep the episode   X/Backspace: discard   R: restart the seed   Esc: quit",
    ]


class TeleopExpert(WaypointExpert):
    """The commanded tool pose moves by key presses instead of towards waypoints; `act` is the
    demonstrators' IK step, without the demonstrators' action noise (a person is noisy enough)."""

    action_noise = 0.0

    def plan(self):
        return None  # no waypoint: the commanded pose stays where the keys left it

    def nudge(self, translation=(0.0, 0.0, 0.0), turn: float = 0.0) -> None:
        """Move the commanded position by `translation` (world, m) and turn the commanded
        orientation by `turn` rad about the vertical; the position stays within MAX_LEAD of the
        tool, so a blocked or out-of-reach arm does not wind the command up."""
        if self.commanded_position is None:
            self.reset()
        position, _ = self.env.tool_pose()
        target = self.commanded_position + np.asarray(translation, float)
        lead = target - position
        distance = float(np.linalg.norm(lead))
        if distance > MAX_LEAD:
            target = position + lead * (MAX_LEAD / distance)
        self.commanded_position = target
        if turn:
            about_z = pb.getQuaternionFromAxisAngle((0, 0, 1), float(turn))
            self.commanded_orientation = quat_multiply(about_z, self.commanded_orientation)


@dataclass
class TeleopReport:
    task: str
    out: Path
    kept: int           # episodes kept in this session
    discarded: int      # episodes discarded or restarted in this session
    stored: int         # episodes in the store after the session
    next_seed: int
    quit: bool          # the user quit (Esc or the window closed) before `episodes` were kept


class WindowClosed(Exception):
    """The pybullet window went away (Esc, or its close button)."""


class Hud:
    """Lines of text fixed to the top left of the window's view (pybullet debug text)."""

    def __init__(self, client: int, size: float = 1.3):
        self.client, self.size = client, size
        self._items: dict[int, int] = {}
        self._shown: dict[int, tuple[str, tuple]] = {}
        self._view = None

    def _positions(self, count: int) -> list[np.ndarray]:
        camera = pb.getDebugVisualizerCamera(physicsClientId=self.client)
        width, height, projection = camera[0], camera[1], camera[3]
        forward = np.array(camera[5]) / np.linalg.norm(camera[5])
        right = np.array(camera[6]) / np.linalg.norm(camera[6])
        up = np.array(camera[7]) / np.linalg.norm(camera[7])
        eye = np.array(camera[11]) - forward * camera[10]
        depth = 0.5  # m in front of the eye: before the scene
        half_height = depth / projection[5]  # projection[5] = 1 / tan(fov_y / 2)
        half_width = half_height * width / max(height, 1)
        return [eye + forward * depth + right * (-0.97 * half_width)
                + up * ((0.93 - 0.062 * i) * half_height) for i in range(count)]

    def show(self, lines: list[tuple[str, tuple]]) -> None:
        camera = pb.getDebugVisualizerCamera(physicsClientId=self.client)
        view = tuple(camera[8:11]) + tuple(camera[11])
        moved, self._view = view != self._view, view  # the user turned the view: redraw all
        positions = None
        for index, line in enumerate(lines):
            if not moved and self._shown.get(index) == line:
                continue
            if positions is None:
                positions = self._positions(len(lines))
            text, color = line
            self._items[index] = pb.addUserDebugText(
                text, positions[index].tolist(), textColorRGB=color, textSize=self.size,
                replaceItemUniqueId=self._items.get(index, -1), physicsClientId=self.client)
            self._shown[index] = line


def _pybullet_keys(client: int) -> Callable[[], dict[int, int]]:
    return lambda: pb.getKeyboardEvents(physicsClientId=client)


class Teleoperation:
    """One teleoperation session on `task`, keeping episodes into the store at `out`.

    `episodes`: stop after this many kept episodes (None: until the user quits). `keys` returns
    pybullet's keyboard events (default: the window's); `realtime` paces the loop at the control
    rate. With render_mode None (no window) the session runs on the given `keys` alone.
    """

    def __init__(self, task: str, out: str | Path, seed_start: int = 0,
                 episodes: int | None = None, max_steps: int = MAX_EPISODE_STEPS,
                 speed: float = DEFAULT_SPEED, render_mode: str | None = "human",
                 keys: Callable[[], dict[int, int]] | None = None, realtime: bool = True,
                 log: Callable[[str], None] = print):
        if task not in TASKS:
            raise ValueError(f"teleoperation runs policystop's own tasks ({', '.join(TASKS)}), "
                             f"not {task!r}")
        self.task, self.out = task, Path(out)
        self.seed_start, self.episodes, self.max_steps = seed_start, episodes, max_steps
        self.speed, self.step_m = speed, speed * CONTROL_PERIOD
        self.turn_rad = TURN_SPEED * CONTROL_PERIOD
        self.render_mode, self.realtime, self.log = render_mode, realtime, log
        self._keys = keys
        self.first_seed, self.stored = self._resume_point()

    # ----------------------------------------------------------------- the store
    def _resume_point(self) -> tuple[int, int]:
        """(first seed of this session, episodes already stored); refuses a store of another
        task or of other episodes than teleoperated ones, before anything is opened."""
        if not self.out.exists():
            return self.seed_start, 0
        store = EpisodeStore(self.out)
        if store.is_plain_replay_buffer:
            raise StoreError(f"{store.describe()}: teleoperated episodes cannot be appended to it")
        if store.attrs.get("task") not in (None, self.task):
            raise StoreError(f"{self.out} holds task {store.attrs.get('task')!r}, "
                             f"not {self.task!r}")
        if len(store) and store.attrs.get("source") != SOURCE:
            raise StoreError(f"{self.out} holds {store.attrs.get('generator', 'other')} episodes; "
                             "teleoperated ones go to a store of their own")
        seed = max(self.seed_start, int(store.attrs.get("next_seed", self.seed_start)))
        if len(store):
            seed = max(seed, int(store.meta("seed").max()) + 1)
        return seed, len(store)

    def _attrs(self, env: CaregivingEnv) -> dict:
        return {"task": self.task, "env_id": env_id_of(self.task), "generator": GENERATOR,
                "source": SOURCE, "obs_dim": env.obs_dim, "act_dim": 7,
                "control_hz": round(1 / CONTROL_PERIOD), "max_steps": self.max_steps,
                "seed_start": self.seed_start,
                "teleop": {"speed_m_per_s": self.speed, "turn_rad_per_s": TURN_SPEED}}

    # ----------------------------------------------------------------- the session
    def run(self) -> TeleopReport:
        env = make_env(self.task, max_steps=self.max_steps, render_mode=self.render_mode)
        gui = self.render_mode == "human"
        keys = self._keys or _pybullet_keys(env.client)
        hud = Hud(env.client) if gui else None
        if gui:
            # no side panels, no built-in shortcuts (W: wireframe, ...), no dragging bodies, no
            # shadows (cheaper to draw for software OpenGL, on a machine without a GPU)
            for flag in (pb.COV_ENABLE_GUI, pb.COV_ENABLE_KEYBOARD_SHORTCUTS,
                         pb.COV_ENABLE_MOUSE_PICKING, pb.COV_ENABLE_SHADOWS):
                pb.configureDebugVisualizer(flag, 0, physicsClientId=env.client)
            pb.resetDebugVisualizerCamera(cameraTargetPosition=CAMERAS[env.posture]["target"],
                                          cameraDistance=CAMERAS[env.posture]["distance"],
                                          cameraYaw=CAMERAS[env.posture]["yaw"],
                                          cameraPitch=CAMERAS[env.posture]["pitch"],
                                          physicsClientId=env.client)
        kept = discarded = 0
        seed, quit_ = self.first_seed, False
        self.log(f"teleop {self.task}: {self.stored} episodes in {self.out}; first seed {seed}")
        for line in key_help(CAMERAS[env.posture]["yaw"]):
            self.log("  " + line)
        try:
            with EpisodeWriter(self.out, attrs=self._attrs(env), flush_every=1) as writer:
                while self.episodes is None or kept < self.episodes:
                    try:
                        outcome, episode, steps = self._episode(env, seed, keys, hud, kept,
                                                                writer.n_episodes)
                    except Exception:  # pybullet calls fail in several ways once it is gone
                        if not gui or pb.isConnected(env.client):
                            raise
                        outcome, episode, steps = "quit", None, 0  # Esc, or the window closed
                    if outcome == "quit":  # the unkept episode's seed is the next one's
                        quit_ = True
                        self.log(f"seed {seed}: not kept; quitting")
                        break
                    if outcome == "retry":
                        discarded += 1
                        self.log(f"seed {seed}: restarted after {steps} steps")
                        continue
                    if outcome == "keep":
                        writer.append(episode)
                        kept += 1
                        self.log(f"seed {seed}: kept ({episode.length} steps, success "
                                 f"{episode.meta['success']}); {writer.n_episodes} in {self.out}")
                    elif outcome == "discard":
                        discarded += 1
                        self.log(f"seed {seed}: discarded after {steps} steps")
                    seed += 1
                    writer.update_attrs({"next_seed": seed})
                stored = writer.n_episodes
        finally:
            env.close()
        return TeleopReport(task=self.task, out=self.out, kept=kept, discarded=discarded,
                            stored=stored, next_seed=seed, quit=quit_)

    def _episode(self, env: CaregivingEnv, seed: int, keys, hud: Hud | None, kept: int,
                 stored: int) -> tuple[str, Episode | None, int]:
        """Runs one episode until a command: (keep|discard|retry|quit, the episode if kept, its
        steps)."""
        client = env.client
        gui = hud is not None
        observation, info = env.reset(seed=seed)
        expert = TeleopExpert(env, seed)
        expert.reset()
        env.render()
        states, actions, success, done = [], [], False, False
        self.log(f"seed {seed}: ready (press a motion key to start)")
        next_tick = time.monotonic()
        while True:
            events = keys()
            if gui and not pb.isConnected(client):
                raise WindowClosed
            # commands act on the key's release: one per press, however long it is held
            command = next((COMMAND_KEYS[k] for k, state in events.items()
                            if k in COMMAND_KEYS and state & pb.KEY_WAS_RELEASED), None)
            if command == "keep" and not states:
                command = None  # nothing to keep yet
            if command is not None:
                break
            translation, turn = self._motion(events, hud, env)
            if not done and (states or translation.any() or turn):
                expert.nudge(translation, turn)
                action = expert.act(observation)
                states.append(observation)
                actions.append(action)
                observation, _, terminated, truncated, info = env.step(action)
                success = success or bool(info["success"])
                done = terminated or truncated
                env.render()
            if gui:
                hud.show(self._status(env, seed, len(states), kept, stored, info, done, success))
            if self.realtime:  # the control rate in real time; a slow step is not caught up
                next_tick += CONTROL_PERIOD
                time.sleep(max(0.0, next_tick - time.monotonic()))
                next_tick = max(next_tick, time.monotonic() - CONTROL_PERIOD)
        if command != "keep":
            return command, None, len(states)
        return "keep", Episode(state=np.asarray(states, np.float32),
                               action=np.asarray(actions, np.float32),
                               meta={"seed": int(seed), "success": bool(success)}), len(states)

    def _motion(self, events: dict[int, int], hud: Hud | None, env) -> tuple[np.ndarray, float]:
        """The commanded pose's change this step from the motion keys held (or tapped)."""
        yaw = (pb.getDebugVisualizerCamera(physicsClientId=env.client)[8] if hud is not None
               else CAMERAS[env.posture]["yaw"])
        forward, right = view_axes(yaw)
        held = [k for k, state in events.items()
                if state & (pb.KEY_IS_DOWN | pb.KEY_WAS_TRIGGERED)]
        direction = np.zeros(3)
        turn = 0.0
        for key in held:
            if key in MOTION_KEYS:
                ahead, sideways, vertical = MOTION_KEYS[key]
                direction += ahead * forward + sideways * right + vertical * np.array([0, 0, 1.0])
            turn += TURN_KEYS.get(key, 0)
        norm = float(np.linalg.norm(direction))
        translation = direction / norm * self.step_m if norm > 0 else direction
        return translation, float(np.sign(turn)) * self.turn_rad

    def _status(self, env, seed: int, step: int, kept: int, stored: int, info: dict, done: bool,
                success: bool) -> list[tuple[str, tuple]]:
        yaw = pb.getDebugVisualizerCamera(physicsClientId=env.client)[8]
        dark, green, red = (0.05, 0.05, 0.25), (0.0, 0.45, 0.0), (0.6, 0.0, 0.0)
        lines = [(f"policystop teleop: {self.task}", dark)]
        lines += [(line, dark) for line in key_help(yaw)]
        lines.append((f"kept {kept} this session, {stored} in {self.out.name}", dark))
        if step == 0:
            state, color = "press a motion key to start", dark
        elif done:
            state = ("success" if success else "step limit") + ": K keep, X discard"
            color = green if success else red
        else:
            state, color = "running", dark
        # the one line that changes every step (each text drawn costs the window a frame)
        lines.append((f"seed {seed}   step {step}/{env.max_steps}   progress "
                      f"{float(info.get('progress', 0.0)):.2f}   success "
                      f"{'yes' if success else 'no'}   {state}", color))
        return lines
