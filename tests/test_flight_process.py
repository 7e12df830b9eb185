"""The aircraft in its own process (sim_bridge.flight_process): the same episode bit for bit as in the simulator's
process, and a clear error, never a hang, when the child fails or dies."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_sim.controllers import KalmanController
from kurl_msgs.config import load_config
from sim_bridge.flight import JsbsimUav
from sim_bridge.flight_process import FlightProcess, FlightProcessError, pack_kinematics, unpack_kinematics
from sim_bridge.simulator import Simulator

CFG = load_config().with_overrides(scene={"distractors": 1}, target={"motion": "random", "disturbance": "both"})


def _fly(sim: Simulator, steps: int, seed: int) -> list[tuple[bytes, bytes]]:
    """The encoded camera and UAV states of an episode flown by the Kalman-PID."""
    sim.reset(seed=seed)
    controller = KalmanController(CFG)
    controller.reset(sim.camera_state(), sim.uav_state())
    states = []
    for _ in range(steps):
        camera_state, uav_state = sim.camera_state(), sim.uav_state()
        states.append((camera_state.encode(), uav_state.encode()))
        decision = controller.step(camera_state, uav_state)
        sim.prefetch()
        sim.step(decision.setpoint)
    return states


def test_the_flight_process_flies_the_same_episodes(tmp_path):
    inline = Simulator(CFG, output_dir=tmp_path / "inline")
    expected = [_fly(inline, 60, seed) for seed in (3, 4)]
    inline.uav.close()
    with FlightProcess(CFG, tmp_path / "child") as uav:
        sim = Simulator(CFG, uav=uav)
        # two episodes: the child's aircraft is reset between them as the in-process one is
        assert [_fly(sim, 60, seed) for seed in (3, 4)] == expected


def test_a_periods_kinematics_cross_the_pipe_exactly(tmp_path):
    """What the child sends for a period is what its aircraft flew: every float bit for bit, of the same type, the
    arrays read-only as JsbsimUav makes them."""
    with JsbsimUav(CFG, output_dir=tmp_path) as uav:
        flown = [uav.reset(np.zeros(3), np.array([6.0, 1.0, 0.0]), np.random.default_rng(0), 12.0, 300.0)]
        flown += [uav.step(np.array([0.6 * k, 0.1 * k, 0.0]), np.array([6.0, 1.0, 0.0])) for k in range(1, 30)]
    for k in flown:
        back = unpack_kinematics(pack_kinematics(k))
        for field in dataclasses.fields(k):
            sent, got = getattr(k, field.name), getattr(back, field.name)
            assert type(got) is type(sent), field.name
            assert np.asarray(got).tobytes() == np.asarray(sent).tobytes(), field.name
        assert not back.pos_ned.flags.writeable and not back.vel_ned.flags.writeable


def test_a_child_that_dies_is_an_error_not_a_hang(tmp_path):
    with FlightProcess(CFG, tmp_path) as uav:
        sim = Simulator(CFG, uav=uav)
        sim.reset(seed=1)
        uav._proc.kill()
        uav._proc.join()
        with pytest.raises(FlightProcessError, match="stopped"):
            sim.prefetch()
            sim.step(sim.truth.gimbal_state)


def test_an_aircraft_the_child_cannot_load_is_named(tmp_path):
    cfg = CFG.with_overrides(uav={"aircraft": "no-such-plane"})
    with FlightProcess(cfg, tmp_path) as uav, pytest.raises(FlightProcessError, match="no-such-plane"):
        Simulator(cfg, uav=uav).reset(seed=1)
