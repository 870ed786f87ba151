"""Many clips in one Warp run: ``physproj.project_batch`` and ``physproj clean --backend warp``.

On Warp's CPU device (``PHYSPROJ_WARP_TEST_DEVICE`` for a GPU). A batch holds clips with their own
humanoids, grounding and contact bodies; each result is what ``project`` gives for the clip alone,
up to float32 round-off that the number of worlds changes (MuJoCo Warp's pooled contacts), so the
comparison with single-clip runs is on body positions within a tolerance, and two batch runs are
compared bit for bit.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

wp = pytest.importorskip("warp")
pytest.importorskip("mujoco_warp")

import physproj  # noqa: E402
import physproj.warp as pw  # noqa: E402
from physproj.io import save  # noqa: E402
from physproj.procedural import generate  # noqa: E402

DEV = os.environ.get("PHYSPROJ_WARP_TEST_DEVICE", "cpu")


@pytest.fixture(scope="module")
def clips():
    return [generate("walk", duration=0.6).motion, generate("stand", duration=0.4, height=1.6).motion]


@pytest.fixture
def runs(monkeypatch):
    """Count the Warp runs and their worlds (the real track_batch_warp runs underneath)."""
    calls: list[int] = []
    real = pw.track_batch_warp

    def counted(models, references, **kw):
        calls.append(len(models))
        return real(models, references, **kw)

    monkeypatch.setattr(pw, "track_batch_warp", counted)
    return calls


def test_project_batch_tracks_all_clips_in_one_run(clips, runs):
    got = physproj.project_batch(clips, method="qp", backend="warp", device=DEV)
    assert runs == [2]  # one run, one world per clip
    again = physproj.project_batch(clips, method="qp", backend="warp", device=DEV)
    alone = [physproj.project(m, method="qp", backend="warp", device=DEV) for m in clips]
    assert runs == [2, 2, 1, 1]
    for m, r, r2, a in zip(clips, got, again, alone):
        assert r.success and a.success and r.residual_force_max == 0.0
        assert r.frames == m.num_frames and r.motion.num_frames == m.num_frames
        assert r.motion.skeleton.key() == m.skeleton.key()
        assert r.after and r.after["unexplained_force"] < 0.05  # the independent check ran on the output
        if not wp.get_device(DEV).is_cuda:
            np.testing.assert_array_equal(r.qpos, r2.qpos)  # deterministic on the CPU device
        e = np.linalg.norm(r.motion.positions - a.motion.positions, axis=-1)
        assert e.mean() < 0.02, e.mean()  # the clip alone: same preparation and tracker
    assert got[0].motion.num_frames != got[1].motion.num_frames  # clips of their own lengths and bodies


def test_project_batch_host_work_in_processes_gives_the_same_results(clips):
    """``workers=2``: retargeting, grounding, gains and the metrics in two processes; the same
    results as in this process (bit for bit on Warp's CPU device)."""
    one = physproj.project_batch(clips, method="qp", backend="warp", device=DEV)
    two = physproj.project_batch(clips, method="qp", backend="warp", device=DEV, workers=2)
    for a, b in zip(one, two):
        assert a.success == b.success and a.frames_tracked == b.frames_tracked
        assert a.after.keys() == b.after.keys()
        if not wp.get_device(DEV).is_cuda:
            np.testing.assert_array_equal(a.qpos, b.qpos)
            assert a.after == b.after
            assert a.deviation_mm == b.deviation_mm


def test_project_batch_checks_the_method(clips):
    with pytest.raises(physproj.UsageError, match="the warp backend runs methods: auto, qp, pd, pd\\+residual; got 'mpc'"):
        physproj.project_batch(clips, method="mpc", backend="warp", device=DEV)


def test_clean_batches_files_on_the_warp_backend(tmp_path, clips, runs):
    """Two files through ``physproj clean --backend warp``: one Warp run for both by default, one
    per clip with ``--batch 1``; the same outputs and report fields either way."""
    from physproj.cli import main

    src = tmp_path / "in"
    src.mkdir()
    for name, m in zip(("walk", "stand"), clips):
        save([m], src / f"{name}.npz", "npz")
    if wp.get_device(DEV).is_cuda:
        pytest.skip("the CLI picks Warp's default device; this test pins the CPU device")
    reports = {}
    for batch in ("256", "1"):
        out = tmp_path / f"out{batch}"
        rc = main(["clean", str(src), "-o", str(out), "--backend", "warp", "--method", "qp", "--batch", batch,
                   "--report", str(tmp_path / f"r{batch}.json")])
        assert rc == 0
        assert sorted(p.name for p in out.glob("*.npz")) == ["stand.npz", "walk.npz"]
        reports[batch] = json.loads((tmp_path / f"r{batch}.json").read_text())["clips"]
    assert runs == [2, 1, 1]
    for a, b in zip(reports["256"], reports["1"]):
        assert a["input"] == b["input"] and a["success"] and b["success"]
        assert a["residual_force_max"] == 0.0 and a["frames"] == b["frames"]
        assert abs(a["deviation_mm"] - b["deviation_mm"]) < 20.0


def test_a_file_that_cannot_be_projected_fails_alone(tmp_path, clips, runs):
    """A clip whose humanoid cannot be built (a 3-joint chain: no feet) in a folder with a good
    one: the batch is redone file by file, the good file is written, the bad one reported, exit 3."""
    from physproj.cli import main
    from physproj.motion import Motion, Skeleton

    if wp.get_device(DEV).is_cuda:
        pytest.skip("the CLI picks Warp's default device; this test pins the CPU device")
    src = tmp_path / "in"
    src.mkdir()
    save([clips[0]], src / "a_walk.npz", "npz")
    sk = Skeleton(("root", "a", "b"), np.array([-1, 0, 1]), np.array([[0, 0, 1.0], [0, 0, 0.3], [0, 0, 0.3]]))
    pos = np.tile(np.array([[0, 0, 1.0], [0, 0, 1.3], [0, 0, 1.6]]), (12, 1, 1)) + np.random.default_rng(0).normal(0, 0.01, (12, 3, 3))
    save([Motion.from_positions(sk, 30.0, pos)], src / "b_odd.npz", "npz")
    out = tmp_path / "out"
    rc = main(["clean", str(src), "-o", str(out), "--backend", "warp", "--method", "qp", "--report", str(tmp_path / "r.json")])
    assert rc == 3
    assert [p.name for p in out.glob("*.npz")] == ["a_walk.npz"]
    recs = {r["input"].split("/")[-1]: r for r in json.loads((tmp_path / "r.json").read_text())["clips"]}
    assert recs["a_walk.npz"]["success"] and recs["b_odd.npz"]["status"] == "failed"
    assert "no contact bodies found" in recs["b_odd.npz"]["error"]
    assert runs == [1]  # the walk alone (the odd clip failed before any run)


def test_clean_refuses_a_batch_below_one(tmp_path, clips, capsys):
    from physproj.cli import main

    f = tmp_path / "walk.npz"
    save([clips[0]], f, "npz")
    assert main(["clean", str(f), "-o", str(tmp_path / "o.npz"), "--backend", "warp", "--batch", "0"]) == 2
    assert "--batch must be at least 1, got 0" in capsys.readouterr().err


def test_clean_on_the_warp_backend_keeps_warps_log_out_of_the_output(tmp_path, clips):
    """``physproj clean --backend warp`` in a fresh process: Warp's start-up banner and its line per
    module loaded (Warp prints them to stdout, where the CLI lists the files it wrote) are not
    printed; stdout is the written file's path alone."""
    import subprocess
    import sys

    f = tmp_path / "walk.npz"
    save([clips[0]], f, "npz")
    p = subprocess.run([sys.executable, "-m", "physproj", "clean", str(f), "-o", str(tmp_path / "o.npz"), "--backend", "warp", "--method", "pd+residual"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / "o.npz").is_file()
    for stream in (p.stdout, p.stderr):
        assert "load on device" not in stream and "initialized:" not in stream, stream[:2000]
    assert p.stdout.splitlines() == [str(tmp_path / "o.npz")], p.stdout[:2000]


def test_clean_deterministic_reaches_mujoco_warp(tmp_path, clips, monkeypatch, capsys):
    """``--deterministic`` (``--backend warp``) reaches track_batch_warp, whose result records the
    mode; on Warp's CPU device each mode reproduces its output to the bit, and the two agree to
    round-off at the start (the mode's dense Jacobian sums in another order; a walk's contacts then
    amplify it, docs/warp.md). With the mujoco backend the flag is refused: one line, exit 2,
    nothing written."""
    from physproj.cli import main

    seen: list[bool] = []
    real = pw.track_batch_warp

    def recorded(models, references, **kw):
        out = real(models, references, **kw)
        seen.extend(r.info["deterministic"] for r in out)
        return out

    monkeypatch.setattr(pw, "track_batch_warp", recorded)
    f = tmp_path / "walk.npz"
    save([clips[0]], f, "npz")
    a, b, c = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.npz"
    assert main(["clean", str(f), "-o", str(a), "--backend", "warp", "--method", "qp"]) == 0
    assert main(["clean", str(f), "-o", str(b), "--backend", "warp", "--method", "qp", "--deterministic"]) == 0
    assert main(["clean", str(f), "-o", str(c), "--backend", "warp", "--method", "qp", "--deterministic"]) == 0
    assert seen == [False, True, True]
    np.testing.assert_array_equal(np.load(b)["qpos"], np.load(c)["qpos"])
    qa, qb = np.load(a)["qpos"], np.load(b)["qpos"]
    assert qa.shape == qb.shape
    np.testing.assert_array_equal(qa[0], qb[0])
    assert 0 < np.abs(qa[1:3] - qb[1:3]).max() < 1e-6
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    assert main(["clean", str(f), "-o", str(bad), "--deterministic"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--deterministic is for --backend warp" in err[0] and not bad.exists()
