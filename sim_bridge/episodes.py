"""The simulator process's episodes: the world stepped against the controller on the bus, and every step recorded.

Lockstep (default): for each step k the simulator publishes the states of step k and blocks until the gimbal command
for step k arrives; a missing controller is a clear error after a timeout, never a silent freewheel. Real time: it
paces to the wall clock and never waits for a command (sim_bridge.realtime says which command it applies). A
controller that dies costs nothing but misses; one that comes back takes over again.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim_bridge.metrics import EpisodeMetrics
from sim_bridge.node import SimNode
from sim_bridge.realtime import RealtimeCounts, choose_realtime_command, sleep_until
from sim_bridge.recorder import RunRecorder
from sim_bridge.simulator import Simulator


@dataclass(frozen=True)
class Pacing:
    """How the episodes meet the wall clock."""

    realtime: bool  # never wait for a command
    rtf: float | None  # pace to this real-time factor; None: as fast as lockstep goes


class EpisodeRunner:
    """Flies episodes of `sim` against the controller behind `node`, into `recorder`."""

    def __init__(self, sim: Simulator, node: SimNode | None, recorder: RunRecorder, pacing: Pacing, autopilot=None,
                 step_times: np.ndarray | None = None, video=None,
                 pointing: Callable[[Simulator], np.ndarray] | None = None) -> None:  # fmt: skip
        """`node` None with `pointing`: no controller, the simulator points the camera itself (the truth-fed bound)."""
        self.sim, self.node, self.recorder, self.pacing, self.autopilot = sim, node, recorder, pacing, autopilot
        self.video = video  # a sim_bridge.camera_video.CameraVideo, or None
        self.pointing = pointing
        self.counts = RealtimeCounts()
        # (step wall time, wait for the command) per step, seconds; allocated by the caller up front, so that
        # measuring a soak does not itself grow the resident memory it measures
        self.step_times = step_times
        self.steps_done = 0
        self.command_wait_s = 0.0  # lockstep: time spent waiting for commands, after the work that overlaps them
        self._controller_lost_seen = 0

    def fly_episode(self, episode: int, seed: int) -> tuple[EpisodeMetrics, int]:
        """One episode from a reset with `seed`; returns its metrics and its count of missed commands."""
        sim, node, cfg = self.sim, self.node, self.sim.cfg
        sim.reset(seed=seed, episode=episode)
        steps = cfg.time.episode_steps
        pace_start = time.perf_counter()
        last_setpoint = sim.truth.gimbal_state.copy()
        applied_step: int | None = None
        missed = 0
        for k in range(steps):
            step_start = time.perf_counter()
            if node is not None:
                node.publish(sim, last_step=k == steps - 1)
            sim.prefetch()  # overlaps the controller's decision
            if self.video is not None:  # the frame of step k, drawn while the controller decides
                self.video.add(sim.camera, sim.truth, episode)
            if self.autopilot is not None:
                self.autopilot.update(sim.truth.sim_time_us, sim.truth.uav)
            rtf = self.pacing.rtf
            deadline = pace_start + (k + 1) * cfg.time.control_period_s / rtf if rtf else None
            if self.pointing is not None:
                cmd, waited, missed_step = None, math.nan, False
                last_setpoint = self.pointing(sim)
                sleep_until(deadline)
            elif self.pacing.realtime:
                cmd, applied_step, missed_step = self._realtime_command(episode, k, deadline, applied_step)
                waited = math.nan
            else:
                wait_start = time.perf_counter()
                cmd = node.wait_command(episode, k, cfg.network.lockstep_timeout_s)
                arrived = time.perf_counter()
                self.command_wait_s += arrived - wait_start
                waited = arrived - step_start
                sleep_until(deadline)
                missed_step = False
            missed += missed_step
            if cmd is not None:
                last_setpoint = cmd.setpoint
            mode = -1 if cmd is None else cmd.mode
            self.recorder.record(episode, sim.truth, last_setpoint, mode, missed_step)
            sim.step(last_setpoint)
            if node is not None and node.controller_lost != self._controller_lost_seen:
                self._controller_lost_seen = node.controller_lost
                print(f"sim: controller gone at episode {episode} step {k}; holding the last command", file=sys.stderr)
            if self.step_times is not None:
                self.step_times[self.steps_done] = (time.perf_counter() - step_start, waited)
            self.steps_done += 1
        self.counts.missed += missed
        return self.recorder.end_episode(episode), missed

    def _realtime_command(self, episode: int, step: int, deadline: float, applied_step: int | None):
        """At the step's deadline, the command real time applies: (command or None, applied step, missed)."""
        if time.perf_counter() > deadline:
            self.counts.overruns += 1
        sleep_until(deadline)
        choice = choose_realtime_command(self.node.arrived_commands(), episode, step, applied_step)
        self.node.stale += choice.stale
        self.counts.late += choice.kind == "late"
        self.counts.failsafe += choice.kind == "failsafe"
        if choice.kind in ("on_time", "late"):
            applied_step = choice.command.step_id
        return choice.command, applied_step, choice.kind != "on_time"


def episode_line(m: EpisodeMetrics, missed: int | None) -> str:
    """The per-episode line the simulator prints."""

    def fmt(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    parts = [
        f"episode {m.episode:3d}",
        f"CLE median {fmt(m.cle_px_median, '7.1f')} px",
        f"lost {m.lost_frames_percent:5.1f} %",
        f"p {fmt(m.recognition_p_mean, '.3f')}",
        f"zoom {m.zoom_mean:5.0f}x",
    ]
    if m.ro_percent is not None:
        parts.append(
            f"Ro {m.ro_percent:5.1f} % ({'inFoV' if m.infov else 'outFoV'}, zoom {m.zoom_at_loss:.0f}x at loss)"
        )
    if missed is not None:
        parts.append(f"missed {missed}")
    return "  ".join(parts)
