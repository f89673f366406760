"""calibrate — fit Grigoryan's sand constants to measured peak and quasi-steady forces.

Public API::

    tests = calibrate.load_tests("my_tests.csv")            # validated, every problem at once
    result = calibrate.fit(tests, model="analytic", free=("M", "n", "A", "B", "G", "alpha"),
                           optimizer="lm", state_dir="out/fit")   # resumable
    calibrate.write_report(result, tests, "out/fit")        # result.json, summary.md, plots

Command line: ``jaxpen-calibrate DATA.csv --free M,n,A,B,G,alpha --model analytic --out DIR``.
"""

from .data import DataError, Measurement, TestSet, load_tests
from .fit import DEFAULT_FREE, FitResult, ParameterSpace, StateMismatch, fit, residual_function
from .model import AnalyticModel, MPMModel, Model, PistonModel, make_model, mpm_available
from .report import write_report

__all__ = ["load_tests", "TestSet", "Measurement", "DataError", "fit", "FitResult",
           "ParameterSpace", "residual_function", "StateMismatch", "DEFAULT_FREE", "Model",
           "AnalyticModel", "PistonModel", "MPMModel", "make_model", "mpm_available",
           "write_report", "data_path"]


def data_path(name: str = "twin.csv") -> str:
    """Path of a bundled data file (``twin.csv``: synthetic; ``template.csv``: to fill in)."""
    import os
    return os.path.join(os.path.dirname(__file__), "data", name)
