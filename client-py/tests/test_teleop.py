"""Keyboard teleoperation (policystop.experts.teleop, `policystop teleop`).

The first test runs the command for real: a pybullet GUI window on an Xvfb display, driven by key
events that xdotool sends through the X server, exactly as a keyboard's (scripts/bootstrap.sh
installs Xvfb, xdotool and the software OpenGL; the test does not skip without them). The others
run the session's logic on a window-less env with scripted keyboard events.
"""

from __future__ import annotations

import os
import queue
import re
import select
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pybullet as pb
import pytest

from policystop.data import Episode, EpisodeStore, EpisodeWriter
from policystop.data.store import StoreError
from policystop.envs import TASKS, make_env
from policystop.experts.teleop import (CAMERAS, ESCAPE, SOURCE, Teleoperation, TeleopExpert,
                                       view_axes)

WINDOW_NAME = "Bullet Physics"  # pybullet's GUI window is "Bullet Physics ExampleBrowser ..."


# --------------------------------------------------------------------------------------------
# The real window under Xvfb
# --------------------------------------------------------------------------------------------

@pytest.fixture
def display():
    """A fresh Xvfb server on a display number it picks itself (-displayfd): ':N'."""
    for tool in ("Xvfb", "xdotool"):
        if shutil.which(tool) is None:
            pytest.fail(f"{tool} is missing: scripts/bootstrap.sh (install_system_packages) "
                        "installs it")
    read_end, write_end = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write_end), "-screen", "0",
                               "1280x1024x24", "-nolisten", "tcp"], pass_fds=(write_end,),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.close(write_end)
    try:
        ready, _, _ = select.select([read_end], [], [], 30)
        number = os.read(read_end, 64).decode().strip() if ready else ""
        if not number.isdigit():
            server.kill()
            pytest.fail(f"Xvfb did not start: {server.communicate(timeout=10)[1].decode()[-2000:]}")
        yield f":{number}"
    finally:
        os.close(read_end)
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=10)


class Lines:
    """A process's stdout, line by line, waited on with timeouts."""

    def __init__(self, stream):
        self.seen: list[str] = []
        self._queue: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, pattern: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._queue.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                break
            self.seen.append(line)
            if re.search(pattern, line):
                return line
        raise AssertionError(f"no line matching {pattern!r} within {timeout} s; stdout so far:\n"
                             + "\n".join(self.seen))


def test_keys_sent_through_x_move_the_spoon_and_keep_an_episode(display, tmp_path):
    out = tmp_path / "teleop.zarr"
    env = dict(os.environ, DISPLAY=display)
    stderr = open(tmp_path / "stderr.txt", "w+")

    def xdotool(*args: str) -> str:
        return subprocess.run(["xdotool", *args], env=env, check=True, capture_output=True,
                              text=True, timeout=30).stdout

    def hold(key: str, seconds: float) -> None:
        xdotool("keydown", key)
        time.sleep(seconds)
        xdotool("keyup", key)
        time.sleep(0.3)

    process = subprocess.Popen(
        [sys.executable, "-m", "policystop.cli", "teleop", "--task", "feeding", "--out", str(out),
         "--seed-start", "40", "--episodes", "3"],
        env=env, stdout=subprocess.PIPE, stderr=stderr, text=True)
    lines = Lines(process.stdout)
    try:
        lines.wait_for(r"^seed 40: ready", timeout=90)
        window = xdotool("search", "--sync", "--name", WINDOW_NAME).split()[0]
        xdotool("windowfocus", "--sync", window)
        # Seed 40: move right for a while, then discard it (X): nothing may be written.
        hold("Right", 1.5)
        xdotool("key", "x")
        discarded = lines.wait_for(r"^seed 40: discarded after \d+ steps", timeout=15)
        lines.wait_for(r"^seed 41: ready", timeout=30)
        # Seed 41: hold the up arrow for about 15 control steps at the rate the first episode
        # ran at (a loaded machine's software OpenGL may fall behind 10 Hz), keep it (K), quit.
        rate = max(1, int(re.search(r"after (\d+) steps", discarded)[1])) / 1.8
        hold("Up", min(15 / rate, 12.0))
        xdotool("key", "k")
        lines.wait_for(r"^seed 41: kept", timeout=15)
        lines.wait_for(r"^seed 42: ready", timeout=30)
        xdotool("key", "Escape")
        assert process.wait(timeout=30) == 0
        summary = lines.wait_for(r"^feeding: kept 1, discarded 1 this session", timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)
        stderr.seek(0)
        log = stderr.read()[-3000:]
        stderr.close()
    assert "1 episodes in" in summary, log

    store = EpisodeStore(out)
    assert len(store) == 1
    assert store.meta("seed").tolist() == [41]
    assert store.attrs["source"] == SOURCE and store.attrs["task"] == "feeding"
    assert store.attrs["next_seed"] == 42  # quitting at seed 42 leaves it to the next session
    episode = store[0]
    assert episode.state.shape[1] == 25 and episode.action.shape[1] == 7
    assert episode.length >= 8, f"only {episode.length} control steps of a held key"
    # Up moves along the horizontal world axis nearest to the view's forward direction: the
    # window starts looking at the person from the front, so it is -x (towards the face).
    forward, _ = view_axes(CAMERAS["sitting"]["yaw"])
    np.testing.assert_array_equal(forward, [-1, 0, 0])
    moved = episode.state[-1, :3] - episode.state[0, :3]  # spoon position (robot base frame)
    assert moved[0] < -0.06, f"the spoon moved {moved} m, not along -x"
    assert np.abs(moved[1:]).max() < 0.3 * abs(moved[0]), f"the spoon moved {moved} m"
    # Every action of the held key pushed the same way: the spoon never went back along +x.
    assert np.diff(episode.state[:, 0]).max() < 0.003

    # The person's keys are not reproducible, the episode is: its actions from reset(seed) in a
    # window-less env give back its states exactly.
    replay = make_env("feeding")
    observation, _ = replay.reset(seed=41)
    states = []
    for action in episode.action:
        states.append(observation)
        observation, *_ = replay.step(action)
    replay.close()
    np.testing.assert_array_equal(np.asarray(states, np.float32), episode.state)


# --------------------------------------------------------------------------------------------
# The session's logic, on scripted keyboard events (no window)
# --------------------------------------------------------------------------------------------

DOWN, RELEASED = pb.KEY_IS_DOWN | pb.KEY_WAS_TRIGGERED, pb.KEY_WAS_RELEASED


def scripted(*ticks: dict[int, int]):
    """pybullet-style keyboard events, one dict per control step, then Esc."""
    events = iter([*ticks, {ESCAPE: RELEASED}])
    return lambda: next(events, {ESCAPE: RELEASED})


def hold(key: int, steps: int) -> list[dict[int, int]]:
    return [{key: DOWN}] * steps + [{key: RELEASED}]


def session(out, keys, **kwargs) -> Teleoperation:
    return Teleoperation("feeding", out, render_mode=None, keys=keys, realtime=False,
                         log=lambda line: None, **kwargs)


def test_kept_episodes_append_over_sessions_with_fresh_seeds(tmp_path):
    out = tmp_path / "teleop.zarr"
    up, keep, discard, retry = pb.B3G_UP_ARROW, ord("k"), ord("x"), ord("r")
    first = session(out, scripted(*hold(up, 6), {keep: RELEASED},
                                  *hold(up, 3), {discard: RELEASED},
                                  *hold(ord("q"), 5), {keep: RELEASED}), seed_start=7).run()
    assert (first.kept, first.discarded, first.stored, first.quit) == (2, 1, 2, True)
    store = EpisodeStore(out)
    assert store.meta("seed").tolist() == [7, 9]
    assert store.meta("length").tolist() == [7, 6]  # a started episode steps on without keys
    assert not store.meta("success").any()
    assert store.attrs["next_seed"] == 10 and store.attrs["source"] == SOURCE
    # Q moved the spoon up, and only up.
    moved = store[1].state[-1, :3] - store[1].state[0, :3]
    assert moved[2] > 0.02 and np.abs(moved[:2]).max() < 0.3 * moved[2]

    # A second session appends after every seed the first one used (kept or discarded; the one
    # it quit at was not used); R restarts
    # the same seed, and K without a step keeps nothing.
    second = session(out, scripted({keep: RELEASED}, *hold(up, 2), {retry: RELEASED},
                                   *hold(up, 4), {keep: RELEASED}), seed_start=0,
                     episodes=1).run()
    assert (second.kept, second.discarded, second.stored, second.quit) == (1, 1, 3, False)
    store = EpisodeStore(out)
    assert store.meta("seed").tolist() == [7, 9, 10]
    assert store.meta("length").tolist() == [7, 6, 5]
    assert store.attrs["next_seed"] == 11


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_can_be_teleoperated(task, tmp_path):
    out = tmp_path / f"{task}.zarr"
    keys = scripted(*hold(ord("q"), 5), {ord("k"): RELEASED})
    report = Teleoperation(task, out, render_mode=None, keys=keys, realtime=False,
                           log=lambda line: None, episodes=1).run()
    assert (report.kept, report.stored) == (1, 1)
    store = EpisodeStore(out)
    assert store.attrs["task"] == task and store[0].state.shape[1] == store.attrs["obs_dim"]
    moved = store[0].state[-1, :3] - store[0].state[0, :3]  # the tool, robot base frame
    assert moved[2] > 0.02 and np.abs(moved[:2]).max() < 0.5 * moved[2], moved


def test_the_teleop_expert_is_the_demonstrators_ik_without_noise():
    env = make_env("feeding")
    env.reset(seed=3)
    expert = TeleopExpert(env, seed=3)
    expert.reset()
    start, _ = env.tool_pose()
    # Without a key the commanded pose stays put: the action only holds the arm.
    for _ in range(3):
        env.step(expert.act())
    held, _ = env.tool_pose()
    assert np.linalg.norm(held - start) < 0.01
    # A nudge is clamped to MAX_LEAD ahead of the tool, however far it is asked to go.
    expert.nudge((0.0, 0.0, 1.0))
    assert expert.commanded_position[2] - held[2] == pytest.approx(0.05, abs=1e-9)
    for _ in range(10):
        env.step(expert.act())
    assert env.tool_pose()[0][2] - held[2] > 0.03
    env.close()


def test_a_store_of_other_episodes_is_refused(tmp_path):
    out = tmp_path / "scripted.zarr"
    with EpisodeWriter(out, attrs={"task": "feeding", "generator": "scripted-demonstrator"}) as w:
        w.append(Episode(state=np.zeros((2, 25), np.float32), action=np.zeros((2, 7), np.float32),
                         meta={"seed": 0, "success": True}))
    with pytest.raises(StoreError, match="a store of their own"):
        session(out, scripted())
    with pytest.raises(StoreError, match="holds task 'feeding'"):
        Teleoperation("bed_bathing", out, render_mode=None)
    with pytest.raises(ValueError, match="own tasks"):
        Teleoperation("assistive:feeding", tmp_path / "x.zarr", render_mode=None)
