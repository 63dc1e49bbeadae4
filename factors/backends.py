"""The three back-ends behind one interface (:func:`make_estimator`).

Every back-end takes :class:`~factors.params.EstimatorInput` chunks through ``push`` and
returns ``ESTIMATE_DTYPE`` rows (position, velocity, roll, pitch and 1σ from marginal
covariances, ``flag``):

``kf``        the paper's coupled KFs, one compiled call per step. ``push`` returns the
              filtered estimate of the step; ``finish`` all filtered estimates.
``fixed-lag`` iSAM2 through ``gtsam.IncrementalFixedLagSmoother``. ``push`` returns the
              newest state's estimate (filtered: conditioned on data up to now; it and its
              covariance are iSAM2's marginal of the root clique); states whose age reaches
              ``lag_s`` are emitted, smoothed, into ``.smoothed`` (checked every
              ``emit_period_s``, so each is smoothed over at least ``lag_s``, at most
              ``lag_s + emit_period_s`` plus one step; their covariances come from a chain
              recursion over the same linear factors, :class:`factors.graph.WindowChain`, equal
              to iSAM2's marginals). ``finish`` returns the smoothed rows of every pushed
              state (those still in the window at the end are smoothed over what remains).
              Each step's factor is relinearised twice at the smoothed estimate, 8–11 and
              20–23 chunks later: in batches every ``relinearize_every`` (4) chunks for the
              factors at least ``relinearize_after`` (8), then ``relinearize_again_after``
              (20) chunks old (the first sooner when the lag would read the state out first);
              each time with the thrust and torque of the speeds that describe the step
              (``EstimatorInput.rpm_delay_s``).
``batch``     whole-log smoothing by Gauss–Newton driven from Python over the hand-linearised
              factors: without RPM windows the graph is a chain, solved by a compiled block-
              tridiagonal Cholesky (:func:`factors.graph.chain_solve`, GTSAM's multifrontal
              Cholesky on a chain) with the marginals by its backward recursion; with them
              (or should Cholesky fail) as GTSAM JacobianFactors eliminated by GTSAM.
              ``push`` only stores; ``finish`` returns the smoothed trajectory.
              Given ``EstimatorInput.rpm_window_s`` it adds RPM-window factors (the RPM as
              the mean angular acceleration over its FFT window): more accurate in fast
              manoeuvres, several times slower (the factors span ~10 states). ``fixed-lag``
              and ``kf`` take the RPM as instantaneous whatever the window.

Every back-end starts at the first chunk with a position measurement. The chunks before it
(the frontend's first chunks, before its tracks take IDs) get the first-state prior's estimate,
flagged ``FLAG_UNOBSERVED``, and are not part of the filter or graph: the prior of the
measurement-bias states is the stationary covariance of the first measurement's error, which
is not known before it (before, the fallback model at 5 m — σ_depth 0.75 m — stood for it, and
its slow decay, τ_p = 1 s, left the first ~2 s of depth loosely tied to the measurements: the
smoothers' pz 3–8 cm off in their first second on validation, against the KF's < 1 cm).

``.timing.push_s`` / ``push_cpu_s`` hold the wall and CPU time of every ``push`` (the
fixed-lag's include the read-out of the smoothed states and their covariances; a push after a
long step includes its sub-steps, :meth:`_Estimator._push_substeps`).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import replace

import gtsam
import numpy as np

from propsense.config import VehicleConfig
from propsense.records import ESTIMATE_DTYPE

from .graph import (
    StepArrays, chain_covariances, chain_solve, estimates_from_states, gaussian_from_conditional, one_step,
    prior_rows, state_row, state_rows, step_blocks, torque_constants,
    WindowChain, window_blocks, window_pairs,
)
from .graph_factors import B, P, V, GraphModel, jacobian_factor, state_layout
from .inputs import InputConditioner, StepData, step_data, vector_time_and_position_ok
from .kf import ROW_VALUES, PaperKF, estimate_row, initial_prior, rows_from_values
from .params import FLAG_RESET, FLAG_UNOBSERVED, MAX_STEP_S, EstimatorInput, NoiseParams, StepTiming

BACKENDS = ("kf", "fixed-lag", "batch")


def _as_rows(rows: list) -> np.ndarray:
    return np.array(rows, ESTIMATE_DTYPE) if len(rows) else np.zeros(0, ESTIMATE_DTYPE)


class _Estimator:
    name = ""
    #: A push more than this after the last is taken as sub-steps, none longer than the last
    #: regular step (a chunk): each step's process noise is discretised for one chunk (the
    #: paper's Q Δt, no Δt³ position term; the thrust integrated once), so in one long step the
    #: σ's would come out far too small (a 5 s step on validation seed 0: the KF 12.4 m off in
    #: height at a σ of 0.57 m).
    LONG_STEP_S = 0.1
    #: The sub-steps' length until a regular step has been seen: the frontend's 10 ms chunk.
    DEFAULT_STEP_S = 0.01
    #: The sub-steps are never shorter than this, whatever the last step was (a near-duplicate
    #: stamp would otherwise split the next gap into thousands).
    MIN_SUBSTEP_S = 0.005
    #: A sub-step within this of a push takes that push's motor speeds (the nearer one's), as the
    #: RPM look-up holds a speed for ``max_age_s`` 0.1 s; further from both they are unknown.
    SPEED_HOLD_S = 0.1

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams):
        noise = noise.for_vehicle(vehicle)  # the vehicle's drag unless the parameters set one
        self.vehicle, self.noise = vehicle, noise
        self.condition = InputConditioner(vehicle, noise)
        self.timing = StepTiming()
        self._t_last: float | None = None
        self._last_omega = None
        self._regular_step_s = self.DEFAULT_STEP_S
        self._position_seen = False
        self._unobserved_rows: list = []
        self._n_steps = 0  # steps the back-end has taken (after the first position measurement)
        #: the indices of the steps added between two pushes a long step apart; their rows are
        #: not returned
        self._substeps: set[int] = set()

    def push(self, inp: EstimatorInput) -> np.ndarray:
        start, start_cpu = time.perf_counter(), time.process_time()
        t_s = float(inp.t_s)
        if not np.isfinite(t_s):
            raise ValueError(f"an input's time must be finite, got t={t_s}")
        if self._t_last is not None:
            dt = t_s - self._t_last
            if dt < 0:
                raise ValueError(f"inputs must be in time order: t={t_s} after t={self._t_last}")
            if dt > MAX_STEP_S:
                raise ValueError(f"a {dt:.1f} s step, from t={self._t_last:g} to t={t_s:g} s; a step over "
                                 f"{MAX_STEP_S:g} s is taken for a timestamp error: check the times")
            if dt > self.LONG_STEP_S * (1 + 1e-9):  # (a steady 0.1 s period is not split by rounding)
                self.condition.check(inp)  # before any sub-step changes the state
                self._push_substeps(inp, t_s)
            elif dt > 0:
                self._regular_step_s = max(dt, self.MIN_SUBSTEP_S)
        out = self._push_one(inp)
        self._last_omega = inp.omega_rad_s  # as given; the sub-steps after a long gap reuse it
        self.timing.push_s.append(time.perf_counter() - start)
        self.timing.push_cpu_s.append(time.process_time() - start_cpu)
        return out

    def _push_substeps(self, inp: EstimatorInput, t_s: float) -> None:
        """Steps without a measurement from the last push to just before ``t_s``, evenly spaced
        and none longer than the last regular step. A sub-step within ``SPEED_HOLD_S`` of one of
        the two pushes takes that push's motor speeds (the nearer's); further from both the
        speeds are unknown, as those of a motor out of view are (:mod:`factors.inputs`: the held
        thrust with ``q_thrust_blind`` along b_z, no differential, ``q_rate_blind``). Speeds
        interpolated across the whole of a 5 s hole on validation seed 0 left the fixed-lag 0.4 m
        and 38σ off: the two pushes' differential held for seconds is a torque. There is no RPM
        window (``EstimatorInput.rpm_window_s``) to tie the rates to either. Before the first
        position measurement there is no state to predict, and none is added."""
        if not self._position_seen:
            return
        t0, dt = self._t_last, t_s - self._t_last
        n = int(np.ceil(dt / self._regular_step_s - 1e-9))
        for j in range(1, n):
            t = t0 + (j / n) * dt
            since, until = t - t0, t_s - t
            if min(since, until) > self.SPEED_HOLD_S:
                omega = None
            else:
                omega = self._last_omega if since < until else inp.omega_rad_s
            self._substeps.add(self._n_steps)
            self._push_one(replace(inp, t_s=t, omega_rad_s=omega, measurement=None, rpm_window_s=0.0))

    def _push_one(self, inp: EstimatorInput) -> np.ndarray:
        v = self.condition.vector(inp)
        t_s, pos_ok = vector_time_and_position_ok(v)
        self._t_last = t_s
        self._position_seen |= pos_ok
        if self._position_seen:
            self._n_steps += 1
            return self._push_vector(v, inp)
        s = step_data(v, bool(inp.rpm_centre_stamped))
        s.flag |= FLAG_UNOBSERVED
        return self._unobserved_row(s)

    def _kept(self, n: int) -> np.ndarray:
        """Which of the first ``n`` steps are pushed ones (not sub-steps), as a mask."""
        keep = np.ones(n, bool)
        if self._substeps:
            keep[np.fromiter(self._substeps, np.int64)] = False
        return keep

    def _push_vector(self, v: np.ndarray, inp: EstimatorInput) -> np.ndarray:
        """One conditioned step (its vector, :meth:`InputConditioner.vector`) into the back-end."""
        return self._push(step_data(v, bool(inp.rpm_centre_stamped)))

    def _unobserved_row(self, s: StepData) -> np.ndarray:
        """The first-state prior's estimate for a chunk before any position measurement (the
        back-end starts at the first one; see the module docstring)."""
        x0, P0 = initial_prior(s, self.noise, rate_states=False, kf_axes=True)
        row = estimate_row(s.t_s, x0[P], x0[V], x0[B], P0[0:6, 0:6], P0[B, B], s.flag)[None]
        self._unobserved_rows.append(row[0])
        return row

    def _push(self, s: StepData) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def finish(self) -> np.ndarray:
        """Every estimate, in time order: the chunks before the first position measurement,
        then the back-end's own (:meth:`_finish`)."""
        own = self._finish()
        if not self._unobserved_rows:
            return own
        return np.concatenate([_as_rows(self._unobserved_rows), own])

    def _finish(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


class KFEstimator(_Estimator):
    """The paper's coupled Kalman filters (causal)."""

    name = "kf"

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams):
        super().__init__(vehicle, noise)
        self.kf = PaperKF(vehicle, self.noise)
        # every row's float values and flag, grown by doubling (rows_from_values makes the records)
        self._values = np.empty((1024, ROW_VALUES))
        self._flags = np.zeros(1024, np.int8)
        self._n = 0

    def _push_vector(self, v: np.ndarray, inp: EstimatorInput) -> np.ndarray:
        # the compiled step reads the conditioned vector itself: no StepData per chunk
        n = self._n
        if n == len(self._values):
            self._values = np.concatenate([self._values, np.empty_like(self._values)])
            self._flags = np.concatenate([self._flags, np.zeros_like(self._flags)])
        self._flags[n] = self.kf.step_from_vector(v, self._values[n])
        self._n = n + 1
        return rows_from_values(self._values[n:n + 1], self._flags[n:n + 1])

    def _finish(self) -> np.ndarray:
        keep = self._kept(self._n)
        return rows_from_values(self._values[:self._n][keep], self._flags[:self._n][keep])


class FixedLagEstimator(_Estimator):
    """iSAM2 fixed-lag smoothing over hand-linearised factors (see module docstring)."""

    name = "fixed-lag"

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams, lag_s: float = 1.0,
                 model: GraphModel | None = None, emit_period_s: float = 0.1, relinearize_after: int = 8,
                 relinearize_every: int = 4, relinearize_again_after: int = 20):
        super().__init__(vehicle, noise)
        if not lag_s > 0:
            raise ValueError(f"lag_s must be > 0, got {lag_s}")
        self.model = model or GraphModel()
        self.lag_s = float(lag_s)
        self.emit_period_s = float(emit_period_s)
        # The smoother keeps states a little longer than lag_s so that each can be read out,
        # smoothed over at least lag_s, before GTSAM marginalises it.
        self._window_s = self.lag_s + 2.0 * self.emit_period_s + 0.05
        self.smoother = self._new_smoother()
        self._lin_point_ref = None  # held so pybind11 reuses its wrapper (findings.md)
        self.k = 0
        self.x_last: np.ndarray | None = None
        self.C_last: np.ndarray | None = None
        self.resets = 0
        self._t_prev: float | None = None
        self._pending: deque = deque()  # (key, t_s, flag) of states in the window, not emitted
        self._last_emit_t = -np.inf
        self._filtered: list = []  # every step's filtered row, sub-steps included (indexed by key)
        self.smoothed: list = []
        self._new_smoothed = 0
        # Each step's factor is linearised at the filtered estimate and the prediction; once
        # ``relinearize_after`` more chunks have arrived it is replaced by one linearised at the
        # smoothed estimate, because the bilinear b_z–rate terms are poor at a filtered b_z when
        # the b_z measurements are noisy (0 disables). ``relinearize_every`` > 1 replaces them in
        # batches, every that many chunks for all the factors that have reached the age, never on
        # a chunk that reads smoothed states out: each replacement re-eliminates the Bayes tree
        # from its state to the root, and a batch does that once for all. ``relinearize_again_after``
        # replaces each factor a second time at ages 20–23, at an estimate then conditioned on
        # 0.2 s of data, because the thrust-direction terms of a fast manoeuvre are still poor
        # after 0.1 s (30–33 until session 24: the same figures on the tuning flights, a third
        # more time at p99: each batch re-eliminates the tree from its oldest state). A step whose
        # state the lag reads out before the first age is relinearised just before; one whose
        # earlier state was read out is left as it is (the read-out chain has let it go). The figures behind 8 / 4 / 20 (same estimates as one replacement per
        # chunk at a third less CPU; the second pass 2–3 times closer to the batch's solution on
        # a fast flight; what each costs in p99) are in docs/estimators-tuning-log.md.
        # (Not in the KF-linear mode: there the linearisation point is part of the KF's model.)
        self.relinearize_after = 0 if self.model.kf_linear else int(relinearize_after)
        self.relinearize_every = max(int(relinearize_every), 1)
        # a second relinearisation at this age (0: none; it must exceed relinearize_after)
        self.relinearize_again_after = int(relinearize_again_after) if self.relinearize_after > 0 else 0
        # key -> (factor index, step, Δt, relinearisations so far)
        self._step_factor: dict[int, tuple[int, StepData, float, int]] = {}
        # every pushed step's (t, T/m, α_x, α_y), for the thrust a relinearised step
        # re-takes from the speeds pushed a delay after it (EstimatorInput.rpm_delay_s)
        self._rpm_history: deque = deque()
        self._last_relinearized_k = 0
        # the same linear factors as a chain, for the read-out's marginal covariances
        self._chain = WindowChain(state_layout(self.model, self.noise).dim)
        self._step_constants = torque_constants(self.model, self.noise)
        # chunks whose newest state came from iSAM2's calls instead of the root conditional
        self.newest_state_fallbacks = 0
        self._carried_reset = False  # a sub-step restarted the smoother: flag the next pushed row

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        params = gtsam.ISAM2Params()
        # The factors are linear (hand-linearised LinearContainerFactors): relinearising them
        # changes nothing but costs time.
        params.relinearizeSkip = 1_000_000_000
        params.enableRelinearization = False
        # QR rather than Cholesky: the whitened rows span ~1e-2 (first prior) to ~1e4 (tight
        # process noise at 100 Hz); squaring that condition number in normal equations made
        # iSAM2 report an indeterminate system.
        params.setFactorization("QR")
        # reuse the slots of marginalised factors: without it the factor list grows for ever
        params.findUnusedFactorSlots = True
        # Back-substitute every clique below a changed one (GTSAM's default wildfire threshold,
        # 1e-3, stops where a separator's δ moved by less, in any unit): the smoothed states
        # read out are then the window's exact solution, whenever they are asked for.
        params.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(0.0))
        return gtsam.IncrementalFixedLagSmoother(self._window_s, params)

    def _restart(self, s: StepData, x_pred: np.ndarray) -> None:
        """Recover from a failed iSAM2 update: read the window out as it stands (or, failing
        that, as filtered), then start a fresh smoother at the prediction with the last
        filtered covariance, inflated, as its prior. The step is flagged ``FLAG_RESET``."""
        try:
            self._emit(np.inf)
        except (RuntimeError, IndexError):
            while self._pending:
                key, _, flag = self._pending.popleft()
                if key in self._substeps:
                    continue
                row = self._filtered[key].copy()
                row["flag"] = flag | FLAG_RESET
                self.smoothed.append(row)
        self.resets += 1
        self.smoother = self._new_smoother()
        self._lin_point_ref = None
        P = 4.0 * self.C_last + np.eye(len(x_pred)) * 1e-6
        A, b = prior_rows(self.model, self.noise, x_pred, x_pred, P, StepArrays.from_steps([s]))
        graph = gtsam.NonlinearFactorGraph()
        values, lin = gtsam.Values(), gtsam.Values()
        values.insert(self.k, x_pred)
        lin.insert(self.k, x_pred)
        graph.add(gtsam.LinearContainerFactor(jacobian_factor((self.k,), (A,), -b), lin))
        self.smoother.update(graph, values, {self.k: s.t_s})
        self._chain.reset(self.k, A.T @ A)
        s.flag |= FLAG_RESET

    def _emit(self, until_t: float) -> None:
        """Read out, smoothed, every pending state stamped at or before ``until_t``. They leave
        the pending queue only once read: should iSAM2 fail to give them, ``_restart`` still
        has them to read out as filtered."""
        n = 0
        while n < len(self._pending) and self._pending[n][1] <= until_t:
            n += 1
        if n == 0:
            return
        keys, times, flags = (list(c) for c in zip(*(self._pending[i] for i in range(n))))
        X = np.stack([np.asarray(self.smoother.calculateEstimateVector(key)) for key in keys])
        C = self._chain.covariances(keys[0], keys[-1])
        if C is None:  # the chain's normal equations are not positive definite: ask iSAM2
            C = np.stack([np.asarray(self.smoother.marginalCovariance(key)) for key in keys])
        rows = state_rows(np.array(times), X, C, np.array(flags, np.int8))
        for _ in range(n):
            self._pending.popleft()
        if self._substeps:
            rows = rows[np.array([key not in self._substeps for key in keys])]
        self.smoothed.extend(rows)

    def _restamped(self, s: StepData) -> StepData:
        """``s`` with its thrust and torque re-taken at ``s.t_s + delay`` from the pushed steps
        (linear interpolation between the two around it), which is what the speeds say about
        ``s.t_s`` itself; ``s`` unchanged when the delay is 0 or that instant has not been pushed
        yet. The substitution flag stays the step's own; the thrust's noise density
        (``StepData.thrust_noise_density``) is the larger of the two steps' it is taken from."""
        h = self._rpm_history
        delay = s.rpm_delay_s
        if not delay > 0 or not h or h[-1][0] < s.t_s + delay:
            return s
        t_q = s.t_s + delay
        hi = len(h) - 1  # t_q is a few chunks old: search from the newest
        while hi > 0 and h[hi - 1][0] >= t_q:
            hi -= 1
        if hi == 0:
            return s
        (t0, a0, x0, y0, n0), (t1, a1, x1, y1, n1) = h[hi - 1], h[hi]
        w = (t_q - t0) / (t1 - t0) if t1 > t0 else 1.0
        return replace(s, specific_thrust=a0 + w * (a1 - a0),
                       torque_accel=np.array([x0 + w * (x1 - x0), y0 + w * (y1 - y0)]), thrust_noise_density=max(n0, n1))

    def _push(self, s: StepData) -> np.ndarray:
        # RPM-window factors span many states and fill in the Bayes tree (too slow online);
        # online, the RPM is taken as the instantaneous value at the chunk.
        s.rpm_window_s = 0.0
        substep = self.k in self._substeps
        if not substep and self._carried_reset:  # a restart on a sub-step shows on the push's row
            s.flag |= FLAG_RESET
            self._carried_reset = False
        self._rpm_history.append((s.t_s, s.specific_thrust, s.torque_accel[0], s.torque_accel[1], s.thrust_noise_density))
        while len(self._rpm_history) > 2 and self._rpm_history[1][0] < s.t_s - self._window_s - 0.5:
            self._rpm_history.popleft()
        k = self.k
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        lin = gtsam.Values()
        x_pred = None
        if k == 0:
            x0, P0 = initial_prior(s, self.noise, rate_states=self.model.rotation == "torque",
                                   kf_axes=self.model.kf_linear,
                                   accel_bias=state_layout(self.model, self.noise).accel_bias is not None)
            A, b = prior_rows(self.model, self.noise, x0, x0, P0, StepArrays.from_steps([s]))
            factor = jacobian_factor((k,), (A,), -b)
            lin.insert(k, x0)
            values.insert(k, x0)
            x_lin = x0
        else:
            dt = s.t_s - self._t_prev
            x_prev = self.x_last
            x_pred, blk = one_step(self.model, self.noise, x_prev, s, dt, constants=self._step_constants)
            factor = jacobian_factor((k - 1, k), (blk.A_prev, blk.A_next), -blk.b)
            lin.insert(k - 1, x_prev)
            lin.insert(k, x_pred)
            values.insert(k, x_pred)
            x_lin = x_pred
        graph.add(gtsam.LinearContainerFactor(factor, lin))
        emitting = s.t_s - self._last_emit_t >= self.emit_period_s
        # a batch of replacements is not queued on a read-out chunk (one replacement is)
        batch = self.relinearize_every > 1
        remove, relinearized = self._relinearize(graph) if not (emitting and batch) else ([], {})
        # States this update will marginalise (after a gap in the data) are read out first.
        self._emit(s.t_s - self._window_s)
        try:
            self.smoother.update(graph, values, {k: s.t_s}, remove)
            new_idx = list(self.smoother.getISAM2Result().getNewFactorsIndices())
            if k > 0 and self.relinearize_after > 0:
                self._step_factor[k] = (int(new_idx[0]), s, dt, 0)  # s is not modified after this
            keep_from = self._pending[0][0] if self._pending else k
            if k == 0:
                self._chain.reset(0, A.T @ A)
            else:
                self._chain.set_factor(k, blk.A_prev, blk.A_next, keep_from)
            for i, (j, blk_j) in enumerate(relinearized.items()):
                _, s_j, dt_j, done = self._step_factor.pop(j)
                if done == 0 and self.relinearize_again_after > self.relinearize_after:
                    self._step_factor[j] = (int(new_idx[1 + i]), s_j, dt_j, 1)
                self._chain.set_factor(j, blk_j.A_prev, blk_j.A_next, keep_from)
        except RuntimeError:
            if x_pred is None:
                raise
            self._restart(s, x_pred)
            self._step_factor.clear()
            self._carried_reset |= substep
        if self._lin_point_ref is None:
            self._lin_point_ref = self.smoother.getLinearizationPoint()
        x, C = self._newest_state(k, x_lin)
        self.x_last, self.C_last = x, C
        self._t_prev = s.t_s
        self._pending.append((k, s.t_s, s.flag))
        self.k += 1
        if emitting:
            self._emit(s.t_s - self.lag_s)
            self._last_emit_t = s.t_s
        row = state_row(s.t_s, x, C, s.flag)
        self._filtered.append(row[0])
        return row

    @property
    def filtered(self) -> list:
        """The filtered row of every push, in order (as ``push`` returned them)."""
        if not self._substeps:
            return self._filtered
        return [row for key, row in enumerate(self._filtered) if key not in self._substeps]

    def _newest_state(self, k: int, x_lin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The newest state's estimate and covariance, from iSAM2's marginal of it: the root
        clique's conditional R δ = d, at the linearisation point ``x_lin`` its value was inserted
        at (the factors are linear and never relinearised by iSAM2).

        Asking iSAM2 for the estimate instead (``calculateEstimateVector``) back-substitutes the
        whole Bayes tree down from the root first, ~0.6 ms a chunk, although only the chunks that
        relinearise or read out need the older states; those still get them exactly, since the
        back-substitution is lazy and covers every clique replaced since it last ran."""
        conditional = self.smoother.getISAM2().marginalFactor(k, gtsam.EliminateQR)
        model = conditional.get_model()
        if model is None or isinstance(model, gtsam.noiseModel.Unit):  # R, d are whitened
            state = gaussian_from_conditional(conditional.R(), conditional.d(), x_lin)
            if state is not None:
                return state
        self.newest_state_fallbacks += 1
        return (np.asarray(self.smoother.calculateEstimateVector(k), float),
                np.ascontiguousarray(self.smoother.marginalCovariance(k), float))

    def _relinearize(self, graph: gtsam.NonlinearFactorGraph):
        """Queue the replacement of every step factor at least ``relinearize_after`` chunks
        old, once ``relinearize_every`` chunks have passed since the last batch.

        Adds to ``graph`` the factor of each such step j over (j−1, j) linearised at the
        current smoothed estimates; returns the GTSAM indices of the factors they replace (to
        remove) and {j: its new block}, or ([], {})."""
        R = self.relinearize_after
        if R <= 0 or self.k - self._last_relinearized_k < self.relinearize_every:
            return [], {}
        self._last_relinearized_k = self.k
        remove, steps = [], {}
        # A step is due at the age R, or sooner when it would otherwise be read out first (a
        # lag shorter than R chunks); one whose earlier state is already read out is left as it is.
        horizon_t = self._t_prev - (self.lag_s - 2.0 * self.emit_period_s)
        oldest_pending = self._pending[0][0] if self._pending else self.k
        for j in sorted(self._step_factor):
            index, s, dt, done = self._step_factor[j]
            if done:
                if self.k - j < self.relinearize_again_after:
                    continue
            elif self.k - j < R and s.t_s > horizon_t:
                continue
            if j - 1 < oldest_pending:
                self._step_factor.pop(j, None)
                continue
            try:
                x0 = np.asarray(self.smoother.calculateEstimateVector(j - 1), float)
                x1 = np.asarray(self.smoother.calculateEstimateVector(j), float)
            except (IndexError, RuntimeError):  # left the window (after a gap): keep as it is
                self._step_factor.pop(j, None)
                continue
            _, blk = one_step(self.model, self.noise, x0, self._restamped(s), dt, x1, self._step_constants)
            lin = gtsam.Values()
            lin.insert(j - 1, x0)
            lin.insert(j, x1)
            graph.add(gtsam.LinearContainerFactor(jacobian_factor((j - 1, j), (blk.A_prev, blk.A_next), -blk.b), lin))
            remove.append(index)
            steps[j] = blk
        return remove, steps

    def pop_smoothed(self) -> np.ndarray:
        """Smoothed rows emitted since the last call."""
        out = _as_rows(self.smoothed[self._new_smoothed:])
        self._new_smoothed = len(self.smoothed)
        return out

    def _finish(self) -> np.ndarray:
        if self._pending:
            self._emit(np.inf)
        return _as_rows(self.smoothed)


class BatchEstimator(_Estimator):
    """Whole-log smoothing: Gauss–Newton driven from Python over whitened JacobianFactors."""

    name = "batch"

    def __init__(self, vehicle: VehicleConfig, noise: NoiseParams, model: GraphModel | None = None,
                 max_iterations: int = 8, tol: float = 1e-3, cost_rtol: float = 1e-3):
        super().__init__(vehicle, noise)
        self.model = model or GraphModel()
        # Gauss–Newton stops when its step's max |δ| is below ``tol``, or when the whitened cost
        # ‖W r‖² at the new linearisation point changed by less than ``cost_rtol`` of itself since
        # the last (0: never on the cost). With the Huber weights re-taken at every linearisation
        # the cost settles after 4–6 steps (relative changes ~1e-4 from the weights' drift) while
        # max |δ| creeps down ~2× per step and reached 1e-3 only at the 8th; on the eleven tuning
        # flights stopping at 5 left NEES in band unchanged and moved RMSE by at most 0.4 %.
        self.max_iterations, self.tol, self.cost_rtol = max_iterations, tol, cost_rtol
        # every pushed step's conditioned vector and RPM stamping (StepArrays.from_vectors stacks them)
        self._vectors: list[np.ndarray] = []
        self._centred: list[bool] = []
        self.iterations = 0
        self.step_norms: list[float] = []  # max |δ| of each Gauss–Newton step
        self.costs: list[float] = []  # the whitened cost at each linearisation
        self.solve_s = 0.0

    def _converged(self) -> bool:
        """The stopping rule above, on the last step and the last two costs."""
        if self.step_norms[-1] < self.tol:
            return True
        c = self.costs
        return self.cost_rtol > 0 and len(c) >= 2 and abs(c[-1] - c[-2]) <= self.cost_rtol * c[-1]

    def _push_vector(self, v: np.ndarray, inp: EstimatorInput) -> np.ndarray:
        self._vectors.append(v)
        self._centred.append(bool(inp.rpm_centre_stamped))
        return np.zeros(0, ESTIMATE_DTYPE)

    def initial_guess(self, st: StepArrays, x0: np.ndarray) -> np.ndarray:
        """A starting point for Gauss–Newton, from the measurements alone (vectorised).

        Position: the measured positions, gaps linearly interpolated, smoothed over 0.5 s;
        velocity: its time derivative; b_z: the measured normals, interpolated and normalised
        (hover where there are none); rates and torque bias zero. The problem is linear in
        p, v for a given b_z, so the guess only has to put b_z on the right side of the sphere.
        """
        N = len(st)
        X = np.tile(x0, (N, 1))
        t = st.t_s
        if st.pos_ok.any():
            p = np.column_stack([np.interp(t, t[st.pos_ok], st.z_pos[st.pos_ok, i]) for i in range(3)])
            win = max(int(round(0.5 / max(np.median(np.diff(t)) if N > 1 else 0.01, 1e-3))), 1)
            if N > win:
                kernel = np.ones(win) / win
                pad = np.pad(p, ((win // 2, win - 1 - win // 2), (0, 0)), mode="edge")
                p = np.column_stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(3)])
            X[:, P] = p
            if N > 1:
                X[:, V] = np.gradient(p, t, axis=0) if np.all(np.diff(t) > 0) else 0.0
        if st.bz_ok.any():
            b = np.column_stack([np.interp(t, t[st.bz_ok], st.z_bz[st.bz_ok, i]) for i in range(3)])
            X[:, B] = b / np.linalg.norm(b, axis=1, keepdims=True)
        return X

    def _linear_graph(self, X: np.ndarray, st: StepArrays, st_next: StepArrays,
                      prior) -> tuple[gtsam.GaussianFactorGraph, float]:
        """The factors linearised at X as a GTSAM graph, and their whitened cost ‖W r‖² at X."""
        x0_mean, P0 = prior
        A0, b0 = prior_rows(self.model, self.noise, X[0], x0_mean, P0, st_next_first(st))
        g = gtsam.GaussianFactorGraph()
        g.add(jacobian_factor((0,), (A0,), -b0))
        cost = float(b0 @ b0)
        if len(st) > 1:
            blk = step_blocks(self.model, self.noise, X[:-1], X[1:], st_next)
            cost += float(np.sum(blk.b * blk.b))
            unit = gtsam.noiseModel.Unit.Create(blk.b.shape[1])
            for k in range(1, len(st)):
                g.add(gtsam.JacobianFactor(k - 1, blk.A_prev[k - 1], k, blk.A_next[k - 1], blk.b[k - 1], unit))
        if self.model.rotation == "torque" and not self.model.kf_linear:
            k, i, j = window_pairs(st.t_s, st.rpm_window_s, st.rpm_centred)
            if len(k):
                wb = window_blocks(self.noise, X[i], X[j], st.t_s[j] - st.t_s[i], st.torque_accel[k])
                cost += float(np.sum(wb.b * wb.b))
                unit2 = gtsam.noiseModel.Unit.Create(2)
                for n in range(len(k)):
                    g.add(gtsam.JacobianFactor(int(i[n]), wb.A_prev[n], int(j[n]), wb.A_next[n], wb.b[n], unit2))
        return g, cost

    def _finish(self) -> np.ndarray:
        if not self._vectors:
            return np.zeros(0, ESTIMATE_DTYPE)
        start = time.perf_counter()
        st = StepArrays.from_vectors(np.stack(self._vectors), np.array(self._centred, bool))
        st_next = StepArrays(*(getattr(st, f)[1:] for f in st.__dataclass_fields__))
        prior = initial_prior(step_data(self._vectors[0], self._centred[0]), self.noise,
                              rate_states=self.model.rotation == "torque", kf_axes=self.model.kf_linear,
                              accel_bias=state_layout(self.model, self.noise).accel_bias is not None)
        X0 = self.initial_guess(st, prior[0])
        solved = None
        if not self._has_window_factors(st):
            solved = self._solve_chain(X0, st, st_next, prior)
        if solved is None:  # RPM-window factors (not a chain), or Cholesky found the system ill-conditioned
            solved = self._solve_gtsam(X0, st, st_next, prior)
        X, covs = solved
        self.solve_s = time.perf_counter() - start
        keep = self._kept(len(X))
        return estimates_from_states(st.t_s[keep], X[keep], covs[keep], st.flag[keep])

    def _has_window_factors(self, st: StepArrays) -> bool:
        return (self.model.rotation == "torque" and not self.model.kf_linear
                and len(window_pairs(st.t_s, st.rpm_window_s, st.rpm_centred)[0]) > 0)

    def _solve_chain(self, X: np.ndarray, st: StepArrays, st_next: StepArrays, prior):
        """Gauss–Newton with the block-tridiagonal Cholesky of :func:`factors.graph.chain_solve`
        (the same factorisation GTSAM's multifrontal Cholesky computes on a chain) and the
        marginals by its backward recursion; None when a pivot is not positive."""
        x0_mean, P0 = prior
        N, D = X.shape
        L = np.empty((N, D, D))
        M = np.empty((max(N - 1, 0), D, D))
        self.step_norms, self.costs = [], []
        for it in range(self.max_iterations):
            A0, b0 = prior_rows(self.model, self.noise, X[0], x0_mean, P0, st_next_first(st))
            if N > 1:
                blk = step_blocks(self.model, self.noise, X[:-1], X[1:], st_next)
                Ap, An, b = (np.ascontiguousarray(a) for a in (blk.A_prev, blk.A_next, blk.b))
            else:
                blk, Ap, An, b = None, np.zeros((0, 1, D)), np.zeros((0, 1, D)), np.zeros((0, 1))
            self.costs.append(float(b0 @ b0) + float(np.sum(b * b)))
            ok, dX = chain_solve(A0.T @ A0, A0.T @ b0, Ap, An, b, L, M)
            # the blocks are spent (L and M hold the factorisation): dropped before the next
            # linearisation builds its own, they do not coexist with it (a third of the batch's peak)
            del blk, Ap, An, b
            if not ok:
                return None
            X = X + dX
            self.iterations = it + 1
            self.step_norms.append(float(np.max(np.abs(dX))))
            if self._converged():
                break
        # The last iteration's linearisation is the one at the converged point (its step < tol,
        # or its cost within cost_rtol of the one before).
        return X, chain_covariances(L, M)

    def _solve_gtsam(self, X: np.ndarray, st: StepArrays, st_next: StepArrays, prior):
        """Gauss–Newton over GTSAM JacobianFactors, multifrontal elimination (any factor span)."""
        N, D = X.shape
        self.step_norms, self.costs = [], []
        for it in range(self.max_iterations):
            g, cost = self._linear_graph(X, st, st_next, prior)
            self.costs.append(cost)
            bayes_tree = _eliminate(g)
            delta = bayes_tree.optimize()
            dX = np.stack([delta.at(k) for k in range(N)])
            X = X + dX
            self.iterations = it + 1
            self.step_norms.append(float(np.max(np.abs(dX))))
            if self._converged():
                break
        try:
            covs = np.stack([bayes_tree.marginalCovariance(k) for k in range(N)])
        except RuntimeError:
            bayes_tree = g.eliminateMultifrontal(function=gtsam.EliminateQR)
            covs = np.stack([bayes_tree.marginalCovariance(k) for k in range(N)])
        return X, covs


def _eliminate(g: gtsam.GaussianFactorGraph) -> gtsam.GaussianBayesTree:
    """Multifrontal elimination: Cholesky (fast), QR when Cholesky finds the system
    ill-conditioned (whitened rows span ~1e-1 .. 1e4, squared in the normal equations)."""
    try:
        return g.eliminateMultifrontal()
    except RuntimeError:
        return g.eliminateMultifrontal(function=gtsam.EliminateQR)


def st_next_first(st: StepArrays) -> StepArrays:
    return StepArrays(*(getattr(st, f)[0:1] for f in st.__dataclass_fields__))


def make_estimator(backend: str, vehicle: VehicleConfig, noise: NoiseParams | None = None, lag_s: float = 1.0,
                   model: GraphModel | None = None):
    """An estimator for ``backend`` ("kf", "fixed-lag" or "batch"); ``model`` for the graph ones."""
    noise = noise or NoiseParams()
    if backend == "kf":
        return KFEstimator(vehicle, noise)
    if backend == "fixed-lag":
        return FixedLagEstimator(vehicle, noise, lag_s=lag_s, model=model)
    if backend == "batch":
        return BatchEstimator(vehicle, noise, model=model)
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
