"""The paper's published figures (Thakur et al., Section IV), quoted beside ours.

Table I and II are over the five test sequences (real flights, 143–197 Hz blade-passage,
IMX636); Table III is the KF pipeline's state RMSE, mean ± std (ddof = 0) over the same
five sequences. These are constants for comparison only; nothing here is computed.
"""

from __future__ import annotations

#: Table I: per detector, MAE ± std [RPM], RMSE ± std [RPM], MAPE [%], Pearson correlation.
TABLE_I = {
    "cc": {"mae_rpm": (136.2, 63.0), "rmse_rpm": (360.9, 55.0), "mape_pct": 2.75, "corr": 0.442},
    "hdbscan": {"mae_rpm": (135.3, 63.3), "rmse_rpm": (360.6, 54.5), "mape_pct": 2.73, "corr": 0.445},
}

#: Table II: per propeller (image-quadrant id) MAE [RPM] and correlation.
TABLE_II = {
    "cc": {"mae_rpm": {1: 117.6, 2: 171.7, 3: 127.2, 4: 128.2}, "corr": {1: 0.372, 2: 0.281, 3: 0.461, 4: 0.655}},
    "hdbscan": {"mae_rpm": {1: 117.1, 2: 172.3, 3: 122.8, 4: 129.1}, "corr": {1: 0.373, 2: 0.281, 3: 0.471, 4: 0.655}},
}

#: Table III, "Mean ± Std" row: position [m], velocity [m/s] RMSE per axis; roll, pitch [deg].
TABLE_III = {
    "pos_rmse_m": ((0.30, 0.35), (0.12, 0.07), (0.90, 0.22)),
    "vel_rmse_mps": ((0.40, 0.34), (0.19, 0.09), (0.46, 0.17)),
    "roll_rmse_deg": (5.72, 1.70),
    "pitch_rmse_deg": (9.18, 2.29),
}
