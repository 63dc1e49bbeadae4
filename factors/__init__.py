"""Estimators: the paper's coupled Kalman filters, the GTSAM factors, and fixed-lag and batch
smoothing behind one interface. Imports only the data model in ``propsense`` (never
``frontend``).

    est = make_estimator("fixed-lag", vehicle, NoiseParams(), lag_s=1.0)
    for inp in inputs:                 # EstimatorInput per chunk
        row = est.push(inp)            # ESTIMATE_DTYPE rows emitted now (filtered)
    estimates = est.finish()           # ESTIMATE_DTYPE, one row per state, final
"""

from .backends import BACKENDS, BatchEstimator, FixedLagEstimator, KFEstimator, make_estimator
from .graph_factors import GraphModel
from .params import (
    FLAG_PREDICTED,
    FLAG_RESET,
    FLAG_RPM_INCOMPLETE,
    FLAG_UNOBSERVED,
    MAX_STEP_S,
    EstimatorInput,
    NoiseParams,
    StepTiming,
    empty_measurement,
)

__all__ = [
    "BACKENDS", "make_estimator", "KFEstimator", "FixedLagEstimator", "BatchEstimator", "GraphModel",
    "EstimatorInput", "NoiseParams", "StepTiming", "empty_measurement",
    "FLAG_PREDICTED", "FLAG_RPM_INCOMPLETE", "FLAG_UNOBSERVED", "FLAG_RESET", "MAX_STEP_S",
]
