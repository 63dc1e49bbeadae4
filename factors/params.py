"""The estimators' input record and their one set of noise parameters.

Every back-end (``kf``, ``fixed-lag``, ``batch``) reads the same :class:`NoiseParams`, so a
comparison between them is a comparison of methods, not of tuning. The defaults were tuned
on the simulator's *validation* scenario only (see README, section "Estimators").
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields

import numpy as np

from propsense.records import MEASUREMENT_DTYPE

#: Estimate flag bits (``ESTIMATE_DTYPE['flag']``); 0 means a fully measured step.
FLAG_PREDICTED = 1  #: no usable position or b_z measurement at this step: predicted through
FLAG_RPM_INCOMPLETE = 2  #: some motor speed unknown; thrust/differential substituted (see models)
FLAG_UNOBSERVED = 4  #: no position measurement has been seen yet; position σ is the prior's
FLAG_RESET = 8  #: the fixed-lag smoother failed to solve and restarted from its last estimate

#: The longest step between two inputs the estimators take (predicted through in sub-steps of a
#: chunk); a longer one is refused, as a timestamp error more likely than a flight to predict through.
MAX_STEP_S = 60.0


@dataclass
class EstimatorInput:
    """One chunk's worth of input to an estimator.

    ``t_s``          the chunk's time on the event clock [s] (the measurement's stamp).
    ``omega_rad_s``  motor speeds Ω [rad/s], one per motor in ``VehicleConfig.motors`` order,
                     NaN where unknown. Online back-ends should be given the RPM as known
                     at ``t_s`` (causal); the batch smoother may be given centre-stamped RPM.
    ``measurement``  one ``MEASUREMENT_DTYPE`` row; it may be invalid or hold NaN.
    ``rpm_window_s`` the span of the window the RPM is a mean over (the frontend's FFT window,
                     2·(t_avail_s − t_s) of its RPM rows); 0 treats it as instantaneous. With a
                     window, the graph's torque model uses the RPM as what it is: the mean
                     angular acceleration over that window (see graph_factors.rate_window).
    ``rpm_centre_stamped`` the window is centred on ``t_s`` (batch) rather than ending at it.
    ``rpm_delay_s``  for causal RPM: how long after the instant it describes a motor speed
                     becomes known (half the FFT window: the newest window at ``t_s`` is centred
                     ``rpm_delay_s`` earlier). The fixed-lag back-end uses it when it
                     relinearises a step, by then older than the delay: the step's thrust and
                     torque are re-taken from the speeds pushed ``rpm_delay_s`` after it, which
                     describe the step itself. 0 (the default) takes the speeds as describing
                     ``t_s``.
    ``yaw_rad``      the heading assumed for the target (body x-axis azimuth in world) when
                     rotating the body-frame RPM differential into the world; the paper's
                     yaw-free model is 0. Yaw is unobservable from the ellipses, so this is an
                     assumption (e.g. the observer's heading, as motor assignment assumes).
    """

    t_s: float
    omega_rad_s: np.ndarray
    measurement: np.void | None = None
    yaw_rad: float = 0.0
    rpm_window_s: float = 0.0
    rpm_centre_stamped: bool = False
    rpm_delay_s: float = 0.0


@dataclass(frozen=True)
class NoiseParams:
    """Process and measurement noise shared by every back-end, with the physics behind each.

    The values were tuned through the real pipeline (simulator → frontend → measurements.csv / rpm.csv →
    estimators; fixed-lag lag 0.5 s) on tuning flights only, never on the test scenarios: those marked
    *validation* on the simulator's ``validation`` scenario (20 s, 640x360, seed 0 as ``propsense demo`` makes
    it, and since session 6 also seeds 100–103), those marked *eleven tuning flights* (since session 9) on those
    five seeds and ``validation_far``, ``validation_gusty`` and ``validation_dash``, seeds 0 and 1
    (``propsense.sim.scenarios``). Where the test flights were looked at all the same, a **Disclosure** below
    says so. ``bench/tune_estimators.py`` reproduces the residual statistics and the figures quoted here.
    e/σ is the RMS of error/σ (1 when consistent); "NEES in band" is the share of the time a back-end's 6-D
    NEES is inside its 95 % band, given as kf / fixed-lag / batch unless said otherwise.
    For scale: the synthetic-data defaults before left it at 0–2 %, the white-noise set before the bias states
    (``pos_cov_scale`` 40) at 59 / 82 / 85 %.

    Position / velocity (P ← F P Fᵀ + Q Δt, Q = diag(q_p I₃, q_v I₃); every back-end):
      ``q_pos``  [m²/s]   position random walk beyond v (sub-chunk motion the model misses). Default 1e-6;
                          the tuning record gives no figures for it.
      ``q_vel``  [m²/s³]  white-acceleration density: thrust-coefficient error (a few % of g), thrust
                          direction error, drag and wind. Default 0.0003 (*eleven tuning flights*, session
                          23), with the unmodelled-acceleration state on (``accel_bias_sigma``), which now
                          carries the wind and its gusts: 0.0003 and 0.0005 give the same figures, 0.001
                          fixed-lag / batch NEES in band 88.5 / 88.6 % against 89.3 / 89.4 %. From session 8
                          to 22 it was 0.003 (*validation*, without that state, with the fast position bias
                          τ_p 0.05 s, ``pos_bias_scale`` 1.0, ``pos_cov_scale`` 0.7; NEES in band 80.0 / 85.9
                          / 86.5 %; 0.002: fixed-lag 80.4 %, 0.005: batch 82.1 %). The KF's velocity noise is
                          its thrust-direction term, so its NEES does not move with q_vel. The larger values before (0.1 down to 0.01)
                          went with smaller position-bias scales. **Disclosure**: in session 6 seed 0 alone
                          had pointed to ``q_vel`` / ``pos_bias_scale`` 0.01 / 0.02, which the other four
                          seeds and the test flights did not bear out.
      ``thrust_dir_corr_s`` τ [s], KF only (the graphs estimate b_z jointly with v, so its uncertainty
                          reaches v through the motion prior): the KF's thrust direction is its estimate
                          b̂_z, uncertain by P_b and wrong for about τ, so v gets the extra density
                          (T/m)² P_b τ. Default 0.02 s (*validation*, rechecked through the frontend of
                          0b94267: KF NEES in band 80.0 %, velocity e/σ 0.92–1.08; 0.15: 70.3 %, e/σ
                          0.69–0.78; 0: 57.4 %, e/σ 1.9–2.5). 0 is the paper. P_b is the whole 3×3,
                          with a variance along b̂_z as large as across it (the orientation KF's Q is
                          isotropic and its re-normalisation leaves P_b alone), so the term is also a
                          thrust-magnitude noise of 0.05–0.15 m²/s³, the KF's vertical velocity noise.
                          Its tangent part alone, (I − b̂b̂ᵀ) P_b (I − b̂b̂ᵀ), with an explicit thrust
                          noise along b̂_z in its place, trades the KF's NEES against its height
                          (session 24, eleven tuning flights: 85.9 % in band with pz +16 % at the
                          speeds' measured thrust density 0.001 m²/s³ and τ 0.05 s; 79.9 % with every
                          RMSE within +2 % at 0.05), none as good on both, so it stays whole
                          (docs/estimators-tuning-log.md, session 24).
      ``rpm_staleness_scale`` c, KF only: causal RPM describes the instant d = ``rpm_delay_s`` (half the FFT
                          window, 50 ms) before it arrives, so while the acceleration changes the one the KF
                          integrates is wrong by about δa = a_k − a(t_k − d) for about d: v gets the extra
                          density c δa δaᵀ d. It is zero for the graphs by construction (the batch takes
                          centre-stamped RPM; the fixed-lag re-takes each step's thrust from the speeds d
                          later). Default 0.3 (*eleven tuning flights*, session 9): KF NEES in band 82.0 %
                          against 80.7 % at 0, dashes +4–6 points, far flights +4, validation seed 0 −3 (it
                          is under-confident already). 0 is the paper.
      ``q_thrust_partial``, ``q_thrust_blind`` [m²/s³], every back-end: where motor speeds are unknown (no
                          fresh RPM row, or gated; ``FLAG_RPM_INCOMPLETE``) their Ω² is substituted
                          (:func:`factors.inputs._condition_rpm_kernel`: the last one, rescaled by the change
                          of the motors known then and now; held when none is), so the thrust is wrong along
                          its own direction b and the velocity noise becomes Σ_v = (q_vel I + q_h b bᵀ) Δt,
                          q_h = ``q_thrust_partial`` while some speeds are known, ``q_thrust_blind`` when none
                          is (``StepData.thrust_noise_density``). Defaults 0.01 and 0.3, measured, not tuned
                          (session 14, eleven tuning flights, 767 substituted rows against the truth): the
                          substituted T/m is wrong by 0.23 m/s² RMS with one or two speeds unknown, 0.43 with
                          three, 1.29 with all four, correlated over ~0.08 s, so 2 σ² τ is about 0.01 and
                          0.3. With them the fixed-lag's NEES in band goes 84.0 → 84.9 %, its vz RMSE
                          −3.5 %. The grid was flat in NEES and its RMSE favoured partial 0.05. **Disclosure**:
                          the test flights, looked at with 0.05 first, had the fixed-lag's pz above the KF's
                          on aggressive_lateral and doubled on climb_descent; the kept value is the measured
                          one (docs/estimators-tuning-log.md, session 14). 0 and 0 are the model before (and the paper).
      ``drag_per_s`` κ [1/s]  linear drag over the mass, beyond the paper: a = (T/m) b_z + g − κ v in every
                          back-end (the KF's F and the graphs' motion prior; the wind it acts against is left
                          to ``q_vel``). Default None: the vehicle's ``VehicleConfig.drag_per_s``
                          (``linear_drag_n_s_m`` / mass in meta.toml; 0 when the log does not give it),
                          resolved when each estimator is made (:meth:`for_vehicle`); the model functions
                          read None as 0. Measured, not tuned: ``tune_estimators.py calibrate`` fits
                          r_xy = −κ v_xy + c to what the paper's a leaves out of the truth's acceleration:
                          0.119 /s on validation seed 0, against the simulator's 0.25 N/(m/s) on 2 kg, 0.125,
                          which it now writes into meta.toml; with it the vertical residual's low-frequency
                          density falls 0.010 → 0.0014 m²/s³. The README's figures were run at 0.12. 0 is the
                          paper's model.
      ``accel_bias_sigma`` σ_a [m/s²], ``accel_bias_tau_s`` τ_a [s], the graphs only (never the KF nor the
                          graph run as the KF): an unmodelled acceleration a_u (3-D), a first-order
                          Gauss–Markov state with stationary σ_a and time constant τ_a, in
                          a = (T/m) b_z + g − κ v + a_u. Why: the drag acts on the velocity through the air,
                          −κ (v − w), so a wind w puts κ w into the acceleration, and gusts vary it over
                          about a second (on the eleven tuning flights the residual of the model with the
                          drag has a mean of 0.07–0.18 m/s² in x, an SD of 0.06–0.11 per horizontal axis,
                          0.12–0.19 gusty, and an autocorrelation of 0.28–0.88 at 0.5 s). Defaults σ_a 0.1,
                          τ_a 5 s (*eleven tuning flights*, session 23, with ``q_vel`` 0.0003,
                          ``pos_bias_scale`` 1.5 and ``pos_bias_tau_s`` 0.04; the grid in
                          docs/estimators-tuning-log.md): fixed-lag / batch NEES in band 89.3 / 89.4 %
                          against 86.8 / 87.5 % at session 22's defaults (σ_a 0, ``q_vel`` 0.003,
                          ``pos_bias_scale`` 1.0, τ_p 0.05 s), RMSE (geometric mean) position within −3 /
                          +3 %, velocity 0 to −6 %, roll / pitch −4 to −10 %; σ_a 0.2 / 0.3 cost roll up to
                          +18 %, τ_a 2 / 10 / 20 s are within ±0.5 points. Chosen by a rule set before the
                          test flights were run: the best smoothers' NEES whose position RMSE stays within
                          +3 % for every back-end. Its cost: 25 states per graph step against 22, the
                          fixed-lag's p99 2.1 → 2.8–3.0 ms CPU on session 23's machine (50–54× the baseline
                          step against 34×), the batch 0.85–0.98 s against 0.94 s. 0 leaves the state out. Before session 23
                          σ_a was 0. Session 18 (eleven tuning
                          flights): σ_a 0.05, τ_a 1 s with ``q_vel`` 0.001 gave fixed-lag / batch NEES in
                          band 87.5 / 88.0 % against 86.8 / 87.5 % without, RMSE within −4 / +1 %; τ_a 0.5
                          or 2 s the same. Left off then because of its cost, for about half a point of NEES:
                          22 → 25 states per step, the fixed-lag step 1.32 → 1.67 ms median and 5.9 → 8.6 ms
                          p99 CPU, the batch of 6000 states 3.1 → 3.5 s (``bench/bench_estimators.py``).
                          **Disclosure**: the five test flights were run once with σ_a 0.05, ``q_vel`` 0.001,
                          before it was left off (on its cost alone): NEES 86.9 / 87.8 / 86.5 → 87.0 / 88.6 /
                          88.9 %, vz RMSE −5 / −6.5 %, the fixed-lag's pz +2 %. Session 8 had tried the same
                          state before the drag was modelled (σ_a 0.1–0.3): within ±1.3 points, not kept.
    Orientation, the paper's model (ω = k·ΔΩ², P ← P + Q Δt, Q = q_bz I₃; the KF, and a graph with
    ``GraphModel(rotation="paper")``):
      ``q_bz``   [1/s]    random walk of b_z that absorbs the error of the rate model (the causal RPM lags by
                          half its FFT window, and ω = k ΔΩ² is no dynamics). Default 10 (*validation*: KF
                          roll/pitch e/σ RMS 0.95; at 3 it was 1.4 and the RMSE larger, the rate model being
                          worse than the measurements).
    Orientation, the torque model (differential thrust → angular acceleration; the smoothers' default
    ``GraphModel(rotation="torque")``):
      ``q_bz_torque`` [1/s]   residual random walk of b_z once body rates are states (what the kinematics
                      ḃ = ω × b leaves out: the assumed heading that maps the body rates into the world, among
                      others). Default 3e-3 (*eleven tuning flights*, session 17): it brings the smoothers'
                      roll / pitch e/σ from 1.06 / 1.31 (fixed-lag) and 0.96 / 1.24 (batch) at 1e-3 to
                      0.95 / 1.18 and 0.88 / 1.13, NEES in band fixed-lag / batch 86.8 / 87.7 → 86.8 /
                      87.5 %; 1e-2 is under-confident (e/σ 0.79 / 0.95 and 0.74 / 0.92, batch RMSE +4–8 %).
                      1e-6 made b_z rigid on the rates.
      ``q_rate``      [rad²/s³] angular-acceleration density of the rates while the torque is known: the error
                      of the torque the frontend's speeds give. Measured (``tune_estimators.py rates``,
                      session 17, eleven tuning flights): RMS 1.0–2.5 rad/s², correlated over 30–100 ms, a
                      white-equivalent density 2σ²τ of 0.08–0.84 for the causal speeds the fixed-lag takes
                      (median 0.26) and 0.06–0.57 for the batch's centre-stamped ones. Default 0.6, at the
                      upper end, with β = 1 (*eleven tuning flights*: fixed-lag NEES in band 86.8 % against
                      85.7 at 0.15 and 86.6 at 1, batch 87.3–87.9 % throughout; at ``q_bz_torque`` 1e-3).
                      Before, 300 with β = 100: the rates held near τ/(Jβ) ≈ 0, the torque all but unused.
      ``q_rate_blind`` [rad²/s³] the same where the differential is unknown (a substituted speed zeroes the
                      torque, ``FLAG_RPM_INCOMPLETE``), so the vehicle's own angular acceleration is noise
                      too: the truth's τ/J has a white-equivalent density of 0.05–2.1 (mean 0.6; 0.1–0.2
                      hovering, ~2 in the dashes). Default 1.2 = ``q_rate`` + that mean (the tuning flights
                      are flat in it: 1 / 3 gave the same NEES).
      ``inertia_xx_kg_m2``, ``inertia_yy_kg_m2``  [kg m²] body inertia about x and y; the torque
                      τ_x = c_f Σ y_i Ω_i², τ_y = −c_f Σ x_i Ω_i² (hub positions from the vehicle) gives
                      ω̇ = τ/J − β ω. Default 0.0217 each, the simulated X500-class target's (README: the PX4
                      X500 airframe model); not tuned.
      ``rate_damping_per_s`` β  [1/s], the paper's ω̇ = −β ω (eq. quad_dynamics2) beside the torque,
                      discretised exactly (graph_factors.rate_transition). The simulated vehicle has no
                      damping: its ω̇ correlates 0.94–0.99 with the torque of its true motor speeds
                      (0.64–0.80 in gusts and far flights), the residual ω̇ − τ/J has RMS 0.33–0.37 rad/s²,
                      against 6–54 rad/s² for ω̇ + βω − τ/J at β = 100; a small β only bounds the drift of
                      the integrated torque error. Default 1 (*eleven tuning flights*, session 17, at
                      q_rate 0.3: fixed-lag / batch NEES in band 86.5 / 87.9 % at 1, 85.9 / 88.1 at 0.5,
                      86.7 / 87.5 at 2); β 1 with q_rate 0.6 against the earlier β 100 with q_rate 300:
                      fixed-lag 85.1 → 86.8 %, batch 84.4 → 87.7 %, fixed-lag RMSE roll / vy / py
                      −23 / −27 / −16 %.
      ``q_rate_windowed`` [rad²/s³] angular-acceleration density between RPM windows when the RPM is a window
                      mean (the rates then follow a random walk between the window factors, which carry the
                      torque). Default 50; only with ``rpm_window_s`` > 0, which ``propsense run`` never
                      sets; not retuned with β in session 17.
      ``sigma_window_rate`` [rad/s] σ of a window factor ω(t_end) − ω(t_start) = W (ᾱ + δ): RPM noise
                      through c_f/J times W, and the frontend's RPM filter lag. Default 0.1; windowed RPM
                      only, as above.
      ``q_torque_bias`` [rad²/s⁵] random walk of the torque bias δ (angular acceleration the hub geometry does
                      not explain: centre-of-mass offset, motor mismatch). Default 0.01 (session 17, eleven
                      tuning flights: 0.1 and 0.001 within ±1.3 points of NEES).
    Measurements (every back-end; validation residuals against the truth: ``tune_estimators.py calibrate``):
      ``bz_cov_scale``  σ_m of a b_z measurement is √(bz_cov_scale · tr C_bz / 2) from the frontend's own
                    b_z covariance C_bz (its error is 2-D, in the tangent plane). Default 1 (*validation*):
                    the frontend's C_bz is consistent (normalised RMS 0.88) and informative (residual RMS
                    per component 0.13–0.15 where C_bz says ≤ 0.24, 0.43 where it says 0.4–0.6). 0 uses
                    ``sigma_bz`` alone (the paper).
      ``sigma_bz``  floor on (and, without C_bz, the value of) σ_m of each b_z component (R_ori = σ_m² I₃,
                    the paper). Default 0.12 (*validation*; was 0.087), for the circle-ambiguity tails:
                    where the frontend claims σ < 0.19 the residual RMS is still 0.15. Overall the b_z RMS
                    is 0.26 per component, the angle error 13° median, 52° at p99.
      ``pos_cov_scale``  multiplies the frontend position covariance to give the *white* part of the
                    measurement noise. Default 0.7 (*validation*, session 8, with the fast position bias,
                    see ``pos_bias_tau_s``: NEES in band 80.0 / 85.9 / 86.5 % against 79.2 / 83.1 / 85.1 at
                    0.5 and 78.2 / 83.9 / 84.5 at 1.0). The values before (0.5–2.5) went with smaller
                    position-bias scales and older frontends; without the bias states it had to be 40.
      ``pos_cov_lateral_scale`` k: the frontend covariance's block across the camera ray is multiplied by
                    k, C + (k − 1) Π C Π with Π = I − r rᵀ, before the two scales above (so the white part
                    and the bias both carry it). The frontend states its lateral error too small against its
                    depth error (in part because its covariance's long axis is off the line of sight:
                    docs/estimators-tuning-log.md, "The covariance's orientation"): validation's PnP e/σ
                    is 1.39 across the ray against 0.92 along it. Default 1.5 (*validation*, frontend of
                    83c3d99: it took NEES in band 80.3 /
                    87.7 / 89.9 % to 79.8 / 93.1 / 93.9 %; 2 is under-confident across the ray, e/σ 0.8); through
                    the frontend of 8621369 the smoothers were still best at 1.5 (1: 75 / 83 / 83 %, 1.5:
                    70 / 86 / 84 %, 2: 67 / 84 / 82 %), the KF not. 1 is the frontend's own.
      ``pos_scatter_window_s``, ``pos_scatter_min_points``, ``pos_scatter_min_scale``  the covariance follows
                    the positions' local scatter (beyond the paper; causal): the frontend's covariance is
                    right in calm flight and several times too small in stretches (on validation the ratio
                    of the error to it, over 0.3 s windows, spans 0.4–4.4 from p10 to p90). Over the last
                    ``window`` of positions (at least ``min_points``) a quadratic in time is fitted to each
                    world axis and ŝ = Σ rᵀ C⁻¹ r / (3 (n − 3)) (``inputs._scatter_push_and_scale``); the
                    white part and the fast bias are multiplied by max(min_scale, ŝ), the slow bias by
                    max(1, ŝ). ŝ sees the error above the quadratic's band, not a bias; on validation its log
                    correlates 0.9 with the same windows' true error ratio. Defaults 0.3 s, 8 (*validation*,
                    session 8; off: 77.6 / 75.4 / 82.2 % against 78.9 / 78.4 / 85.8 % at the same noises;
                    0.2 s / 0.5 s no better). min_scale 0.2 (*eleven tuning flights*, session 9: 80.7 / 85.0
                    / 84.2 % against 79.9 / 82.0 / 81.7 at 1, the session-8 value): below 1 the scale also
                    shrinks a covariance the frontend states too wide, as in a calm hover in gusts
                    (``validation_gusty`` fixed-lag 70 / 65 % in band at 1, 86 / 74 % at 0.2), which the
                    validation seeds alone never fly. A window of 0 s turns it off.
      ``sigma_lat_floor_m`` [m] added in quadrature across the camera ray before scaling. Default 0
                    (*validation*; was 0.014, when the lateral residual was ~1.4 cm whatever the frontend's
                    σ: that residual is the image motion and the tilt, which the frontend's covariance now
                    carries; a constant floor over-stated the error of slow, level flights ~2×).
      ``sigma_lat_m``, ``sigma_depth_per_m2``  fallback when a measurement has no usable covariance: σ_lat
                    constant, σ_depth = k·Z² (disparity depth error grows with the square of the range Z).
                    Defaults 0.05 m and 0.03; the tuning record gives no figures for them.
    Measurement biases (beyond the paper; every back-end, the same model and noise in each). The frontend's
    position and b_z errors are correlated over many chunks (the same blobs and ellipse fits persist): on
    validation about half the normalised position error variance has a correlation time of ~1 s
    (autocorrelation 0.47 at one chunk, still 0.35 at 50 chunks), the b_z error a third of its variance over
    ~0.1 s. So the measurements carry first-order Gauss–Markov bias states: z_p = p + β_p + n_p and
    z_b = b_z + β_b + n_b with β_k = φ β_{k−1} + w_k, φ = exp(−Δt/τ), Cov w_k = (1 − φ²) Σ_β
    (stationary Σ_β).
      ``pos_bias_tau_s`` τ_p [s] of the position bias (3-D, world axes). Default 0.04 (*eleven tuning
                    flights*, session 23, with ``pos_bias_scale`` 1.5 and the acceleration state, see
                    ``accel_bias_sigma``; 0.03: fixed-lag / batch NEES in band 88.1 / 88.7 % with every
                    RMSE but the batch's pz (+1 %) 0–10 % lower, 0.05: 89.6 / 89.3 % with py +8 %). From session 8 to 22, 0.05
                    (*validation*, session 8, with ``pos_bias_scale`` 1.0, ``pos_cov_scale`` 0.7, ``q_vel`` 0.003): the depth
                    error's autocorrelation falls 0.45 / 0.29 / 0.18 / 0.10 at 1 / 3 / 8 / 20 chunks, a
                    correlated part as large as the white one over ~0.05–0.1 s, which a white model averages
                    as if independent. Five validation seeds: NEES in band 80.0 / 85.9 / 86.5 %, batch pz / px
                    2.02 / 2.01 cm, against 76.0 / 76.4 / 75.8 %, 2.39 / 3.38 cm at session 7's set (τ_p 1 s,
                    ``pos_bias_scale`` 0.02, ``pos_cov_scale`` 2.5, ``q_vel`` 0.01, without the scatter and
                    the re-stamped RPM); τ_p 0.03 / 0.08: 78.2 / 82.7 / 82.8 and 79.3 / 82.9 / 85.1. Tried in
                    session 8 and not kept: another scale for the bias's block across the ray, a vertical-only
                    extra velocity noise for the thrust magnitude, and an external-acceleration state for drag
                    and wind (see ``accel_bias_sigma``). Before, 1 s, through session 7 (the autocorrelation
                    is still 0.35–0.40 at 30–50 chunks); that slow part is now ``pos_bias_slow_tau_s``'s.
      ``pos_bias_scale`` Σ_βp = scale × the measurement's base covariance (the frontend's, with the lateral
                    scale and floor; the fallback model without one), held through gaps, so the bias grows with
                    the range as the frontend's error does. Default 1.5 (*eleven tuning flights*, session
                    23, with τ_p 0.04 s and the acceleration state; 2.0: 89.6 / 89.2 % with py +7 %, 2.5 at
                    τ_p 0.03 s: 88.8 / 88.6 %). From session 8 to 22, 1.0 (*validation*, session 8, with τ_p
                    0.05 s, see ``pos_bias_tau_s``; 0.7 / 1.5: 78.7 / 83.1 / 83.8 and 78.7 / 83.1 / 85.2 %).
                    Before, 0.02 (session 7, with τ_p 1 s), 0.05 (sessions 5–6) and 0.2; a bias scale of its
                    own along the camera ray (session 7) and a depth bias Σ_βp += (ε Z)² r rᵀ (session 6)
                    were tried and not kept. 0 removes the bias states (the paper's white-noise model); then
                    ``pos_cov_scale`` alone has to stand for the correlation.
      ``pos_bias_slow_tau_s``, ``pos_bias_slow_scale`` a second position bias β_p,slow beside the first
                    (z_p = p + β_p + β_p,slow + n_p), its own τ and Σ = scale × the same base covariance, off
                    when either is 0 or without the first. Why: the depth error decorrelates on two time
                    scales (autocorrelation 0.45 at one chunk, 0.10 at 20, still 0.04 at 50 and 0.02 at 80 on
                    validation); validation, 3.2–5.8 m away, barely shows the slow part, but a target 7–8.5 m
                    away does (its depth error is −1.3 % for seconds). Defaults 1 s, 0.02 (*validation*,
                    session 8: 81.1 / 85.6 / 85.2 % against 80.0 / 85.9 / 86.5 without it): validation alone
                    would leave it out; it is carried because the validation errors' own autocorrelation has
                    the slow part, at the smallest scale tried. Since session 9 the local scatter widens it
                    but never shrinks it (``StepData.bias_pos_slow_cov``; eleven tuning flights 82.0 / 85.0 /
                    84.2 → 82.1 / 85.1 / 84.6 %); scales 0.03 / 0.04 gave more NEES in band but validation_far_s0's
                    fixed-lag depth 0.97 / 1.02 of the KF's, against 0.92. **Disclosure**: it was added after
                    the test flights had shown the fast bias alone over-confident in depth beyond 7 m
                    (climb_descent batch NEES in band 67 %).
      ``bz_bias_tau_s``, ``bz_bias_scale`` the same for b_z: Σ_βb = scale × σ_m² I₃ (the b_z error's
                    autocorrelation is 0.26–0.37 at one chunk, ~0.1 at ten). Defaults 0.1 s, 0.2
                    (*validation*, session 8: 80.0 / 85.9 / 86.5 %, batch roll 1.38°, against 78.9 / 83.8 /
                    85.8 at 0.5; 0: 79.9 / 82.4 / 85.3, roll 1.78°; 0.1: roll 1.46°). 0 removes them.
      ``NoiseParams.paper()`` is the paper's KF exactly: no bias states, RPM gate, robust loss or drag, and no
                    thrust-direction, RPM-staleness or substituted-thrust term.
    Robust measurement loss (beyond the paper; the smoothers only: ``fixed-lag`` and ``batch``, never ``kf``
    nor the graph run as the KF, ``GraphModel(kf_linear=True)``):
      ``robust_huber_k`` the Huber threshold on each measurement's Mahalanobis norm ‖W r‖, in units of that
                    measurement's own σ (the norm of its 3 rows: 2.5 leaves 10 % of Gaussian residuals
                    beyond it, P(χ²₃ > 6.25), where 2.5σ per axis would leave 1.2 %),
                    applied to the position and the b_z rows by iteratively reweighted
                    least squares at every relinearisation (graph_factors.huber_sqrt_weights); 0 = Gaussian.
                    The frontend's errors are heavy-tailed (PnP depth median 3.7 cm, p95 25 cm on validation;
                    b_z 14° median, 65° at p99): a quadratic loss lets one mis-fitted outline drag the
                    smoothed trajectory. Default 2.5 (*validation*: fixed-lag RMSE z 7.10 cm against 7.17 at
                    0 and 7.33 at 4, with NEES in band fixed-lag / batch 81.4 / 83.0 %, where 1.5 had lower
                    RMSE but 79.5 / 78.6 %), rechecked in session 16 on the eleven tuning flights: fixed-lag
                    NEES in band 85.1 % at 2.5, 84.9 % at 2.0, 85.5 % at 4.0 with px, vx +2–3 %.
    Motor speeds (beyond the paper; every back-end, input conditioning, see inputs):
      ``rpm_gate_ratio`` g: a motor's Ω² outside [m/g, g m] of the median m over the motors is treated as
                    unknown (held). The frontend's rare wrong peaks sit at the band floor (~1500–1700 RPM
                    against 4700–5600: Ω² ratio ~0.1; validation: 19 of 7396 valid rows, which put up to
                    −5 m/s² into T/m and −87 rad/s² into the torque), while the true Ω² stay within ±10 % of
                    the median on validation. Default 2: a 5× margin on that spread. **Disclosure**: the truth
                    of every scenario, the test ones among them, stays inside +20 / −17 % (checked, not tuned
                    on). *validation*: kf / fixed-lag / batch pz RMSE 14.49 / 7.46 / 7.68 cm → 13.77 / 8.31 /
                    7.43, vz 0.52 / 0.10 / 0.12 → 0.43 / 0.09 / 0.10 m/s; the fixed-lag's pz is worse (3–6 s,
                    a partial view, where the wrong thrust dip happened to offset a drift). 0 turns the gate
                    off (the paper).
    Priors and numerics (no tuning recorded):
      ``init_sigma_pos_m`` σ of the position prior before any position measurement (default 10 m);
      ``init_sigma_vel``, ``init_sigma_bz``, ``init_sigma_rate``, ``init_sigma_torque_bias`` first-state priors
      (defaults 1 m/s, 0.2, 0.5 rad/s, 5 rad/s²; the last two with the torque model only);
      ``sigma_unit_norm`` soft ‖b_z‖ = 1 constraint in the graph (default 0.01; the KF renormalises instead).

    The session-by-session record (every grid point, the values before) is docs/noise-parameters-history.md.
    """

    q_pos: float = 1e-6
    q_vel: float = 0.0003
    drag_per_s: float | None = None
    q_bz: float = 10.0
    q_bz_torque: float = 3e-3
    q_rate: float = 0.6
    q_rate_blind: float = 1.2
    inertia_xx_kg_m2: float = 0.0217
    inertia_yy_kg_m2: float = 0.0217
    rate_damping_per_s: float = 1.0
    q_torque_bias: float = 0.01
    q_thrust_partial: float = 0.01
    q_thrust_blind: float = 0.3
    q_rate_windowed: float = 50.0
    sigma_window_rate: float = 0.1
    sigma_bz: float = 0.12
    bz_cov_scale: float = 1.0
    pos_cov_scale: float = 0.7
    sigma_lat_floor_m: float = 0.0
    thrust_dir_corr_s: float = 0.02
    rpm_staleness_scale: float = 0.3
    sigma_lat_m: float = 0.05
    sigma_depth_per_m2: float = 0.03
    init_sigma_pos_m: float = 10.0
    init_sigma_vel: float = 1.0
    init_sigma_bz: float = 0.2
    init_sigma_rate: float = 0.5
    init_sigma_torque_bias: float = 5.0
    sigma_unit_norm: float = 0.01
    pos_bias_tau_s: float = 0.04
    pos_bias_scale: float = 1.5
    bz_bias_tau_s: float = 0.1
    bz_bias_scale: float = 0.2
    robust_huber_k: float = 2.5
    rpm_gate_ratio: float = 2.0
    pos_cov_lateral_scale: float = 1.5
    pos_bias_slow_tau_s: float = 1.0
    pos_bias_slow_scale: float = 0.02
    pos_scatter_window_s: float = 0.3
    pos_scatter_min_points: int = 8
    pos_scatter_min_scale: float = 0.2
    accel_bias_sigma: float = 0.1
    accel_bias_tau_s: float = 5.0

    # Divisors (a process-noise density the graphs whiten by, a σ, an inertia, a prior's width):
    # 0 would divide by zero; and the position-covariance scales, at 0 of which every frontend
    # covariance would silently give way to the fallback model.
    _POSITIVE = ("q_pos", "q_vel", "q_bz", "q_bz_torque", "q_rate", "q_rate_blind", "q_torque_bias", "q_rate_windowed",
                 "inertia_xx_kg_m2", "inertia_yy_kg_m2", "init_sigma_pos_m", "init_sigma_vel", "init_sigma_bz",
                 "init_sigma_rate", "init_sigma_torque_bias", "sigma_unit_norm", "sigma_bz", "sigma_lat_m",
                 "sigma_depth_per_m2", "sigma_window_rate", "pos_cov_scale", "pos_cov_lateral_scale")

    def __post_init__(self):
        """Refuse a value no model can use, naming the field: every parameter is a variance
        density, a σ, a time constant, a scale or a count, a finite real number ≥ 0 (> 0 for
        ``_POSITIVE``; 0 switches the others' term off), stored as a float; an integer ≥ 1 for
        ``pos_scatter_min_points``; ``drag_per_s`` may be None: the vehicle's."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "drag_per_s" and value is None:
                continue
            if f.name == "pos_scatter_min_points":
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                    raise ValueError(f"NoiseParams.{f.name} must be an integer >= 1, got {value!r}")
                object.__setattr__(self, f.name, int(value))  # a plain int (numpy's does not go to JSON)
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"NoiseParams.{f.name} must be a number, got {value!r}")
            positive = f.name in self._POSITIVE
            if not (math.isfinite(value) and (value > 0 if positive else value >= 0)):
                raise ValueError(f"NoiseParams.{f.name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
            object.__setattr__(self, f.name, float(value))

    @property
    def accel_bias(self) -> bool:
        """The graphs carry an unmodelled-acceleration state (``accel_bias_sigma`` > 0)."""
        return self.accel_bias_sigma > 0 and self.accel_bias_tau_s > 0

    @property
    def drag(self) -> float:
        """κ [1/s] as the model functions use it: ``drag_per_s``, 0 when unresolved (None)."""
        return 0.0 if self.drag_per_s is None else float(self.drag_per_s)

    def for_vehicle(self, vehicle) -> "NoiseParams":
        """These parameters with ``drag_per_s`` resolved: the vehicle's κ when None."""
        from dataclasses import replace

        return self if self.drag_per_s is not None else replace(self, drag_per_s=float(vehicle.drag_per_s))

    @property
    def pos_bias(self) -> bool:
        """Position-measurement bias states are carried (``pos_bias_scale`` > 0)."""
        return self.pos_bias_scale > 0 and self.pos_bias_tau_s > 0

    @property
    def pos_bias_slow(self) -> bool:
        """A second, slower position bias is carried besides the first (both scales > 0)."""
        return self.pos_bias and self.pos_bias_slow_scale > 0 and self.pos_bias_slow_tau_s > 0

    @property
    def pos_bias_slow_ratio(self) -> float:
        """Σ_βp,slow / Σ_βp: the slow bias's stationary covariance in units of the first's."""
        return self.pos_bias_slow_scale / self.pos_bias_scale if self.pos_bias_slow else 0.0

    @property
    def bz_bias(self) -> bool:
        """b_z-measurement bias states are carried (``bz_bias_scale`` > 0)."""
        return self.bz_bias_scale > 0 and self.bz_bias_tau_s > 0

    def paper(self) -> "NoiseParams":
        """These noises on the paper's model: white measurement noise (no bias states), every
        motor speed taken as given (no consistency gate), no drag (a = (T/m) b_z + g) and the
        KF's process noise exactly as the paper's (no thrust-direction, RPM-staleness or
        substituted-thrust term)."""
        from dataclasses import replace

        return replace(self, pos_bias_scale=0.0, bz_bias_scale=0.0, thrust_dir_corr_s=0.0, rpm_staleness_scale=0.0,
                       robust_huber_k=0.0, rpm_gate_ratio=0.0, drag_per_s=0.0, q_thrust_partial=0.0, q_thrust_blind=0.0)


def empty_measurement(t_s: float) -> np.void:
    """A ``MEASUREMENT_DTYPE`` row with nothing valid in it (NaN values, both flags False)."""
    m = np.zeros(1, MEASUREMENT_DTYPE)[0]
    for name in MEASUREMENT_DTYPE.names:
        if MEASUREMENT_DTYPE[name].kind == "f":
            m[name] = np.nan
    m["t_s"] = t_s
    m["reason"] = 1
    return m


@dataclass
class StepTiming:
    """Wall and CPU (this process) time of each ``push`` [s], for the benchmark; on a busy
    machine the CPU time is the one that does not count other processes' turns."""

    push_s: list = field(default_factory=list)
    push_cpu_s: list = field(default_factory=list)
