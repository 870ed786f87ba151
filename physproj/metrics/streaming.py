"""The trajectory metrics of :func:`physproj.metrics.compute_metrics`, fed in consecutive chunks.

A long simulated trajectory (10 minutes at 500 Hz is 300 000 frames) is never held whole:
:class:`StreamingTrajectoryMetrics` takes it chunk by chunk (``add(qpos (n, nq))``, chunks
consecutive and not overlapping) and :meth:`~StreamingTrajectoryMetrics.result` returns the same
keys and formulas as the one-shot :func:`~physproj.metrics.geometry.geometry_metrics` and
:func:`~physproj.metrics.feasibility.contact_feasibility` on the concatenation.

How it stays exact:

* Geometry terms look at most 3 frames back (skate: frame pairs; jerk: 4 consecutive frames; 3s
  frames with the stride s of a ``frame_fps``), so
  the last 3 frames of the previous chunks are prepended to each chunk and only the terms that end
  in the new frames are counted. The means are pooled from per-chunk sums and counts
  (``sum / n``): equal to the one-shot means to float rounding (bit-equal for a single chunk).
* Feasibility terms of frame ``t`` need frames ``t - 1 .. t + 1`` (central differences; the
  one-sided end values need ``0 .. 2`` and ``T - 3 .. T - 1``), so a frame is evaluated once its
  next frame has arrived (the last one at :meth:`result`), with 3 frames of left context kept.
  The per-frame values are bit-identical to the one-shot ones and are stored (two float64 per
  frame: 4.8 MB for 300 000 frames), so the mean and the 95th percentile are the one-shot numbers
  exactly.

Memory: O(chunk) temporaries plus 16 bytes per frame for the feasibility values.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .feasibility import contact_feasibility, simulation_velocity
from .geometry import frame_stride, geometry_frames
from .joint import CONTACT_TOLERANCE

__all__ = ["StreamingTrajectoryMetrics"]

_GEO_CONTEXT = 3  # jerk needs x[t-3 .. t] (x[t-3s .. t] with a stride s: see frame_fps)
_FEAS_CONTEXT = 3  # qacc[T-1] = qacc[T-2] needs frame T-3


class StreamingTrajectoryMetrics:
    """Geometry (``geo_*``, ``jerk``, ``joint_limit``) and feasibility (``unexplained_*``) metrics of
    a ``qpos`` trajectory at ``fps``, accumulated over consecutive chunks.

    Args:
        model: the humanoid's MjModel.
        fps: rate of the trajectory.
        total_mass: feasibility normalising mass (kg), as in :func:`compute_metrics`.
        feasibility: also compute the ``unexplained_*`` keys.
        frame_fps: the rate ``geo_skate`` and ``jerk`` refer to (:func:`geometry_metrics`).
    """

    def __init__(
        self, model: mujoco.MjModel, fps: float, total_mass: float | None = None, *, feasibility: bool = True, frame_fps: float | None = None
    ) -> None:
        self.model = model
        self.fps = float(fps)
        self.frame_fps = frame_fps
        _, self._stride = frame_stride(self.fps, frame_fps)
        self._geo_context = max(_GEO_CONTEXT, 3 * self._stride)
        self.total_mass = total_mass
        self.feasibility = feasibility
        self.frames = 0
        # geometry sums
        self._geo_tail = np.zeros((0, model.nq))
        self._pen = 0.0
        self._flo = 0.0
        self._finite = True
        self._skate = 0.0
        self._n_skate = 0
        self._jerk = 0.0
        self._n_jerk = 0
        self._limit = 0
        # feasibility: frames [self._b0, self.frames) are buffered; [.., self._done) are evaluated
        self._buf = np.zeros((0, model.nq))
        self._b0 = 0
        self._done = 0
        self._force: list[np.ndarray] = []
        self._torque: list[np.ndarray] = []
        self._fcom: list[np.ndarray] = []
        self._tcom: list[np.ndarray] = []

    # ------------------------------------------------------------------ feeding
    def add(self, qpos: np.ndarray) -> None:
        """Append ``qpos (n, nq)``, the next ``n`` frames of the trajectory."""
        q = np.asarray(qpos, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.model.nq:
            raise ValueError(f"qpos chunk must be (n, {self.model.nq}), got {q.shape}")
        if not len(q):
            return
        self._add_geometry(q)
        if self.feasibility:
            self._buf = np.concatenate([self._buf, q])
            self.frames += len(q)
            self._evaluate(final=False)
        else:
            self.frames += len(q)

    def _add_geometry(self, q: np.ndarray) -> None:
        tail = self._geo_tail
        L = len(tail)
        f = geometry_frames(self.model, np.concatenate([tail, q]) if L else q, self.fps, frame_fps=self.frame_fps)
        tol = CONTACT_TOLERANCE
        low = f.lowest[L:]
        if np.all(np.isfinite(low)):
            self._pen += float(np.sum(np.maximum(0.0, -(low + tol))))
            self._flo += float(np.sum(np.maximum(0.0, low - tol)))
        else:
            self._finite = False
        sk = f.skate[max(0, L - 1) :]
        self._skate += float(np.sum(sk))
        self._n_skate += sk.size
        jk = f.jerk[max(0, L - 3 * self._stride) :]
        self._jerk += float(np.sum(jk))
        self._n_jerk += jk.size
        self._limit += int(np.count_nonzero(f.limit_violated[L:]))
        self._geo_tail = np.concatenate([tail, q])[-self._geo_context :].copy()

    def _evaluate(self, final: bool) -> None:
        """Evaluate the buffered frames whose neighbours are all present."""
        end = self.frames if final else self.frames - 1  # the last frame waits for its successor
        if self.frames < 3 or end <= self._done:
            return
        res = contact_feasibility(self.model, self._buf, self.fps, total_mass=self.total_mass, velocity=simulation_velocity(self.model, self.fps))
        lo, hi = self._done - self._b0, end - self._b0
        self._force.append(res.force_per_frame[lo:hi].copy())
        self._torque.append(res.torque_per_frame[lo:hi].copy())
        self._fcom.append(res.force_com_per_frame[lo:hi].copy())
        self._tcom.append(res.torque_com_per_frame[lo:hi].copy())
        self._done = end
        keep = min(len(self._buf), _FEAS_CONTEXT + (self.frames - end))
        self._buf = self._buf[len(self._buf) - keep :].copy()
        self._b0 = self.frames - keep

    # ------------------------------------------------------------------ results
    def force_per_frame(self) -> np.ndarray:
        """``(frames evaluated,)`` |unexplained force| / (m g) per frame (after :meth:`result`: all)."""
        return np.concatenate(self._force) if self._force else np.zeros(0)

    def result(self) -> dict[str, float]:
        """The metrics of the whole trajectory fed so far (keys and order of :func:`compute_metrics`)."""
        T = self.frames
        if T < 1:
            raise ValueError("no frames were added")
        if self._finite:
            pen, flo = self._pen / T * 1000.0, self._flo / T * 1000.0
        else:  # a model without collision geometry: nothing can touch the floor
            pen, flo = 0.0, float("nan")
        out = {
            "geo_penetrate": pen,
            "geo_float": flo,
            "geo_skate": self._skate / self._n_skate if self._n_skate else 0.0,
            "jerk": self._jerk / self._n_jerk if self._n_jerk else 0.0,
            "joint_limit": self._limit / T,
        }
        if not self.feasibility:
            return out
        if T < 3:
            out.update(dict.fromkeys(("unexplained_force", "unexplained_force_p95", "unexplained_torque", "unexplained_force_com", "unexplained_force_com_p95", "unexplained_torque_com"), float("nan")))
            return out
        self._evaluate(final=True)
        fpf = self.force_per_frame()
        tpf = np.concatenate(self._torque)
        fcom = np.concatenate(self._fcom)
        out.update(
            unexplained_force=float(fpf.mean()),
            unexplained_force_p95=float(np.percentile(fpf, 95)),
            unexplained_torque=float(tpf.mean()),
            unexplained_force_com=float(fcom.mean()),
            unexplained_force_com_p95=float(np.percentile(fcom, 95)),
            unexplained_torque_com=float(np.concatenate(self._tcom).mean()),
        )
        return out
