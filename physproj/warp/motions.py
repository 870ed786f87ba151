"""Motions in, projected motions out, a whole batch per call on the Warp backend.

:func:`project_motions_warp` is the batched counterpart of :func:`physproj.projection.project` for
``method`` in ``("qp", "pd", "pd+residual")``: per clip, on the host, the same steps 1-3 as ``project``
(:func:`~physproj.projection.retarget_to_humanoid`: humanoid built for the clip, rotation data
mapped directly, position-only data through branch-offset fitting and IK; then
:func:`~physproj.preprocess.ground_reference` and the resampled
:class:`~physproj.trackers.Reference`), then **one** :func:`~physproj.warp.track_batch_warp` call for
all clips, then each simulated trajectory mapped back onto its clip's skeleton and rate.

:class:`WarpMotionProjector` wraps it as the ``motions -> motions`` callable that
:class:`physproj.diffusion.MotionTensorProjector` takes (the DDIM hook projects the whole batch
in one device run per scheduled step).

A clip the humanoid does not track to the end (fell, drifted, ...) keeps its simulated frames up to
the failure and its own input frames after it (``MotionProjection.frames_tracked`` says where);
its ``success`` is False. Host work per clip (retargeting, IK, grounding, gains, feed-forward) is
the part that does not run on the device; ``workers > 1`` spreads the retargeting over processes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physproj.errors import UsageError
from physproj.motion import Motion
from physproj.projection import GENERATED_GROUND
from physproj.trackers.base import TrackResult

from .batch import METHODS, track_batch_warp

__all__ = ["MotionProjection", "prepare_motion", "project_motions_warp", "WarpMotionProjector"]


@dataclass(frozen=True, eq=False)
class MotionProjection:
    """One clip's projection.

    ``motion``: same skeleton, fps and frame count as the input; ``track``: the device run's
    :class:`~physproj.trackers.TrackResult` (``qpos (N, nq)`` at ``1 / dt``); ``frames_tracked``:
    input frames covered by the simulation (all of them when ``success``); ``resets``: input frames
    where the humanoid was put back on the reference (``max_resets``; empty by default): the
    simulation covers ``frames_tracked`` frames, but only piecewise, and ``success`` is False.
    """

    motion: Motion
    track: TrackResult
    success: bool
    frames_tracked: int
    fail_reason: str | None
    resets: tuple[int, ...] = ()


def prepare_motion(motion: Motion, *, ground: bool | str = True) -> tuple[Any, Motion, Any]:
    """``(humanoid, motion on the humanoid's skeleton, Reference)``: steps 1-3 of ``project``, through
    its own :func:`~physproj.projection.prepare_reference` (held leading glitch frames, grounding with
    the HumanML3D stance floor; an earlier copy of those steps here had neither, and the Warp path
    tracked MDM samples on a differently grounded reference)."""
    clip = _prepare_clip(motion, ground)
    return clip.hum, clip.motion, clip.ref


def _prepare_clip(motion: Motion, ground: bool | str) -> Any:
    """``project``'s own preparation (:func:`physproj.projection._prepare_clip`), with the clip's
    contact bodies from its reference in ``.options``."""
    from physproj.projection import _prepare_clip as prepare

    return prepare(motion, "qp", ground, 0.0, {})


def _prepare_for_pool(args: tuple[Motion, bool]) -> Any:
    return _prepare_clip(args[0], args[1])


def project_motions_warp(
    motions: Sequence[Motion],
    *,
    method: str = "qp",
    device: Any = None,
    ground: bool | str = True,
    workers: int = 1,
    timings: dict[str, float] | None = None,
    max_resets: int = 0,
    **options: Any,
) -> list[MotionProjection]:
    """Project every clip of ``motions`` in one batched Warp run (module docstring).

    Args:
        method: ``"qp"`` (the whole-body QP, residual-free, default), ``"pd"`` (residual-free) or
            ``"pd+residual"``.
        device: Warp device (``None``: ``cuda:0`` if present, else ``cpu``).
        ground: pre-correct floor offset and foot skating of each reference, as ``project``.
        workers: processes for the per-clip host work (retargeting, grounding; then gains and
            feed-forward in :func:`~physproj.warp.track_batch_warp`); 1: in this process.
        timings: if given, filled with ``prepare_s`` (host steps 1-3), ``track_s`` (the whole
            ``track_batch_warp`` calls) and ``map_s`` (simulated qpos back to motions).
        max_resets: the reset-on-fall fail-safe of :func:`physproj.project` (0: off): the clips
            that failed are put back on their references :data:`physproj.projection.RESET_BACKUP_S`
            before the failure and tracked on from there, all of them in one more batched run per
            round, up to this many rounds (:func:`physproj.projection.reset_rounds`;
            ``MotionProjection.resets``).
        **options: passed to :func:`~physproj.warp.track_batch_warp` (``stop_on_failure``,
            ``criteria``, ``nconmax``, ...).
    """
    from physproj.qpos import resample_qpos

    if method not in METHODS:
        raise UsageError(f"unknown Warp tracking method {method!r}; choose one of: {', '.join(METHODS)}")
    from physproj.projection import _resets_option, reset_rounds, reset_said

    max_resets = _resets_option(max_resets, method)
    motions = list(motions)
    if not motions:
        return []
    t0 = time.perf_counter()
    if workers > 1 and len(motions) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=int(workers)) as ex:
            prepared = list(ex.map(_prepare_for_pool, [(m, ground) for m in motions]))
    else:
        prepared = [_prepare_clip(m, ground) for m in motions]
    t1 = time.perf_counter()
    if options.get("contact_bodies") is None:  # each clip's own, as physproj.project derives them
        options["contact_bodies"] = [c.options["contact_bodies"] for c in prepared]
    bodies = options.pop("contact_bodies")
    per_clip = isinstance(bodies, (list, tuple)) and len(bodies) == len(prepared) and not any(isinstance(b, str) for b in bodies)

    def run(idx: Sequence[int], refs: Sequence[Any]) -> list[TrackResult]:
        return track_batch_warp(
            [prepared[i].model for i in idx], list(refs), method=method, device=device, workers=workers,
            contact_bodies=[bodies[i] for i in idx] if per_clip else bodies,
            **{"max_replans": 25, **options},  # re-planning as physproj.project (on the device)
        )

    trs = run(range(len(prepared)), [c.ref for c in prepared])
    resets: list[tuple[int, ...]] = [()] * len(trs)
    if max_resets:
        trs, resets = reset_rounds(prepared, trs, run, max_resets, options.get("criteria"))
    t2 = time.perf_counter()
    out = []
    for m, c, tr, rs in zip(motions, prepared, trs, resets):
        hum, mo = c.hum, c.motion
        n_sim = mo.num_frames if tr.success else max(0, min(mo.num_frames, int(tr.frames_tracked)))
        pos = np.array(m.positions, dtype=float)
        if n_sim > 0 and tr.num_steps > 0:
            q = resample_qpos(hum.model, tr.qpos, 1.0 / tr.dt, mo.fps, n_out=n_sim)
            sim = hum.motion_from_qpos(q, mo.fps, mo.slice(0, n_sim) if n_sim < mo.num_frames else mo)
            pos[:n_sim] = sim.positions[:n_sim]
        meta = dict(m.meta)
        ok = bool(tr.success) and not rs
        reason = tr.fail_reason
        if rs:
            reason = reset_said(rs) if tr.success else f"{reset_said(rs)}; then {tr.fail_reason}"
        meta["projection"] = {"backend": "warp", "method": method, "success": ok, "frames_tracked": n_sim, "resets": list(rs)}
        proj = Motion.from_positions(m.skeleton, m.fps, pos, meta=meta)
        out.append(MotionProjection(proj, tr, ok, int(n_sim), reason, tuple(rs)))
    t3 = time.perf_counter()
    if timings is not None:
        timings.update(prepare_s=t1 - t0, track_s=t2 - t1, map_s=t3 - t2)
    return out


@dataclass
class WarpMotionProjector:
    """``motions -> motions`` for :class:`physproj.diffusion.MotionTensorProjector`: one
    :func:`project_motions_warp` call per scheduled step, with the whole batch.

    Counts what happened: ``calls`` (batches), ``clips``, ``failures`` and their ``reasons`` (first
    word of ``fail_reason``), and the summed ``timings`` (``prepare_s``, ``track_s``, ``map_s``,
    ``loop_s`` = device step loop). With ``max_resets`` (the reset-on-fall fail-safe of
    :func:`project_motions_warp`), a clip that covers every frame through resets is no failure;
    ``resets`` counts the resets and ``reset_clips`` the clips that needed them.

    Made for a sampler's generated motion: with method ``qp`` and no ``qp_options`` in ``options``
    it tracks with :meth:`physproj.trackers.QPGains.generated` (no reference-acceleration
    feed-forward, swing feet at 8 Hz; measured with the CPU QP: 27 of 64 diffusion samples tracked
    against 9 with the mocap defaults); ``options={"qp_options": QPOptions()}`` restores those.
    """

    method: str = "qp"
    device: Any = None
    #: the grounding (``project``'s ``ground``); generated motion's default, the root foot lock
    ground: bool | str = GENERATED_GROUND
    workers: int = 1
    options: dict[str, Any] = field(default_factory=dict)
    max_resets: int = 0
    calls: int = 0
    clips: int = 0
    failures: int = 0
    resets: int = 0
    reset_clips: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def __call__(self, motions: list[Motion]) -> list[Motion]:
        tim: dict[str, float] = {}
        opts = dict(self.options)
        if self.method == "qp" and "qp_options" not in opts:
            from physproj.projection import generated_gain_options

            opts.update(generated_gain_options("warp"))
        res = project_motions_warp(
            motions, method=self.method, device=self.device, ground=self.ground, workers=self.workers, timings=tim,
            max_resets=self.max_resets, **opts,
        )
        self.calls += 1
        self.clips += len(res)
        if res:
            tim["loop_s"] = float(res[0].track.info["loop_s"])
        for k, v in tim.items():
            self.timings[k] = self.timings.get(k, 0.0) + v
        for m, r in zip(motions, res):
            if r.resets:
                self.resets += len(r.resets)
                self.reset_clips += 1
            if not r.success and not (r.resets and r.frames_tracked >= m.num_frames):
                self.failures += 1
                kind = str(r.fail_reason).split(":")[0]
                self.reasons[kind] = self.reasons.get(kind, 0) + 1
        return [r.motion for r in res]

    def reset(self) -> None:
        self.calls = self.clips = self.failures = self.resets = self.reset_clips = 0
        self.reasons = {}
        self.timings = {}
