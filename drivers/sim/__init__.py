"""The simulated robot: a MuJoCo plant with the paper's error sources behind the driver API.

``SimDriver.from_preset("prototype", seed=0)`` is the default robot; ``README.md`` beside
this file describes the model, the knobs, the presets and their numbers.
"""

from drivers.sim.config import DEFAULT_PRESET, PRESETS, SimConfig, load_config
from drivers.sim.driver import SimDriver
from drivers.sim.plant import Plant, TruthFrame

__all__ = ["DEFAULT_PRESET", "PRESETS", "Plant", "SimConfig", "SimDriver", "TruthFrame", "load_config"]
