"""GPU backend: batched PD tracking of many clips at once with MuJoCo Warp (``pip install physproj[warp]``).

* :func:`project_batch_warp`: clips in, one :class:`~physproj.trackers.TrackResult` per clip
  (humanoid built and clip retargeted as :func:`physproj.projection.project` does).
* :func:`track_batch_warp`: the tracker level: ``(model, Reference)`` pairs in, the batched
  counterpart of :func:`physproj.trackers.track_pd`.
* :mod:`.backend`: devices, per-world model parameters, contact capacities, CUDA-graph loop.

Runs on any Warp device, including ``"cpu"`` (slow, for tests). See docs/warp.md.
"""

from .batch import METHODS, project_batch_warp, track_batch_warp

__all__ = ["METHODS", "project_batch_warp", "track_batch_warp"]
