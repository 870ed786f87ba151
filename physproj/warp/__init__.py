"""GPU backend: batched tracking of many clips at once with MuJoCo Warp (``pip install physproj[warp]``):
the whole-body QP (``method="qp"``, the default of :func:`project_motions_warp` and the projector;
:mod:`.qp`, :mod:`._qp_kernels`), PD and the residual PD baseline.

* :func:`project_batch_warp`: clips in, one :class:`~physproj.trackers.TrackResult` per clip
  (humanoid built and clip retargeted as :func:`physproj.projection.project` does).
* :func:`project_motions_warp` / :class:`WarpMotionProjector` (:mod:`.motions`): motions in, projected
  motions out (``project``'s steps 1-3 per clip, one device run for the batch); the projector the
  diffusion hook (:class:`physproj.diffusion.MotionTensorProjector`) takes.
* :func:`track_batch_warp`: the tracker level: ``(model, Reference)`` pairs in, the batched
  counterpart of :func:`physproj.trackers.track_pd` and (``method="qp"``, :class:`QPOptions`) of the
  CPU QP tracker.
* :mod:`.backend`: devices, per-world model parameters, contact capacities, CUDA-graph loop.

Runs on any Warp device, including ``"cpu"`` (slow, for tests). See docs/warp.md.
"""

from .batch import METHODS, project_batch_warp, track_batch_warp
from .motions import MotionProjection, WarpMotionProjector, project_motions_warp
from .qp import QPOptions

__all__ = [
    "METHODS",
    "project_batch_warp",
    "track_batch_warp",
    "project_motions_warp",
    "MotionProjection",
    "WarpMotionProjector",
    "QPOptions",
]
