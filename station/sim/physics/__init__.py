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

from station.lazy import lazy_exports

# Imported on first use: `import station.sim.physics.grades` need not load the simulator.
__getattr__, __dir__ = lazy_exports(__name__, {
    "station.sim.physics.axis": ("Axis", "AxisState"),
    "station.sim.physics.fixture_model": ("FixtureImperfections", "FixtureTruth"),
    "station.sim.physics.grades": ("GRADES", "Grade", "grade", "random_unit"),
    "station.sim.physics.imu_model": ("ImuErrors", "NoiseModel", "NoiseStream", "apply_errors"),
    "station.sim.physics.kinematics": ("c_b_i", "log_rotation", "true_increments"),
    "station.sim.physics.model": ("PhysicsModel",),
    "station.sim.physics.scenario": ("ScenarioConfig", "simulate_run"),
})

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
