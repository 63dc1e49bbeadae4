"""Estimators: the paper's coupled Kalman filters, the custom GTSAM factors, and fixed-lag
and batch smoothing behind one interface. Imports only the data model in ``propsense``
(never ``frontend``)."""
