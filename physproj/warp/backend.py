"""MuJoCo Warp plumbing of the batched tracker: devices, batched models, batched data, the step loop.

Body proportions across worlds
------------------------------
A ``mujoco_warp.Model`` serves any number of worlds; fields whose array spec starts with ``*``
(``body_pos``, ``body_mass``, ``geom_size``, ``jnt_range``, ``actuator_ctrlrange``, ``qpos0``,
...) may carry one row per world (kernels read ``field[worldid % field.shape[0]]``).
:func:`put_batched_model` uses this: worlds whose models have the same *structure* (every
non-batchable field equal: sizes, topology, joint and geom types, options) share one Model, and
the batchable fields that differ between them (humanoids of the same skeleton built from
different clips differ in feet, inertias and joint ranges; skeletons with other bone lengths in
offsets too) are uploaded per world. :func:`group_by_structure` splits worlds whose models differ
in structure (other skeleton topologies, other joint types) into groups; each group gets its own
Model and Data and the groups run one after the other.

Contact and constraint capacity
-------------------------------
``put_data(..., nworld=N, nconmax=C, njmax=J)``: contacts live in one pool of ``C * N`` slots
shared by all worlds; constraint rows are ``J`` per world. The humanoid tracking a clip upright
has at most ~16 floor contacts (4 per foot box) and 4 rows per contact (pyramidal friction, condim
3) plus joint limits, so the defaults ``nconmax = 32``, ``njmax = 128`` leave room; a fallen body
needs more. Overflow is never silent: MuJoCo Warp's per-world ``Data.overflow`` bits are read by
the monitor kernel and an overflowed world is stopped with an ``overflow`` failure (the run goes
on for the others, as ``--overflow_behavior continue`` in MuJoCo Warp's testspeed, but the world's
result is not trusted). The printed warnings are switched off (``opt.warn_overflow = 0``).

CUDA graphs
-----------
On a CUDA device the per-step launch sequence (``step1``, the tracker kernels, ``step2``) is
captured once for ``chunk`` steps (``wp.ScopedCapture``) and replayed; one warm-up step runs
before the capture so that only the modules actually used are compiled (``force_module_load`` off)
and the state is reset afterwards. On the CPU device the kernels are launched step by step.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import mujoco_warp as mjw
import numpy as np
import warp as wp

from physproj.errors import UsageError

__all__ = [
    "DEFAULT_NCONMAX",
    "DEFAULT_NJMAX",
    "resolve_device",
    "device_name",
    "structure_key",
    "group_by_structure",
    "put_batched_model",
    "dense_jacobian",
    "make_batch_data",
    "StepLoop",
]

#: contacts per world (pooled over the batch)
DEFAULT_NCONMAX = 32
#: constraint rows per world
DEFAULT_NJMAX = 128

# fields that differ between same-structure humanoids but are not batchable in MuJoCo Warp and
# are not read by anything this backend runs (dof_length only weights sleeping, which is off)
_IGNORED_UNBATCHED = frozenset({"dof_length"})


def resolve_device(device: Any = None) -> Any:
    """The Warp device to run on: ``None`` -> Warp's preferred device (``cuda:0`` if there is one,
    else ``cpu``); otherwise anything ``wp.get_device`` accepts (``"cpu"``, ``"cuda:1"``)."""
    wp.init()
    try:
        return wp.get_preferred_device() if device is None else wp.get_device(device)
    except (RuntimeError, ValueError) as e:
        raise UsageError(f"unknown Warp device {device!r} ({e}); choose: cpu, cuda, cuda:<n>") from None


def device_name(device: Any) -> str:
    """``"cpu (<processor>)"`` or the CUDA device's name (``NVIDIA H100 80GB HBM3``)."""
    dev = wp.get_device(device)
    if dev.is_cuda:
        return f"{dev.alias} ({dev.name})"
    import platform

    return f"cpu ({platform.processor() or platform.machine()})"


def _is_batchable(spec: Any) -> bool:
    shape = getattr(spec, "shape", None)
    return isinstance(shape, tuple) and len(shape) > 0 and shape[0] == "*"


def _model_fields() -> list[dataclasses.Field]:
    return list(dataclasses.fields(mjw.Model))


def structure_key(model: mujoco.MjModel) -> str:
    """Hash of everything a shared ``mujoco_warp.Model`` needs equal: every ``Model`` field that
    cannot differ per world (sizes, topology, types, addresses, options), plus the shapes of the
    batchable ones. Models with equal keys can run in one Model with per-world parameters."""
    h = hashlib.sha1()
    for f in _model_fields():
        if f.name in ("opt", "callback") or f.name in _IGNORED_UNBATCHED:
            continue
        v = getattr(model, f.name, None)
        if v is None or callable(v):
            continue
        a = np.asarray(v)
        if a.dtype == object:
            continue
        h.update(f.name.encode())
        h.update(repr(a.shape).encode())
        if not _is_batchable(f.type):
            h.update(np.ascontiguousarray(a).tobytes())
    for f in dataclasses.fields(_option_type()):
        if _is_batchable(f.type):
            continue
        v = getattr(model.opt, f.name, None)
        if v is not None:
            h.update(f"{f.name}={np.asarray(v).tolist()!r}".encode())
    return h.hexdigest()


def _option_type() -> type:
    from mujoco_warp._src import types  # the Option dataclass is not re-exported

    return types.Option


def group_by_structure(models: Sequence[mujoco.MjModel]) -> list[list[int]]:
    """Indices of ``models`` grouped by :func:`structure_key` (first-seen order)."""
    keys: dict[int, str] = {}
    groups: dict[str, list[int]] = {}
    for i, m in enumerate(models):
        k = keys.get(id(m))
        if k is None:
            k = keys[id(m)] = structure_key(m)
        groups.setdefault(k, []).append(i)
    return list(groups.values())


def dense_jacobian(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` with ``opt.jacobian = mjJAC_DENSE`` (``model`` itself is not changed).

    Why: for ``nv > 32`` MuJoCo Warp picks its sparse path, whose deterministic mode sorts every
    atomic contribution to the Newton Hessian (``nworld * njmax * nv (nv + 1) / 2`` records); for
    this humanoid (nv 66, njmax 128) the sort's workspace passes Warp's 32-bit array limit at 256
    worlds (3.8e9 bytes, measured on an H200). The dense path builds the Hessian with tiled
    products, no atomics. C MuJoCo's results do not depend on the choice beyond round-off.
    """
    if model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE:
        return model
    out = copy.copy(model)
    out.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    return out


def put_batched_model(models: Sequence[mujoco.MjModel]) -> tuple[Any, tuple[str, ...]]:
    """One ``mujoco_warp.Model`` for ``len(models)`` worlds (world ``w`` simulates ``models[w]``).

    All models must share :func:`structure_key`. Batchable fields that differ between them get
    one row per world; the rest are shared. Must run under the target device's scope.

    Returns:
        ``(model, batched_fields)``: the device model and the names of the per-world fields.
    """
    if not models:
        raise UsageError("put_batched_model needs at least one model")
    uniq: dict[int, mujoco.MjModel] = {}
    for m in models:
        uniq.setdefault(id(m), m)
    ms = list(uniq.values())
    if len(ms) > 1:
        k0 = structure_key(ms[0])
        for m in ms[1:]:
            if structure_key(m) != k0:
                raise UsageError("models of one batch differ in structure; group them with group_by_structure")
    varying: list[str] = []
    if len(ms) > 1:
        for f in _model_fields():
            if not _is_batchable(f.type):
                continue
            v0 = getattr(ms[0], f.name, None)
            if v0 is None:
                continue
            a0 = np.asarray(v0)
            if a0.size == 0:
                continue
            if any(not np.array_equal(a0, np.asarray(getattr(m, f.name))) for m in ms[1:]):
                varying.append(f.name)
        varying += [f"opt.{n}" for n in _varying_options(ms)]
    fields = [v for v in varying if not v.startswith("opt.")]
    dm = mjw.put_model(ms[0], batch_sizes={n: len(models) for n in fields})
    for name in fields:
        arr = getattr(dm, name)
        target = arr.numpy()
        vals = np.stack([np.asarray(getattr(m, name), dtype=np.float64) for m in models])
        arr.assign(vals.reshape(target.shape).astype(target.dtype))
    for name in (v[4:] for v in varying if v.startswith("opt.")):
        arr = getattr(dm.opt, name)
        vals = np.stack([np.asarray(getattr(m.opt, name), dtype=np.float64) for m in models])
        old = arr.numpy()
        setattr(dm.opt, name, wp.array(vals.reshape((len(models),) + old.shape[1:]).astype(old.dtype), dtype=arr.dtype))
    return dm, tuple(varying)


def _varying_options(ms: Sequence[mujoco.MjModel]) -> list[str]:
    out = []
    for f in dataclasses.fields(_option_type()):
        if not _is_batchable(f.type) or not hasattr(ms[0].opt, f.name):
            continue
        a0 = np.asarray(getattr(ms[0].opt, f.name))
        if any(not np.array_equal(a0, np.asarray(getattr(m.opt, f.name))) for m in ms[1:]):
            out.append(f.name)
    return out


def make_batch_data(model: mujoco.MjModel, nworld: int, *, nconmax: int | None = None, njmax: int | None = None) -> Any:
    """``mujoco_warp.Data`` for ``nworld`` worlds of ``model`` (a fresh ``MjData``: zero
    warm-start, no contacts, like the CPU tracker's), ``nconmax`` contacts per world (pooled) and
    ``njmax`` constraint rows per world (defaults :data:`DEFAULT_NCONMAX`, :data:`DEFAULT_NJMAX`)."""
    nconmax = DEFAULT_NCONMAX if nconmax is None else int(nconmax)
    njmax = DEFAULT_NJMAX if njmax is None else int(njmax)
    if nconmax < 1 or njmax < 1:
        raise UsageError(f"nconmax and njmax must be >= 1, got {nconmax}, {njmax}")
    return mjw.put_data(model, mujoco.MjData(model), nworld=int(nworld), nconmax=nconmax, njmax=njmax)


class StepLoop:
    """Runs ``body()`` (the launches of one simulation step) ``n`` times, as a replayed CUDA graph
    of ``chunk`` steps on CUDA devices (``graph=None``: on CUDA only) or launch by launch.

    ``stop()`` is polled every ``poll`` steps (one small device-to-host copy) to end early once
    every world is done; steps past the end are harmless (done worlds are parked).
    """

    def __init__(self, body: Callable[[], None], device: Any, *, graph: bool | None = None, chunk: int = 20) -> None:
        self.body = body
        self.device = wp.get_device(device)
        self.use_graph = self.device.is_cuda if graph is None else bool(graph)
        if self.use_graph and not self.device.is_cuda:
            raise UsageError("CUDA graphs need a CUDA device; choose graph=False on the CPU")
        self.chunk = max(1, int(chunk)) if self.use_graph else 1
        self.graph = None

    def capture(self) -> None:
        """Capture the graph (call after a warm-up step, so every module is already loaded)."""
        if self.use_graph and self.graph is None:
            with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
                for _ in range(self.chunk):
                    self.body()
            self.graph = cap.graph

    def run(self, n: int, stop: Callable[[], bool] | None = None, poll: int = 100) -> int:
        """Run ``n`` steps (rounded up to whole chunks); returns the steps launched."""
        self.capture()
        done = 0
        next_poll = poll
        while done < n:
            if self.use_graph:
                wp.capture_launch(self.graph)
                done += self.chunk
            else:
                self.body()
                done += 1
            if stop is not None and done >= next_poll:
                next_poll = done + poll
                if stop():
                    break
        wp.synchronize_device(self.device)
        return done
