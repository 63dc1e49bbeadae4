"""The flight and event-camera simulator (see README, "Simulator").

``simulate(out_dir, scenario, duration_s, seed, resolution, noise, force, progress)`` writes
a flight log; ``SCENARIOS`` lists the scripted flights; ``build_flight`` gives the
dynamics and the renderer without writing files (tests, benchmarks); ``fly_scenario`` the
target's flight alone.
"""

from .scenarios import SCENARIOS, Scenario, get_scenario
from .sensor import NOISE_LEVELS, noise_profile
from .simulator import SimulationSummary, build_flight, fly_scenario, rate_gains_from_physics, simulate

__all__ = ["simulate", "SimulationSummary", "build_flight", "fly_scenario", "SCENARIOS", "Scenario", "get_scenario",
           "NOISE_LEVELS", "noise_profile", "rate_gains_from_physics"]
