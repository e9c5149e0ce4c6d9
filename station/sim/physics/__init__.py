"""Truth model of a simulated SRT: fixture kinematics, earth, gravity, IMU errors and noise.

Online (the fixture and IMU simulators share one model)::

    site = Site(45.0, 100.0, fixture_heading_deg=30.0)
    fixture = FixtureTruth.for_site(site, FixtureImperfections.random(1e-3, seed=1))
    model = PhysicsModel(site, random_unit("tactical", 1), GRADES["tactical"].noise,
                         fixture, sample_rate_hz=1000.0, seed=1)
    model.clock = SimClock(speed=50.0)          # optional: commands never precede now()
    model.fixture.outer.move_relative(model.command_time(), 360.0, 30.0, 60.0)
    t, dtheta, dv = model.generate(1000)       # next samples, rad and m/s, raw IMU output

Offline: ``simulate_run(ScenarioConfig(grade="tactical", noise=False, seed=1))`` returns
a station.recording.Recording of the Table 1 sequences and the truth dictionary.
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
