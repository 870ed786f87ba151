#!/usr/bin/env python
"""PhysDiff-style physics projection inside a motion diffusion sampler, end to end, on a CPU.

1. Data: the shared data's motions as HumanML3D 263 features (:mod:`tiny_mdm`): the Bandai / CMU
   BVH clips mapped onto the 22 joints, 20 fps, plus mirror images; every 5th clip of each source
   held out. ``--sources all`` adds the 44 rhythmic MDM outputs (sessions 1-22's model): another
   diffusion model's samples, which skate and float, so a prior trained on them generates those
   artifacts and the "real" held-out windows include them.
2. Train a small transformer diffusion model (x0 prediction, cosine schedule, 1000 steps) on random
   64-frame crops of the normalised features, and a 1-D conv autoencoder whose embedding gives the
   FID and the diversity. Weights are cached in ``~/.cache/physproj/diffusion_physdiff``.
3. Sample with diffusers' ``DDIMScheduler(clip_sample=False)``, 50 steps, three ways from the same
   noise: no projection; post-hoc projection of the final sample; PhysDiff's schedule (the x0
   prediction projected at the last 4 of the 50 steps, :class:`physproj.diffusion.PhysicsGuidedScheduler`
   with :class:`physproj.diffusion.codecs.MotionTensorProjector`).
4. A markdown table: PhysDiff/GMD joint metrics (:func:`physproj.metrics.pooled_joint_metrics`),
   deviation from the unprojected sample, FID to held-out real windows, diversity, sampling time.

The projection is :func:`physproj.project` (``--method`` / ``--seed`` / ``--qp-gains`` passed on); a projection that
fails keeps the unprojected clip and is counted in the table. Where physproj has no ``project`` the
projected rows are marked pending. ``--stand-in floor-snap`` replaces the physics by a kinematic
stand-in (every frame shifted so its lowest joint touches the floor: not physics) to exercise the
plumbing.

Usage::

    python examples/diffusion_physdiff.py            # ~15 min training on 2 idle cores (cached after), + ~6 min projections
    python examples/diffusion_physdiff.py --quick    # ~1 min smoke run (nothing written)
    python examples/diffusion_physdiff.py --out benchmarks/diffusion_results.md
"""

from __future__ import annotations

import argparse
import copy
import datetime
import hashlib
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

CACHE = Path.home() / ".cache" / "physproj" / "diffusion_physdiff"
WINDOW = 64
DDIM_STEPS = 50
PHYSDIFF_END = 4
FOOT_JOINTS = (10, 11)
SOURCES = ("mdm-rhythmic", "bvh-bandai", "bvh-cmu")
SOURCE_SETS = {"mocap": ("bvh-bandai", "bvh-cmu"), "all": SOURCES}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a ~1 minute smoke run (short training, few samples; writes nothing unless --out)")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data", help="the shared data folder (default: ../shared/data)")
    ap.add_argument("--out", type=Path, default=None, help="markdown table to write (default: benchmarks/diffusion_results.md; none with --quick)")
    ap.add_argument("--train-steps", type=int, default=None, help="diffusion training steps (default 3000, quick 100)")
    ap.add_argument("--ae-steps", type=int, default=None, help="FID autoencoder training steps (default 1000, quick 100)")
    ap.add_argument("--num-samples", type=int, default=None, help="unprojected samples, for FID (default 256, quick 64)")
    ap.add_argument("--projected-samples", type=int, default=None, help="samples drawn with each projection (default 64, quick 8)")
    ap.add_argument("--method", default=None, help="physproj.project method (default: its own)")
    ap.add_argument("--qp-gains", nargs="*", default=None, metavar="NAME=VALUE",
                    help="QP tracker gains (physproj.trackers.QPGains fields, over its defaults); not given: "
                         "QPGains.generated(), the preset for generated motion (pose_ff=0, swing=8); --qp-gains alone: the defaults")
    ap.add_argument("--smooth", type=float, default=0.0, metavar="HZ",
                    help="low-pass the decoded motion at HZ before tracking (physproj.project's smooth_hz; 0: off)")
    ap.add_argument("--max-resets", type=int, default=0, metavar="N",
                    help="reset-on-fall fail-safe: where the humanoid falls, put it back on the clip and go on, up to N times "
                         "per projection (physproj.project's max_resets; 0: off, a failed projection keeps the unprojected clip)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save-samples", type=Path, default=None, metavar="DIR",
                    help="also write the unprojected samples that get projected (the first --projected-samples) as "
                    "DIR/sample_NNN.npz, e.g. for `physproj clean DIR --gains generated`")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: on a shared 2-core machine more threads oversubscribe and run slower)")
    ap.add_argument("--stand-in", choices=["floor-snap"], default=None, help="replace the physics projection by a kinematic stand-in (NOT physics), to exercise the plumbing")
    ap.add_argument("--sources", default="mocap", metavar="LIST",
                    help="training (and held-out real) clips: 'mocap' (Bandai + CMU BVH, the default), 'all' (also the 44 "
                         "MDM rhythmic outputs, sessions 1-22's model), or a comma list of " + ", ".join(SOURCES))
    ap.add_argument("--retrain", action="store_true", help="ignore cached weights")
    ap.add_argument("--max-train-minutes", type=float, default=18.0,
                    help="stop the denoiser's training early past this wall time (keeps a run on a busy CPU under 30 min)")
    a = ap.parse_args(argv)
    q = a.quick
    names = SOURCE_SETS.get(a.sources) or tuple(x.strip() for x in a.sources.split(",") if x.strip())
    bad = [x for x in names if x not in SOURCES]
    if bad or not names:
        ap.error(f"--sources: unknown source {bad[0] if bad else a.sources!r}; choose 'mocap', 'all' or a comma list of "
                 + ", ".join(SOURCES))
    a.source_names = tuple(x for x in SOURCES if x in names)
    a.train_steps = a.train_steps or (100 if q else 3000)
    a.ae_steps = a.ae_steps or (100 if q else 1000)
    a.num_samples = a.num_samples or (64 if q else 256)
    a.projected_samples = min(a.projected_samples or (8 if q else 64), a.num_samples)
    if a.out is None and not q:
        a.out = REPO / "benchmarks" / "diffusion_results.md"
    return a


# --------------------------------------------------------------------------------------- training
def _batches(feats, mean, std, batch, rng):
    """Random WINDOW-frame crops of the (clip and mirror) feature sequences, normalised."""
    import torch

    lens = np.array([len(f) - WINDOW + 1 for f in feats], dtype=float)
    prob = lens / lens.sum()
    norm = [((f - mean) / std).astype(np.float32) for f in feats]
    while True:
        idx = rng.choice(len(feats), size=batch, p=prob)
        out = np.stack([norm[i][s : s + WINDOW] for i, s in ((i, rng.integers(0, lens[i])) for i in idx)])
        yield torch.from_numpy(out)


def make_scheduler():
    from diffusers import DDIMScheduler

    # MDM: cosine schedule, 1000 steps, x0 prediction. clip_sample=False: the features are not in
    # [-1, 1], and clipping would clamp the projected x0 (PhysicsGuidedScheduler refuses it).
    return DDIMScheduler(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2", clip_sample=False, prediction_type="sample")


def train_denoiser(args, feats, mean, std, log):
    import torch

    from tiny_mdm import Denoiser

    torch.manual_seed(args.seed)
    model = Denoiser(window=WINDOW)
    ema = copy.deepcopy(model).eval()
    sched = make_scheduler()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    steps = args.train_steps
    lr = lambda i: min(1.0, (i + 1) / 100) * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * i / steps)))  # noqa: E731
    rng = np.random.default_rng(args.seed)
    data = _batches(feats, mean, std, 64, rng)
    gen = torch.Generator().manual_seed(args.seed)
    t0 = time.time()
    losses = []
    for i in range(steps):
        for g in opt.param_groups:
            g["lr"] = 2e-4 * lr(i)
        x0 = next(data)
        t = torch.randint(0, 1000, (x0.shape[0],), generator=gen)
        noise = torch.randn(x0.shape, generator=gen)
        loss = torch.nn.functional.mse_loss(model(sched.add_noise(x0, noise, t), t), x0)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        with torch.no_grad():
            decay = min(0.999, (1 + i) / (10 + i))
            for pe, pm in zip(ema.parameters(), model.parameters()):
                pe.mul_(decay).add_(pm.detach(), alpha=1 - decay)
        losses.append(loss.item())
        if (i + 1) % max(1, steps // 10) == 0:
            log(f"  denoiser step {i + 1}/{steps}  loss {np.mean(losses[-50:]):.4f}  {time.time() - t0:.0f} s")
        if time.time() - t0 > 60 * args.max_train_minutes:
            log(f"  stopped at step {i + 1}: past --max-train-minutes {args.max_train_minutes}")
            steps = i + 1
            break
    return ema, {"steps": steps, "seconds": time.time() - t0, "final_loss": float(np.mean(losses[-50:]))}


def train_autoencoder(args, windows, log):
    import torch

    from tiny_mdm import MotionAutoencoder

    torch.manual_seed(args.seed + 1)
    ae = MotionAutoencoder(window=WINDOW)
    opt = torch.optim.AdamW(ae.parameters(), lr=1e-3, weight_decay=0.01)
    x = torch.from_numpy(windows.astype(np.float32))
    gen = torch.Generator().manual_seed(args.seed + 1)
    t0 = time.time()
    steps = args.ae_steps
    for i in range(args.ae_steps):
        if time.time() - t0 > 60 * args.max_train_minutes / 4:
            log(f"  autoencoder stopped at step {i}: past a quarter of --max-train-minutes")
            steps = i
            break
        idx = torch.randint(0, len(x), (128,), generator=gen)
        loss = ae.loss(x[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (i + 1) % max(1, args.ae_steps // 5) == 0:
            log(f"  autoencoder step {i + 1}/{args.ae_steps}  loss {loss.item():.4f}")
    return ae.encoder.eval(), {"steps": steps, "seconds": time.time() - t0, "final_loss": loss.item()}


# --------------------------------------------------------------------------------------- sampling
def sample(model, x_T, projector=None, log=None):
    """DDIM-50 from ``x_T``; with ``projector``, PhysDiff's schedule (the last 4 steps)."""
    import torch

    from physproj.diffusion import PhysicsGuidedScheduler, ProjectionSchedule

    base = make_scheduler()
    base.set_timesteps(DDIM_STEPS)
    sched = base
    if projector is not None:
        sched = PhysicsGuidedScheduler(base, projector, ProjectionSchedule.end(PHYSDIFF_END, base.timesteps))
    x = x_T
    for t in sched.timesteps:
        with torch.no_grad():
            out = model(x, t)
        x = sched.step(out, t, x).prev_sample
        if log is not None and projector is not None and sched.is_scheduled(int(t)):
            log(f"    projected at t = {int(t)} (mean move {projector.deviation_mm[-1]:.1f} mm)")
    return x


def resolve_project():
    """``physproj.project`` if this installation has it (the exported function, else the
    ``physproj.project`` module's), or None."""
    import importlib

    import physproj

    fn = getattr(physproj, "project", None)
    if callable(fn):
        return fn, "physproj.project"
    try:
        fn = getattr(importlib.import_module("physproj.projection"), "project", None)
    except ImportError:
        return None, None
    return (fn, "physproj.projection.project") if callable(fn) else (None, None)


class PhysicsProjector:
    """``project`` on each motion. A projection that fails (the humanoid falls, an error, fewer
    frames back) keeps the input clip, and is counted: the table reports the failures. With
    ``max_resets``, a projection that covers every frame through resets (the humanoid put back on
    the clip after a fall: physical only between the resets) is used, and its resets counted."""

    def __init__(self, project, method, seed, gains=None, smooth_hz=0.0, max_resets=0):
        import inspect

        self.project = project
        self.kwargs = {"seed": seed} if method is None else {"method": method, "seed": seed}
        if "ground" in inspect.signature(project).parameters:
            try:  # generated motion's grounding (the root foot lock: 25 of the 64 samples tracked, 8 with the leg lock)
                from physproj.projection import GENERATED_GROUND

                self.kwargs["ground"] = GENERATED_GROUND
            except ImportError:  # a physproj without it: its own default
                pass
        if smooth_hz:
            self.kwargs["smooth_hz"] = smooth_hz
        if max_resets:
            self.kwargs["max_resets"] = max_resets
        self.resets = 0  # resets in all
        self.reset_clips = 0  # projections used although they needed resets
        self.continuous = []  # per used projection: fraction of frames before its first reset
        if gains is not None:
            self.kwargs["gains"] = gains
        if "metrics" in inspect.signature(project).parameters:
            self.kwargs["metrics"] = False  # before/after scores: not needed here, they cost time
        self.calls = self.failures = 0
        self.seconds = 0.0
        self.reasons: dict[str, int] = {}
        self.tracked: list[bool] = []  # per projected clip, in call order: tracked to the end without a reset

    def __call__(self, motions):
        out = []
        for m in motions:
            self.calls += 1
            t0 = time.time()
            try:
                res = self.project(m, **self.kwargs)
                p = res.motion
                resets = tuple(getattr(res, "resets", ()))
                covered = p.num_frames == m.num_frames and bool(np.all(np.isfinite(p.positions)))
                ok = (bool(getattr(res, "success", True)) or bool(resets)) and covered
                reason = getattr(res, "fail_reason", None) or "frames differ / non-finite"
                if ok:
                    self.continuous.append(min(res.frames_tracked, m.num_frames) / m.num_frames)
                    if resets:
                        self.resets += len(resets)
                        self.reset_clips += 1
            except Exception as e:  # a projection error must not end the benchmark: count it
                ok, reason, p, resets = False, type(e).__name__, m, ()
            self.seconds += time.time() - t0
            # tracked: one forward simulation to the end (a projection through resets is used, not tracked)
            self.tracked.append(bool(ok) and not resets)
            if not ok:
                self.failures += 1
                kind = str(reason).split(":")[0]
                self.reasons[kind] = self.reasons.get(kind, 0) + 1
                p = m
            out.append(p)
        return out

    def counts(self):
        return self.calls, self.failures


def floor_snap(motions):
    """Kinematic stand-in (NOT physics): each frame shifted vertically so its lowest joint is at z = 0."""
    return [m.replace(positions=m.positions - np.array([0.0, 0.0, 1.0]) * m.positions[:, :, 2].min(axis=1)[:, None, None]) for m in motions]


# --------------------------------------------------------------------------------------- metrics
def embed(encoder, positions_list, mean, std):
    """Embeddings of Y-up-agnostic clips: Z-up positions -> HumanML3D features of the window -> encoder."""
    import torch

    from physproj.io.hml263 import encode_263
    from physproj.units import from_z_up
    from tiny_mdm import canonicalise

    feats = np.stack([(encode_263(canonicalise(from_z_up(p, "y"))) - mean) / std for p in positions_list]).astype(np.float32)
    with torch.no_grad():
        return encoder(torch.from_numpy(feats)).double().numpy()


def fid(a, b):
    from scipy import linalg

    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = linalg.sqrtm(s1 @ s2)
    covmean = (covmean[0] if isinstance(covmean, tuple) else covmean).real
    return float(np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


def diversity(e, rng, pairs=300):
    i = rng.integers(0, len(e), pairs)
    j = rng.integers(0, len(e), pairs)
    keep = i != j
    return float(np.linalg.norm(e[i[keep]] - e[j[keep]], axis=1).mean())


def physical(positions_list):
    from physproj.metrics import pooled_joint_metrics

    return pooled_joint_metrics(positions_list, 20.0, FOOT_JOINTS)


def mpjpe_mm(a_list, b_list):
    return float(np.mean([np.linalg.norm(a - b, axis=-1).mean() for a, b in zip(a_list, b_list)]) * 1000.0)


# --------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    args = parse_args(argv)
    if not args.data.is_dir() or not (args.data / "bvh" / "bandai").is_dir():
        print(f"{args.data}: shared data not found: skipping the diffusion example (it trains on those motions)")
        return 0
    import torch

    from physproj.diffusion.codecs import HumanML3DCodec, MotionTensorProjector
    from tiny_mdm import clip_features, feature_stats, load_clips, window_features, window_positions
    from physproj.units import to_z_up

    torch.set_num_threads(args.threads)
    wall0 = time.time()
    lines: list[str] = []

    def log(msg):
        print(msg, flush=True)
        lines.append(msg)

    # ---- data
    t0 = time.time()
    clips, notes = load_clips(args.data, WINDOW, sources=args.source_names)
    train = [c for c in clips if not c.held_out]
    held = [c for c in clips if c.held_out]
    feats = clip_features(train)
    mean, std = feature_stats(feats)
    ae_windows = np.stack([(w - mean) / std for w in window_features(train, WINDOW, 32)])
    real_train_pos = [to_z_up(p, "y") for p in window_positions(train, WINDOW, 32)]
    real_held_pos = [to_z_up(p, "y") for p in window_positions(held, WINDOW, 16)]
    n_frames = sum(len(c.positions) for c in train)
    log(f"data: {len(train)} training clips ({n_frames} frames, x2 mirrored), {len(held)} held out "
        f"({len(real_held_pos)} windows); {time.time() - t0:.0f} s")
    for k, v in notes.items():
        log(f"  {k}: {v}")

    # ---- models (cached)
    key_src = json.dumps({"files": sorted(c.source + "/" + c.name for c in clips), "window": WINDOW, "steps": args.train_steps,
                          "ae": args.ae_steps, "seed": args.seed, "v": 2}, sort_keys=True)
    key = hashlib.sha256(key_src.encode()).hexdigest()[:16]
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"tiny_mdm_{key}.pt"
    from tiny_mdm import Denoiser, MotionEncoder

    if path.is_file() and not args.retrain:
        ck = torch.load(path, weights_only=False)
        model = Denoiser(window=WINDOW)
        model.load_state_dict(ck["denoiser"])
        encoder = MotionEncoder()
        encoder.load_state_dict(ck["encoder"])
        train_info, ae_info = ck["train_info"], ck["ae_info"]
        log(f"models: cached {path}")
    else:
        log(f"training the denoiser ({args.train_steps} steps) ...")
        model, train_info = train_denoiser(args, feats, mean, std, log)
        log("training the FID autoencoder ...")
        encoder, ae_info = train_autoencoder(args, ae_windows, log)
        torch.save({"denoiser": model.state_dict(), "encoder": encoder.state_dict(), "train_info": train_info, "ae_info": ae_info}, path)
        log(f"models: trained and cached in {path}")
    model.eval()
    encoder.eval()
    n_params = sum(p.numel() for p in model.parameters())

    # ---- the projector
    project, project_name = resolve_project()
    if args.stand_in == "floor-snap":
        motion_projector = floor_snap
        proj_label = "floor-snap stand-in (kinematic, NOT physics)"
    elif project is not None:
        import dataclasses

        from physproj.trackers import QPGains

        if args.qp_gains is None:  # the generated-motion preset
            gains = QPGains.generated()
        else:
            gains = QPGains(**{k: float(v) for k, v in (g.split("=", 1) for g in args.qp_gains)})
        motion_projector = PhysicsProjector(project, args.method, args.seed, gains, args.smooth, args.max_resets)
        changed = {f.name: getattr(gains, f.name) for f in dataclasses.fields(gains) if getattr(gains, f.name) != getattr(QPGains(), f.name)}
        extra = f", gains=QPGains({', '.join(f'{k}={v:g}' for k, v in changed.items())})" if changed else ""
        extra += f", smooth_hz={args.smooth:g}" if args.smooth else ""
        extra += f", max_resets={args.max_resets}" if args.max_resets else ""
        extra += f", ground={motion_projector.kwargs['ground']!r}" if "ground" in motion_projector.kwargs else ""
        proj_label = f"{project_name}(method={args.method or 'default'}, seed={args.seed}{extra})"
    else:
        motion_projector = None
        proj_label = "pending: physproj.project is not available yet"
    log(f"projector: {proj_label}")

    # ---- sampling
    codec = HumanML3DCodec(mean, std, layout="frames")
    gen = torch.Generator().manual_seed(args.seed + 2)
    x_T = torch.randn((args.num_samples, WINDOW, 263), generator=gen)
    P = args.projected_samples
    rows: dict[str, dict] = {}

    t0 = time.time()
    x_plain = sample(model, x_T)
    t_plain = time.time() - t0
    decoded = codec.decode(x_plain)
    plain = [m.positions for m in decoded]
    log(f"sampled {args.num_samples} clips without projection in {t_plain:.1f} s")
    if args.save_samples is not None:
        from physproj.io import save

        args.save_samples.mkdir(parents=True, exist_ok=True)
        for k, m in enumerate(decoded[:P]):
            save([m], args.save_samples / f"sample_{k:03d}.npz")
        log(f"wrote the first {P} unprojected samples to {args.save_samples}")

    results = {}
    failed = {}
    if motion_projector is not None:
        counts = getattr(motion_projector, "counts", lambda: (0, 0))
        c0 = counts()
        t0 = time.time()
        post = [m.positions for m in motion_projector(codec.decode(x_plain[:P]))]
        c1 = counts()
        post_ok = motion_projector.tracked[-P:] if isinstance(motion_projector, PhysicsProjector) else []
        failed["post"] = f"{c1[1] - c0[1]}/{c1[0] - c0[0]}" if isinstance(motion_projector, PhysicsProjector) else None
        t_post = time.time() - t0 + t_plain * P / args.num_samples
        log(f"post-hoc projection of {P} clips: {time.time() - t0:.1f} s")
        proj = MotionTensorProjector(codec, motion_projector)
        t0 = time.time()
        x_pd = sample(model, x_T[:P], proj, log)
        t_pd = time.time() - t0
        c2 = counts()
        failed["pd"] = f"{c2[1] - c1[1]}/{c2[0] - c1[0]}" if isinstance(motion_projector, PhysicsProjector) else None
        pd = [m.positions for m in codec.decode(x_pd)]
        log(f"PhysDiff sampling of {P} clips: {t_pd:.1f} s")
        results = {"post": (post, t_post), "pd": (pd, t_pd)}

    # ---- metrics
    rng = np.random.default_rng(args.seed + 3)
    e_held = embed(encoder, real_held_pos, mean, std)
    sub = rng.permutation(len(real_train_pos))[: max(args.num_samples, 256)]
    e_train = embed(encoder, [real_train_pos[i] for i in sub], mean, std)
    e_plain = embed(encoder, plain, mean, std)

    def row(name, pos, emb, seconds, n_fid, dev=None, fails=None):
        r = {"n": len(pos), **physical(pos), "failed": fails}
        r["deviation_mm"] = dev
        r["fid"] = fid(emb[:n_fid], e_held) if n_fid else None  # None: too few clips for a distance
        r["n_fid"] = n_fid
        r["diversity"] = diversity(emb, rng)
        r["s_per_clip"] = seconds / len(pos) if seconds is not None else None
        rows[name] = r

    row("real held-out windows (reference)", real_held_pos, e_held, None, len(e_held))
    rows["real held-out windows (reference)"]["fid"] = None
    row("real training windows (reference FID)", [real_train_pos[i] for i in sub], e_train, None, len(e_train))
    row("no projection", plain, e_plain, t_plain, len(e_plain))
    if P < args.num_samples:
        row(f"no projection (first {P}, same noise as below)", plain[:P], e_plain[:P], t_plain * P / args.num_samples, P)
    if results:
        post, t_post = results["post"]
        pd, t_pd = results["pd"]
        row("post-hoc projection", post, embed(encoder, post, mean, std), t_post, P, mpjpe_mm(post, plain[:P]), failed["post"])
        ok_idx = [k for k, good in enumerate(post_ok) if good]
        if ok_idx:  # where the humanoid tracked the clip: what the projection itself changed
            sub_plain, sub_post = [plain[k] for k in ok_idx], [post[k] for k in ok_idx]
            n_ok = len(ok_idx)
            # a handful of clips: no distribution distance (n_fid None)
            row(f"no projection, the {n_ok} clips tracked post hoc", sub_plain, e_plain[ok_idx], None, None)
            row(f"post-hoc projection, the {n_ok} tracked clips", sub_post, embed(encoder, sub_post, mean, std), None, None,
                mpjpe_mm(sub_post, sub_plain), "0/" + str(n_ok))
        row(f"PhysDiff: {PHYSDIFF_END} projections at the end of {DDIM_STEPS} DDIM steps", pd, embed(encoder, pd, mean, std), t_pd, P, mpjpe_mm(pd, plain[:P]), failed["pd"])
    else:
        rows["post-hoc projection"] = None
        rows[f"PhysDiff: {PHYSDIFF_END} projections at the end of {DDIM_STEPS} DDIM steps"] = None

    table = format_markdown(rows)
    print()
    print(table)
    info = {
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "machine": _machine(args.threads),
        "model": f"transformer denoiser, {n_params / 1e6:.2f} M parameters, x0 prediction, {train_info['steps']} steps "
        f"in {train_info['seconds'] / 60:.1f} min (final loss {train_info['final_loss']:.3f}); FID autoencoder {ae_info['steps']} steps",
        "projector": proj_label,
        "wall": f"{(time.time() - wall0) / 60:.1f} min for this run; weights {str(path).replace(str(Path.home()), '~', 1)}",
        "code": _git_version(),
        "warning": "",
    }
    if isinstance(motion_projector, PhysicsProjector):
        calls, fails = motion_projector.counts()
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(motion_projector.reasons.items()))
        info["projector"] += (f"; {calls} projections, {fails} failed and kept the unprojected clip"
                              f"{' (' + reasons + ')' if reasons else ''}; {motion_projector.seconds:.0f} s in project()")
        if args.max_resets:
            used = len(motion_projector.continuous)
            info["projector"] += (f"; {motion_projector.reset_clips} of the {used} projections used needed resets "
                                  f"({motion_projector.resets} in all: physical only between them), mean fraction of frames "
                                  f"before the first reset {np.mean(motion_projector.continuous) if used else float('nan'):.2f}")
        if calls and fails > 0.1 * calls:
            info["warning"] = (f"\n**{fails} of {calls} projections failed** (the humanoid did not track the clip to the end); "
                               "a failed projection keeps the unprojected clip, so the projected rows mostly repeat the "
                               "unprojected ones and are not yet a measure of physics projection.\n")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(render_report(table, info, notes, args, len(train), len(held), len(real_held_pos)))
        print(f"\nwrote {args.out}")
    return 0


def _fmt(v, digits=3):
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{float(v):.{digits}f}"


def format_markdown(rows):
    cols = [
        ("n", "clips", 0), ("penetrate", "penetrate [mm]", 2), ("float", "float [mm]", 2), ("skate", "skate [mm]", 2),
        ("phys_err", "phys_err [mm]", 2), ("skate_ratio", "skate_ratio", 3), ("deviation_mm", "deviation [mm]", 1),
        ("fid", "FID (n)", 3), ("diversity", "diversity", 3), ("s_per_clip", "sampling [s/clip]", 3),
        ("failed", "failed projections", 0),
    ]
    out = ["| method | " + " | ".join(c[1] for c in cols) + " |", "|---|" + "---:|" * len(cols)]
    for name, r in rows.items():
        if r is None:
            out.append(f"| {name} | " + " | ".join(["pending"] * len(cols)) + " |")
            continue
        cells = []
        for k, _, d in cols:
            v = r.get(k)
            cell = str(v) if k in ("n", "failed") and v is not None else _fmt(v, d)
            if k == "fid" and v is not None:
                cell += f" ({r['n_fid']})"
            cells.append(cell)
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def _git_version():
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (" (working tree modified)" if dirty else "")


def _machine(threads):
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    import torch

    return f"CPU: {cpu}, {os.cpu_count()} cores ({threads} torch threads), torch {torch.__version__}, {platform.system()} {platform.release()}"


def render_report(table, info, notes, args, n_train, n_held, n_held_windows):
    notes_md = "\n".join(f"- {k}: {v}" for k, v in notes.items())
    if "mdm-rhythmic" in args.source_names:
        sources_md = ("The rhythmic clips are outputs of another diffusion model (they skate, float and penetrate): a model\n"
                      "trained on them learns those artifacts, and they count among the held-out \"real\" windows. ")
    else:
        sources_md = (f"Sources: `--sources {args.sources}` (the 44 MDM rhythmic clips, another diffusion model's outputs that\n"
                      "skate, float and penetrate, are not used: the prior and the held-out real windows are mocap). ")
    return f"""# Physics projection inside a diffusion sampler (PhysDiff-style)

Generated by `python examples/diffusion_physdiff.py` on {info['date']}.

- Machine: {info['machine']}
- Model: {info['model']}
- Projector: {info['projector']}
- Run: {info['wall']}
- Code: physproj at commit {info['code']}
{info['warning']}
{table}

How to read it:

- Samples are unconditional 64-frame (3.2 s) clips of HumanML3D 263 features, DDIM with 50 steps
  (diffusers `DDIMScheduler`, `clip_sample=False`, eta = 0). All three methods start from the same
  noise: "post-hoc" projects the unprojected sample once at the end; "PhysDiff" projects the x0
  prediction at the last {PHYSDIFF_END} of the {DDIM_STEPS} steps (`ProjectionSchedule.end({PHYSDIFF_END}, ...)`),
  the schedule PhysDiff found best, via `PhysicsGuidedScheduler` + `MotionTensorProjector`.
- penetrate / float / skate / phys_err (mm) and skate_ratio: `physproj.metrics.pooled_joint_metrics`
  (PhysDiff/CLoSD and GMD formulas) on the decoded joints, 20 fps, feet = HumanML3D joints 10, 11.
- deviation: MPJPE (mm) to the unprojected sample from the same noise.
- "the N clips tracked post hoc": the unprojected samples the humanoid tracked to the end, and their
  projections: what the physics changed where it worked (a failed projection keeps its input, so
  the full rows dilute it). Their deviation includes where the tracker re-planned (a humanoid that
  drifted has the rest of its reference moved to where it stands), hence global offsets.
- FID (n): Frechet distance between Gaussian fits of a 32-d embedding (a 1-D conv autoencoder trained
  here on the training windows) of n clips and of the {n_held_windows} held-out real windows (every 5th
  clip of each source held out: {n_held} clips; windows of 64 frames, stride 16, not mirrored). All
  clips go through the same path: joint positions -> HumanML3D feature extraction of the window ->
  encoder. "real training windows" is the floor a perfect model would reach at that n. FID from
  fewer clips is biased upwards: compare rows with the same n.
- diversity: mean embedding distance of 300 random pairs of clips (HumanML3D's protocol).
- sampling: wall seconds per clip on this CPU (batch sampling; projection included).

Training data ({n_train} training clips + mirror images, random 64-frame crops):

{notes_md}

{sources_md}The BVH clips are mocap mapped by joint name onto the 22 joints (no retargeting). Normalisation: the
training features' own mean and per-group std (HumanML3D's pooling), not t2m_mean/std, which put
these clips' heading and contact channels hundreds of standard deviations from the mean.
"""


if __name__ == "__main__":
    sys.exit(main())
