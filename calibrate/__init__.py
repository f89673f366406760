"""calibrate — fit soil constants (Grigoryan's sand by default, any ``jaxpen`` soil model) to
measured peak and quasi-steady forces.

Public API::

    tests = calibrate.load_tests("my_tests.csv")            # validated, every problem at once
    # the main job: the MPM solver itself, coarse to fine, each stage from the previous answer
    stages = [calibrate.Stage(calibrate.AnalyticModel()),
              calibrate.Stage(calibrate.MPMModel(resolution=4)),
              calibrate.Stage(calibrate.MPMModel(resolution=6))]
    staged = calibrate.fit_stages(tests, stages, free=("A", "B", "alpha"),
                                  state_dir="out/fit")     # resumable, stage by stage
    staged.final.stderr, staged.discretisation              # the two uncertainties
    # or a working stage of two resolutions Richardson-extrapolated to the continuum
    calibrate.ExtrapolatedModel(calibrate.MPMModel(resolution=4),
                                calibrate.MPMModel(resolution=7), order=2.0)
    calibrate.write_report(staged.final, tests, "out/fit", staged=staged)

    result = calibrate.fit(tests, model="analytic", free=("M", "n", "A", "B", "G", "alpha"),
                           optimizer="lm", state_dir="out/fit1")  # one model, resumable
    calibrate.fit(tests, "mpm", base=jaxpen.TabulatedSoil())  # another soil model: its own
                                                              # default_free constants

Command line: ``jaxpen-calibrate DATA.csv --free M,n,A,B,G,alpha --model analytic --out DIR``.
"""

from .data import DataError, Measurement, TestSet, load_tests
from .fit import fit, residual_function
from .space import DEFAULT_FREE, ParameterSpace
from .state import StateMismatch
from .statistics import FitResult
from .model import (AnalyticModel, ExtrapolatedModel, MPMModel, Model, PistonModel, make_model,
                    richardson_weight)
from .report import write_report
from .stages import Stage, StagedFit, fit_stages
from .blind import BlindPrediction, predict_held_out
from .profile import LossProfile, loss_profile

__all__ = ["load_tests", "TestSet", "Measurement", "DataError", "fit", "FitResult",
           "ParameterSpace", "residual_function", "StateMismatch", "DEFAULT_FREE", "Model",
           "AnalyticModel", "PistonModel", "MPMModel", "ExtrapolatedModel", "richardson_weight",
           "make_model", "Stage",
           "StagedFit", "fit_stages", "BlindPrediction", "predict_held_out", "LossProfile",
           "loss_profile", "write_report",
           "data_path"]


def data_path(name: str = "twin.csv") -> str:
    """Path of a bundled data file (``continuum_twin.csv``, ``twin.csv``: synthetic;
    ``template.csv``: to fill in)."""
    import os
    return os.path.join(os.path.dirname(__file__), "data", name)
