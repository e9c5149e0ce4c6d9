"""Truth model of a simulated SRT: fixture kinematics, earth, gravity, IMU errors and noise.

The names below are the public API used by the IMU and fixture simulators and `simulate`.
"""

from station.sim.physics.axis import Axis, AxisState
from station.sim.physics.fixture_model import FixtureImperfections, FixtureTruth
from station.sim.physics.grades import GRADES, Grade, grade, random_unit
from station.sim.physics.imu_model import ImuErrors, NoiseModel, NoiseStream, apply_errors
from station.sim.physics.kinematics import c_b_i, log_rotation, true_increments
from station.sim.physics.model import PhysicsModel
from station.sim.physics.scenario import ScenarioConfig, simulate_run

__all__ = [
    "GRADES",
    "Axis",
    "AxisState",
    "FixtureImperfections",
    "FixtureTruth",
    "Grade",
    "ImuErrors",
    "NoiseModel",
    "NoiseStream",
    "PhysicsModel",
    "ScenarioConfig",
    "apply_errors",
    "c_b_i",
    "grade",
    "log_rotation",
    "random_unit",
    "simulate_run",
    "true_increments",
]
