"""The shipped defaults of the calibration layer (data files in calibrate/data/)."""
import os

DATA = os.path.join(os.path.dirname(__file__), "data")
#: the UCS config of the default calibration (the main job)
DEFAULT_CONFIG = os.path.join(DATA, "default.toml")
#: the rock of the main job (``bpmjax-calibrate rocks``)
DEFAULT_ROCK = "lac_du_bonnet"
#: the example sweep file
DEFAULT_SWEEP = os.path.join(DATA, "sweep.toml")
