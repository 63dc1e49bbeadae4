"""propsense: relative state of a quadrotor from an event camera watching its propellers.

The package ``propsense`` holds the data model (events, flight logs, camera and vehicle
configuration, frame conventions), the readers and writers, the simulator, the pipeline and
the CLI. ``frontend`` (events -> measurements) and ``factors`` (estimators) import only the
data model from here; ``eval`` reads their outputs.
"""

__version__ = "0.1.0"
