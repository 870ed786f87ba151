"""Sampler-side codecs: 263 features / joint tensors <-> Motions, and projection inside the samplers."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from physproj.diffusion import PhysicsGuidedScheduler, ProjectionSchedule, ddim_step, predict_x0  # noqa: E402
from physproj.diffusion.codecs import (  # noqa: E402
    HumanML3DCodec,
    JointPositionCodec,
    MotionTensorProjector,
    resolve_lengths,
)
from physproj.diffusion.mdm import mdm_denoised_fn  # noqa: E402
from physproj.io.hml263 import decode_263, encode_263  # noqa: E402
from physproj.skeletons import hml22_skeleton  # noqa: E402
from physproj.units import from_z_up  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RHYTHMIC = DATA / "mdm" / "rhythmic"
LENGTHS = [196, 150, 120]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(scope="module")
def real():
    """(3, 196, 263) de-normalised MDM outputs (a skating dance, another dance, a near-static clip)
    and the t2m statistics."""
    files = sorted(RHYTHMIC.glob("*.npy")) if RHYTHMIC.is_dir() else []
    mean_p, std_p = DATA / "humanml3d" / "t2m_mean.npy", DATA / "humanml3d" / "t2m_std.npy"
    if len(files) < 3 or not mean_p.is_file() or not std_p.is_file():
        pytest.skip(f"{RHYTHMIC} not found: shared data absent")
    feats = np.stack([np.load(files[i]).astype(np.float64) for i in (0, 5, -1)])
    return feats, np.load(mean_p), np.load(std_p)


def _tensor(feats, mean, std, layout, dtype):
    x = torch.from_numpy((feats - mean) / std).to(dtype)
    return x.permute(0, 2, 1)[:, :, None].contiguous() if layout == "mdm" else x


def _frames(x, layout):
    """(B, T, 263) view of either layout."""
    return x[:, :, 0].permute(0, 2, 1) if layout == "mdm" else x


def _floor_snap(motions):
    """A kinematic stand-in projection: every frame lifted/lowered so its lowest joint is on z = 0."""
    up = np.array([0.0, 0.0, 1.0])
    return [m.replace(positions=m.positions - m.positions[:, :, 2].min(axis=1)[:, None, None] * up) for m in motions]


def _start_at_origin(p):
    """Z-up positions moved horizontally so the pelvis starts at x = y = 0 (the decoder's anchor)."""
    return p - np.array([p[0, 0, 0], p[0, 0, 1], 0.0])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("layout", ["mdm", "frames"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_round_trip_on_real_features(real, layout, dtype, device):
    feats, mean, std = real
    codec = HumanML3DCodec(mean, std, layout)
    x = _tensor(feats, mean, std, layout, dtype).to(device)
    motions = codec.decode(x, LENGTHS)
    assert [m.num_frames for m in motions] == LENGTHS and all(m.fps == 20.0 for m in motions)
    # Decoding agrees with HumanML3D's recover_from_ric (physproj.io.hml263), turned Z-up.
    ref = decode_263(_frames(x, layout)[1, :150].double().cpu().numpy() * std + mean)
    assert np.allclose(from_z_up(motions[1].positions, "y"), ref, atol=1e-9)
    # Unchanged motions give the tensor back bit for bit ...
    y = codec.encode(motions, like=x, lengths=LENGTHS)
    assert y.dtype == dtype and y.device == x.device and y.shape == x.shape
    assert torch.equal(y, x)
    # ... and so do motions moved horizontally (every channel is translation invariant): this goes
    # through the full re-encoding, E(p') - E(p), in normalised units.
    moved = [m.replace(positions=m.positions + np.array([0.31, -0.17, 0.0])) for m in motions]
    y = codec.encode(moved, like=x, lengths=LENGTHS)
    assert (y - x).abs().max().item() < 1e-4


def test_heading_encoder_inverts_the_decoder(real):
    # The decoder-read channels [1:67] re-encoded from the decoded positions in the sample's own
    # heading reproduce the model's values (all but the last row's root step, which decoding never
    # reads): the codec's update really is relative to the sample's representation.
    from physproj.diffusion.codecs import _headed_channels

    feats, mean, std = real
    for f in feats:
        half = np.concatenate([[0.0], np.cumsum(f[:-1, 0])])
        e = _headed_channels(decode_263(f), half)
        err = np.abs((e[:, 3:67] - f[:, 3:67]) / std[3:67]).max()
        err_step = np.abs((e[:-1, 1:3] - f[:-1, 1:3]) / std[1:3]).max()
        assert err < 1e-4 and err_step < 1e-4
        # whereas HumanML3D's full extraction re-estimates the heading and moves far from it
        full = (encode_263(decode_263(f)) - f) / std
        assert np.abs(full[1:-1, :67]).max() > 1.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_projected_features_decode_to_projected_positions(real, dtype):
    feats, mean, std = real
    codec = HumanML3DCodec(mean, std, "mdm")
    x = _tensor(feats, mean, std, "mdm", dtype)
    motions = codec.decode(x, LENGTHS)
    target = _floor_snap(motions)
    # the dances float and penetrate: the stand-in projection moves them by centimetres
    assert max(np.abs(a.positions - b.positions).max() for a, b in zip(motions, target)) > 0.02
    y = codec.encode(target, like=x, lengths=LENGTHS)
    back = codec.decode(y, LENGTHS)
    tol = 1e-5 if dtype == torch.float32 else 1e-9
    for a, b in zip(target, back):
        assert np.abs(b.positions - _start_at_origin(a.positions)).max() < tol
        assert np.abs(b.positions[:, :, 2].min(axis=1)).max() < tol  # on the floor every frame
    # the heading channel is the model's, untouched
    assert torch.equal(y[:, 0], x[:, 0])
    # frames past each length pass through untouched
    for b, n in enumerate(LENGTHS):
        assert torch.equal(y[b, ..., n:], x[b, ..., n:])
    assert not torch.equal(y[2, ..., :120], x[2, ..., :120])


def test_full_encoding_without_reference(real):
    feats, mean, std = real
    codec = HumanML3DCodec(mean, std, "frames")
    x = _tensor(feats, mean, std, "frames", torch.float64)
    motions = _floor_snap(codec.decode(x, LENGTHS))
    y = codec.encode(motions, num_frames=196, dtype=torch.float64)
    assert y.shape == (3, 196, 263) and torch.all(y[2, 120:] == 0)
    for m, d in zip(motions, codec.decode(y, LENGTHS)):
        assert np.abs(d.positions - _start_at_origin(m.positions)).max() < 1e-9


def test_lengths_from_masks_and_errors():
    assert resolve_lengths(None, 2, 5).tolist() == [5, 5]
    mask = torch.zeros(2, 1, 1, 5, dtype=torch.bool)
    mask[0, ..., :3] = True
    mask[1] = True
    assert resolve_lengths(mask, 2, 5).tolist() == [3, 5]
    assert resolve_lengths(torch.tensor([2, 4]), 2, 5).tolist() == [2, 4]
    bad = mask.clone()
    bad[0, ..., 4] = True
    with pytest.raises(Exception, match="prefix"):
        resolve_lengths(bad, 2, 5)
    with pytest.raises(Exception, match="1..5"):
        resolve_lengths([0, 5], 2, 5)
    with pytest.raises(Exception, match="needs tensors shaped"):
        HumanML3DCodec(layout="mdm").decode(torch.zeros(2, 263, 5))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_joint_codec(dtype):
    rng = np.random.default_rng(0)
    rest = from_z_up(hml22_skeleton().rest_positions(), "y")
    pos = rest[None, None] + 0.02 * rng.standard_normal((2, 30, 22, 3))
    x = torch.from_numpy(pos).to(dtype)
    codec = JointPositionCodec()
    ms = codec.decode(x, [30, 20])
    assert ms[1].num_frames == 20
    # Z-up: HumanML3D's height y is physproj's z
    assert np.allclose(ms[0].positions[..., 2], x[0, ..., 1].double().numpy())
    assert torch.equal(codec.encode(ms, like=x, lengths=[30, 20]), x)
    y = codec.encode(_floor_snap(ms), like=x, lengths=[30, 20])
    assert y.dtype == dtype and torch.equal(y[1, 20:], x[1, 20:])
    assert torch.allclose(y[..., 1].amin(dim=-1)[0], torch.zeros(30, dtype=dtype), atol=1e-6)
    mdm = JointPositionCodec("mdm")
    xm = x.permute(0, 2, 3, 1).contiguous()  # (B, 22, 3, T)
    assert np.allclose(mdm.decode(xm)[0].positions, codec.decode(x)[0].positions)


# ------------------------------------------------------------------------ inside the samplers
def _synthetic_batch(B=3, T=40):
    """Normalised features of a swaying standing pose (no shared data needed), and lengths."""
    rest = from_z_up(hml22_skeleton().rest_positions(), "y")
    t = np.arange(T) / 20.0
    feats = []
    for b in range(B):
        p = np.repeat(rest[None], T, axis=0)
        p[:, :, 0] += 0.05 * np.sin(2 * np.pi * (0.5 + 0.2 * b) * t)[:, None]
        p[:, :, 1] += 0.03 * (b - 1)  # one floats, one penetrates
        feats.append(encode_263(p))
    feats = np.stack(feats)
    mean, std = feats.reshape(-1, 263).mean(0), feats.reshape(-1, 263).std(0) + 0.01
    return (feats - mean) / std, mean, std, [T, T - 10, T - 15]


class _Recorder:
    def __init__(self, inner):
        self.inner, self.batches = inner, []

    def __call__(self, motions):
        self.batches.append([m.num_frames for m in motions])
        return self.inner(motions)


def _denoiser(target):
    # A deterministic stand-in model that predicts x0 = a blend of the clean target and x_t.
    return lambda x, t: target + 0.05 * x


def test_projector_called_once_per_scheduled_step_with_the_batch():
    xn, mean, std, lengths = _synthetic_batch()
    target = torch.from_numpy(xn).permute(0, 2, 1)[:, :, None].float()
    codec = HumanML3DCodec(mean, std, "mdm")
    rec = _Recorder(_floor_snap)
    proj = MotionTensorProjector(codec, rec, lengths)
    base = diffusers.DDIMScheduler(num_train_timesteps=1000, clip_sample=False, prediction_type="sample")
    base.set_timesteps(10)
    sched = PhysicsGuidedScheduler(base, proj, ProjectionSchedule.end(3, base.timesteps))
    model = _denoiser(target)
    x = torch.randn(target.shape, generator=torch.Generator().manual_seed(0))
    for t in sched.timesteps:
        x = sched.step(model(x, t), t, x).prev_sample
    assert rec.batches == [lengths] * 3  # one call per scheduled step, all samples at once
    assert proj.calls == [int(t) for t in base.timesteps[-3:]]
    assert all(d > 0 for d in proj.deviation_mm)
    # The last step goes to alpha = 1, so the sample is the projected x0: on the floor.
    for m in codec.decode(x, lengths):
        assert np.abs(m.positions[:, :, 2].min(axis=1)).max() < 1e-5


def test_mdm_denoised_fn_in_a_guided_diffusion_loop():
    xn, mean, std, lengths = _synthetic_batch()
    target = torch.from_numpy(xn).permute(0, 2, 1)[:, :, None].double()
    mask = torch.arange(target.shape[-1])[None, None, None] < torch.tensor(lengths)[:, None, None, None]
    rec = _Recorder(_floor_snap)
    fn = mdm_denoised_fn(rec, num_steps=50, mean=mean, std=std, lengths=mask)
    sched = diffusers.DDIMScheduler(num_train_timesteps=1000, clip_sample=False)
    sched.set_timesteps(50)
    ac = sched.alphas_cumprod.double()
    ts = [int(t) for t in sched.timesteps]
    model = _denoiser(target)
    x = torch.randn(target.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    x0s = []
    for i, t in enumerate(ts):  # guided-diffusion's DDIM loop: denoised_fn on every x0 prediction
        x0 = fn(predict_x0(model(x, t), x, ac[t], "sample"))
        x0s.append(x0)
        x = ddim_step(x, x0, ac[t], ac[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0, dtype=torch.float64))
    assert fn.projected_steps == [46, 47, 48, 49]
    assert rec.batches == [lengths] * 4
    assert x.dtype == torch.float64 and x.shape == target.shape
    codec = HumanML3DCodec(mean, std, "mdm")
    for m in codec.decode(x0s[-1], lengths):
        assert np.abs(m.positions[:, :, 2].min(axis=1)).max() < 1e-9


def test_project_each_uses_the_generated_motion_gains():
    """``project_each`` is made for a sampler's output: the QP methods get
    ``QPGains.generated()`` unless ``gains=`` is given, and every method generated motion's root
    foot lock unless ``ground=`` is (the same motion as project() with those options, and not the
    one with the mocap defaults: the preset changes the result)."""
    import physproj
    from physproj.diffusion.codecs import project_each
    from physproj.procedural import generate
    from physproj.trackers import QPGains

    m = generate("walk", duration=1.0).motion
    got = project_each(method="qp")([m])[0].positions
    want = physproj.project(m, method="qp", metrics=False, gains=QPGains.generated(), ground="root").motion.positions
    mocap = physproj.project(m, method="qp", metrics=False).motion.positions
    np.testing.assert_array_equal(got, want)
    assert np.abs(got - mocap).max() > 1e-3
    explicit = project_each(method="qp", gains=QPGains(), ground=True)([m])[0].positions
    np.testing.assert_array_equal(explicit, mocap)
    root = project_each(method="qp", gains=QPGains())([m])[0].positions  # the gains alone: still the root lock
    np.testing.assert_array_equal(root, physproj.project(m, method="qp", metrics=False, ground="root").motion.positions)


def test_project_each_passes_max_resets_and_covers_every_frame():
    """With ``max_resets`` (a reset-on-fall fail-safe) a projection that falls still returns every
    frame: the humanoid is put back on the clip and goes on; without it the fall truncates the
    motion (MotionTensorProjector then keeps the sample's frames past it unprojected)."""
    from physproj.diffusion.codecs import project_each
    from physproj.procedural import Artifacts, generate
    from physproj.trackers import FailureCriteria

    m = generate("walk", duration=1.5, artifacts=Artifacts(skate=0.3, float=0.04), seed=1).motion
    strict = FailureCriteria(min_height_ratio=0.99, min_fall_drop=0.0)  # a 1 % dip of the root is a fall
    short = project_each(method="qp", criteria=strict)([m])[0]
    full = project_each(method="qp", criteria=strict, max_resets=10)([m])[0]  # 9 resets
    assert short.num_frames < m.num_frames
    assert full.num_frames == m.num_frames
    np.testing.assert_array_equal(full.positions[: short.num_frames // 2], short.positions[: short.num_frames // 2])
