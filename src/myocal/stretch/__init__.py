"""Stretch experiments: trials, simulation with any registered muscle model, calibration, the study.

* :mod:`~myocal.stretch.trials` -- trial files, stimulation detection, the length filter, phases;
* :mod:`~myocal.stretch.simulation` -- :func:`simulate` a trial, :class:`StretchModel`;
* :mod:`~myocal.stretch.metrics` -- errors per trial and phase, pooled errors;
* :mod:`~myocal.stretch.calibration` -- one Ipopt NLP on the simulator's own grid;
* :mod:`~myocal.stretch.study` -- calibrate several models, predict other trials.

The models are the records of :mod:`myocal.muscle` (``hill``, ``hill+titin``, ``dm``, or any
registered one); the starts and bounds of the cat soleus calibrations are the table
``myocal/stretch/data/cat_soleus.toml``.
"""

from .simulation import STEP, StretchModel, simulate, simulate_dm, simulate_hill, simulation_grid
from .trials import Trial, detect_stimulation, filtered_length, load_trial, trial_phases

__all__ = ["STEP", "StretchModel", "Trial", "detect_stimulation", "filtered_length", "load_trial", "simulate",
           "simulate_dm", "simulate_hill", "simulation_grid", "trial_phases"]
