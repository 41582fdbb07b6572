"""The EKF at run time: the generated ``<model>/ekf`` bundle with a history buffer (no SymPy).

:class:`DelayedEKF` calls the generated ``ekf_predict`` and ``ekf_camera_update``
(loaded through :mod:`nhgen.runtime`, checked against the manifest) and adds
what is logic rather than maths:

* **Delayed camera frames: buffer and re-propagate.**  The filter keeps, for the
  last ``buffer_steps`` control steps, the input ``u_i`` and the estimate
  ``(x_i, P_i)``.  A frame exposed at step ``j`` and delivered at step ``k``
  (``k - j`` = the declared latency) restores ``(x_j, P_j)``, is fused there, and
  the steps ``j+1 .. k`` are predicted again with their stored inputs.  The
  result is the EKF that had the frame on time, re-linearised along the
  corrected path (docs/estimation.md says why this and not an augmented state).
  A frame older than the buffer is rejected and counted (``stale``).
* **Gate:** a frame whose NIS exceeds the chi-square threshold of the manifest is
  rejected and counted (``gated``); a frame with a NaN or infinite value is
  rejected and counted (``nonfinite``), never fused; a singular innovation
  covariance (the guard status) likewise (``singular``).
* **Relock:** after ``relock_frames`` gated frames in a row (the filter believes its own drift
  and refuses every frame), the filter restarts at the last frame's exposure step from the
  camera: the measured states take the frame's values, the covariance the initial one, and the
  steps since are predicted again; counted (``relocks``).
* **Divergence:** a state or covariance that is not finite, or a covariance that
  loses its positive diagonal, resets the filter to its initial state and
  covariance; ``resets`` counts it and ``reset_times`` says when.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Mapping, Sequence

import numpy as np

from ..errors import ArgumentError
from ..runtime import load_bundle

STATUS_SINGULAR = 1
STATUS_NONFINITE = 2


class DelayedEKF:
    """EKF of ``model`` on the generated bundle ``<model>/ekf`` (one backend: numpy or mirror)."""

    def __init__(self, model: str, x0: Sequence[float], *, backend: str = "numpy",
                 params: Mapping[str, float] | None = None, P0=None, root=None):
        self.bundle = load_bundle(model, "ekf", backend, root)
        est = self.bundle.data.get("estimator")
        if not isinstance(est, dict):
            raise ArgumentError("model", f"{model}/ekf has no estimator data in its manifest; run `nhgen derive`")
        self.settings = est
        self.states = tuple(est["states"])
        self.n = len(self.states)
        self.iu = np.triu_indices(self.n)
        self.p = self.bundle.param_vector(params)
        self._predict = self.bundle.function("ekf_predict").impl
        self._update = self.bundle.function("ekf_camera_update").impl
        self.buffer_steps = int(est["buffer_steps"])
        self.latency_steps = int(est["latency_steps"])
        self.gate = float(est["gate_threshold"])
        if P0 is None:
            P0 = np.diag([float(est["initial_sigma"][s]) ** 2 for s in self.states])
        self.x0 = np.asarray(x0, dtype=float).copy()
        self.P0 = np.asarray(P0, dtype=float).copy()
        if self.x0.shape != (self.n,) or self.P0.shape != (self.n, self.n):
            raise ArgumentError("x0", f"expected {self.n} states and a {self.n}x{self.n} covariance")
        self.counts = {"fused": 0, "gated": 0, "nonfinite": 0, "stale": 0, "singular": 0, "resets": 0,
                       "relocks": 0}
        self.relock = int(est.get("relock_frames", 0))
        self.measured = [self.states.index(m) for m in est["measures"]]
        self._gated_run = 0
        self.reset_times: list[float] = []
        self.nis: list[float] = []           # NIS of every frame that reached the gate (fused or gated)
        self.step_index = -1
        self.x = self.x0.copy()
        self.P = self.P0.copy()
        # history: step -> (u_step, x_step, P_step); the estimate after step `step` (its predict included)
        self.history: deque = deque(maxlen=self.buffer_steps + 1)
        self.history.append((self.step_index, None, self.x.copy(), self.P.copy()))

    # ------------------------------------------------------------------ generated calls
    def _cov_vec(self, P):
        return tuple(float(v) for v in P[self.iu])

    def _cov_mat(self, v):
        P = np.empty((self.n, self.n))
        P[self.iu] = v
        P.T[self.iu] = v
        return P

    def _healthy(self, x, P) -> bool:
        return bool(np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and np.all(np.diag(P) > 0))

    def _pred(self, x, P, u):
        xn, Pn, status = self._predict(tuple(float(v) for v in x), self._cov_vec(P), tuple(float(v) for v in u),
                                       self.p)
        return np.asarray(xn, dtype=float), self._cov_mat(Pn), int(status)

    def _reset(self, t):
        self.counts["resets"] += 1
        self.reset_times.append(float(t))
        self.x, self.P = self.x0.copy(), self.P0.copy()
        self.history.clear()
        self.history.append((self.step_index, None, self.x.copy(), self.P.copy()))

    # ------------------------------------------------------------------ public
    def predict(self, u: Sequence[float], t: float = math.nan) -> np.ndarray:
        """One control step with input ``u`` (robot: encoder increments; vessel: commanded f, T)."""
        self.step_index += 1
        xn, Pn, status = self._pred(self.x, self.P, u)
        if status & STATUS_NONFINITE or not self._healthy(xn, Pn):
            self._reset(t)
            return self.x
        self.x, self.P = xn, Pn
        self.history.append((self.step_index, tuple(float(v) for v in u), xn.copy(), Pn.copy()))
        return self.x

    def camera(self, z: Sequence[float], exposed: int | None = None, t: float = math.nan) -> str:
        """Fuse a camera frame exposed at control step ``exposed`` (default: now minus the declared
        latency).  Returns what happened: fused, gated, nonfinite, stale or singular."""
        z = tuple(float(v) for v in z)
        if not all(math.isfinite(v) for v in z):
            self.counts["nonfinite"] += 1
            return "nonfinite"
        j = self.step_index - self.latency_steps if exposed is None else int(exposed)
        if not self.history or j < self.history[0][0] or j > self.step_index:
            self.counts["stale"] += 1
            return "stale"
        entries = list(self.history)
        pos = j - entries[0][0]
        _, _, xj, Pj = entries[pos]
        xs, Ps, nu, nis, status = self._update(tuple(xj), self._cov_vec(Pj), z, self.p)
        if status & STATUS_NONFINITE:
            self.counts["nonfinite"] += 1
            return "nonfinite"
        if status & STATUS_SINGULAR:
            self.counts["singular"] += 1
            return "singular"
        nis = float(nis[0])
        self.nis.append(nis)
        what = "fused"
        if nis > self.gate:
            self.counts["gated"] += 1
            self._gated_run += 1
            if not (self.relock and self._gated_run >= self.relock):
                return "gated"
            # relock: restart at the exposure step from the camera (measured states), initial covariance
            x = np.asarray(xj, dtype=float).copy()
            x[self.measured] = z
            P = self.P0.copy()
            self.counts["relocks"] += 1
            what = "relocked"
        else:
            x, P = np.asarray(xs, dtype=float), self._cov_mat(Ps)
        self._gated_run = 0
        if not self._healthy(x, P):
            self._reset(t)
            return "reset"
        new = entries[:pos] + [(j, entries[pos][1], x.copy(), P.copy())]
        for step, u, _, _ in entries[pos + 1:]:        # re-propagate j+1 .. k with the stored inputs
            x, P, st = self._pred(x, P, u)
            if st & STATUS_NONFINITE or not self._healthy(x, P):
                self._reset(t)
                return "reset"
            new.append((step, u, x.copy(), P.copy()))
        self.history = deque(new, maxlen=self.buffer_steps + 1)
        self.x, self.P = x, P
        if what == "fused":
            self.counts["fused"] += 1
        return what

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviation of each state (square root of the covariance diagonal)."""
        return np.sqrt(np.diag(self.P))

    def report(self) -> dict:
        nis = np.asarray(self.nis)
        return {**self.counts, "reset_times": self.reset_times, "gate_threshold": self.gate,
                "latency_steps": self.latency_steps, "buffer_steps": self.buffer_steps,
                "mean_nis": float(nis.mean()) if nis.size else None, "frames_at_gate": int(nis.size)}
