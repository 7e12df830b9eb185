"""Real-time mode's rules: which of the commands that arrived during a step the simulator applies, and how it counts.

At the end of each period it applies, in this order of preference, the command answering step k; else the newest
command that arrived since, answering an earlier step of the episode (late: applied, counted in `commands_late`) or a
failsafe command (mode FAILSAFE, accepted whatever its step id, since a controller in failsafe has no step to answer;
counted in `failsafe_commands`); else it holds the last command. Every step without its own command in time counts in
`commands_missed`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from kurl_msgs.wire import GimbalCmd, GimbalMode


@dataclass(frozen=True)
class RealtimeChoice:
    """What real-time mode applies at the end of one step, and how it counts."""

    command: GimbalCmd | None  # None: hold the last command
    kind: str  # "on_time" | "late" | "failsafe" | "none"
    stale: int  # commands dropped as older than what was already applied, or of another episode


def choose_realtime_command(
    commands: list[GimbalCmd], episode: int, step: int, applied_step: int | None
) -> RealtimeChoice:
    """Real-time mode's choice among the commands that arrived during step `step` (in arrival order).

    The command answering this step wins. Otherwise the last to arrive of: a late command (this episode, newer than
    `applied_step`, the step of the last command applied) or a failsafe command. Anything else is stale.
    """
    on_time = fallback = None
    fallback_kind = "none"
    stale = 0  # includes commands superseded by a newer one of the same kind
    for cmd in commands:
        if cmd.episode == episode and cmd.step_id == step and cmd.mode != GimbalMode.FAILSAFE:
            stale += on_time is not None
            on_time = cmd
        elif cmd.mode == GimbalMode.FAILSAFE or (
            cmd.episode == episode and (applied_step is None or cmd.step_id > applied_step) and cmd.step_id < step
        ):
            stale += fallback is not None
            fallback, fallback_kind = cmd, "failsafe" if cmd.mode == GimbalMode.FAILSAFE else "late"
        else:
            stale += 1
    if on_time is not None:
        return RealtimeChoice(on_time, "on_time", stale + (fallback is not None))
    return RealtimeChoice(fallback, fallback_kind, stale)


@dataclass
class RealtimeCounts:
    missed: int = 0  # steps without their own command in time (late, failsafe and held ones)
    late: int = 0
    failsafe: int = 0
    overruns: int = 0  # steps whose own work ran past their deadline (the simulator fell behind the wall clock)


def sleep_until(deadline: float | None) -> None:
    """Sleep until time.perf_counter() reaches `deadline` (None: return at once)."""
    if deadline is not None:
        delay = deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
