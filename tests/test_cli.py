"""The physproj command line: exit codes, output path rules, reports."""

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from physproj.cli import main
from physproj.io import load, save
from physproj.procedural import Artifacts, generate


@pytest.fixture(scope="module")
def walk_npz(tmp_path_factory):
    d = tmp_path_factory.mktemp("in")
    clip = generate("walk", duration=1.5, fps=30, artifacts=Artifacts(float=0.03, skate=0.2), seed=3)
    save([clip.motion], d / "walk.npz", "npz")
    return d / "walk.npz"


def run(*args):
    return subprocess.run([sys.executable, "-m", "physproj", *map(str, args)], capture_output=True, text=True, timeout=600)


@pytest.mark.parametrize("cmd", ["convert", "humanoid", "metrics", "clean", "diff", "demo"])
def test_help_for_every_command(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0 and "usage: physproj " + cmd in capsys.readouterr().out


def test_usage_error_is_one_line_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["clean", "x.bvh", "-o", "o", "--method", "magic"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "auto" in err[0]


def test_convert_round_trip_and_rules(shared_data, tmp_path):
    src = shared_data / "bvh" / "cmu" / "131_03.bvh"
    assert main(["convert", str(src), "-o", str(tmp_path / "a.npz")]) == 0
    assert main(["convert", str(tmp_path / "a.npz"), "-o", str(tmp_path / "b.bvh")]) == 0
    a, b = load(src)[0], load(tmp_path / "b.bvh")[0]
    assert np.abs(a.positions - b.positions).max() < 1e-5
    # folder output, created if missing
    assert main(["convert", str(src), "-o", str(tmp_path / "out"), "--to", "npz"]) == 0
    assert (tmp_path / "out" / "131_03.npz").is_file()


def test_output_rules_exit_2(tmp_path, walk_npz, capsys):
    assert main(["convert", str(walk_npz), "-o", str(tmp_path / "missing" / "x.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["convert", str(walk_npz), "-o", str(walk_npz)]) == 2
    assert main(["convert", str(walk_npz), "-o", str(tmp_path / "no" / "such" / "folder")]) == 2
    assert main(["convert", str(tmp_path / "nope.bvh"), "-o", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()


def test_metrics_json_shape(shared_data, capsys):
    f = shared_data / "mdm" / "results" / "toolbox_x3.npy"
    assert main(["metrics", "--joints-only", "--json", str(f)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [c["index"] for c in rep["clips"]] == [0, 1, 2]
    assert all(c["frames"] == 60 and c["fps"] == 20.0 for c in rep["clips"])
    # CLoSD pooling: penetrate/float pooled over all frames (equal lengths: the mean of the clips)
    fl = np.mean([c["metrics"]["float"] for c in rep["clips"]])
    assert abs(rep["pooled"]["float"] - fl) < 1e-5


def test_metrics_with_physics_and_ref(walk_npz, capsys):
    assert main(["metrics", "--json", str(walk_npz), "--ref", str(walk_npz)]) == 0
    m = json.loads(capsys.readouterr().out)["clips"][0]["metrics"]
    assert m["deviation_mm"] == 0.0
    assert m["unexplained_force"] > 0.2  # floating clip: no contact explains it
    assert m["geo_float"] > 10.0


def test_humanoid_export_loads(walk_npz, tmp_path):
    assert main(["humanoid", str(walk_npz), "-o", str(tmp_path / "body.xml")]) == 0
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "body.xml"))
    assert model.nu > 0 and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE


def test_clean_one_file_with_report(walk_npz, tmp_path):
    out, rep = tmp_path / "clean.npz", tmp_path / "report.json"
    assert main(["clean", str(walk_npz), "-o", str(out), "--report", str(rep)]) == 0
    m = load(out)[0]
    assert m.qpos is not None and m.mjcf and m.qpos_fps == 500.0
    clip = json.loads(rep.read_text())["clips"][0]
    for k in ("input", "output", "index", "success", "frames", "frames_tracked", "method", "wall_s", "residual_force_max", "residual_torque_max", "deviation_mm", "before", "after"):
        assert k in clip
    assert clip["success"] and clip["residual_force_max"] == 0.0
    assert clip["after"]["unexplained_force"] < 0.01 < clip["before"]["unexplained_force"]


def test_clean_folder_with_bad_clip_exit_3_and_manifest(walk_npz, tmp_path):
    src = tmp_path / "src"
    (src / "sub").mkdir(parents=True)
    (src / "sub" / "walk.npz").write_bytes(walk_npz.read_bytes())
    (src / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    out = tmp_path / "out"
    assert main(["clean", str(src), "-o", str(out)]) == 3
    assert (out / "sub" / "walk.npz").is_file()
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    status = {l["input"].split("/")[-1]: l["status"] for l in lines}
    assert status == {"broken.bvh": "failed", "walk.npz": "ok"}
    # resume: the good clip is skipped, the bad one still fails
    assert main(["clean", str(src), "-o", str(out)]) == 3
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert {l["input"].split("/")[-1]: l["status"] for l in lines} == {"broken.bvh": "failed", "walk.npz": "skipped"}


def test_bad_input_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    before = bad.read_bytes()
    r = run("clean", bad, "-o", tmp_path / "o.bvh")
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "bad.bvh" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o.bvh").exists() and bad.read_bytes() == before


def test_demo(tmp_path):
    from physproj.demo import run_demo

    assert run_demo(tmp_path / "demo", duration=1.5) == 0
    rep = json.loads((tmp_path / "demo" / "report.json").read_text())["clips"][0]
    assert rep["success"] and rep["after"]["unexplained_force"] < 0.01
    for name in ("input.npz", "output.npz", "output.bvh", "diff.png", "diff.html"):
        assert (tmp_path / "demo" / name).stat().st_size > 0
    # the deviations from the clean walk, as the written files give them
    from physproj.metrics import mpjpe

    inp, gt, out = (load(tmp_path / "demo" / f)[0].positions for f in ("input.npz", "ground_truth.npz", "output.npz"))
    n = len(out)
    assert rep["input_deviation_from_ground_truth_mm"] == pytest.approx(mpjpe(inp[:n], gt[:n]), rel=1e-6)
    assert rep["deviation_from_ground_truth_mm"] == pytest.approx(mpjpe(out, gt[:n]), rel=1e-6)
    # the skate artifact alone moves every joint 0.3 m/s along x: at least its mean offset
    assert rep["input_deviation_from_ground_truth_mm"] >= 0.3 * np.arange(n).mean() / 30.0 * 1000 - 1


def test_clean_window_option(tmp_path, walk_npz, capsys):
    """``--window`` reaches the projection (a 2 s clip in 1 s windows is one continuous simulation
    written like any other) and a bad value is one line, exit 2, nothing written."""
    import json

    out = tmp_path / "w.npz"
    rep = tmp_path / "r.json"
    assert main(["clean", str(walk_npz), "-o", str(out), "--window", "1", "--report", str(rep)]) == 0
    clip = json.loads(rep.read_text())["clips"][0]
    assert clip["success"] and clip["residual_force_max"] == 0.0
    # windowed results hold qpos at the input rate
    assert abs(np.load(out)["qpos_fps"] - 30.0) < 1e-9
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    assert main(["clean", str(walk_npz), "-o", str(bad), "--window", "0.5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "window" in err[0] and not bad.exists()


def test_clean_gains_option(tmp_path, walk_npz, capsys):
    """``--gains generated`` reaches the QP (the output is project()'s with QPGains.generated()
    and, through ``--foot-lock auto``, generated motion's root foot lock; not the default one's); a
    method it does not tune is one line, exit 2, nothing written."""
    from physproj.io import load
    from physproj.projection import project
    from physproj.trackers import QPGains

    g = tmp_path / "g.npz"
    assert main(["clean", str(walk_npz), "-o", str(g), "--method", "qp", "--gains", "generated"]) == 0
    m = load(walk_npz)[0]
    want = project(m, method="qp", metrics=False, gains=QPGains.generated(), ground="root")
    mocap = project(m, method="qp", metrics=False)
    q = np.load(g)["qpos"]
    np.testing.assert_allclose(q, want.qpos, atol=1e-9)
    assert np.abs(q[: len(mocap.qpos)] - mocap.qpos[: len(q)]).max() > 1e-3
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    assert main(["clean", str(walk_npz), "-o", str(bad), "--method", "pd", "--gains", "generated"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--gains generated tunes the QP tracker" in err[0] and not bad.exists()


def test_clean_gains_auto_follows_the_input_format(tmp_path, shared_data, walk_npz):
    """The default ``--gains auto`` tracks an MDM ``results.npy`` (generated by definition) with the
    generated gains and other formats with the mocap ones: the reports equal those of the explicit
    presets, clip for clip."""
    import json

    from physproj.clean import resolve_gains
    from physproj.io import dump, load

    assert resolve_gains("auto", "mdm", "auto") == "generated"
    assert resolve_gains("auto", "mdm", "pd") == "mocap"  # pd has no QP gains to tune
    assert resolve_gains("auto", "bvh", "qp") == "mocap" and resolve_gains("mocap", "mdm", "qp") == "mocap"
    from physproj.clean import resolve_foot_lock
    from physproj.projection import GENERATED_GROUND

    assert GENERATED_GROUND == "root" and resolve_foot_lock("auto", "mdm") == "root" == resolve_foot_lock("auto", "bvh", "generated")
    assert resolve_foot_lock("auto", "bvh") == "legs" and resolve_foot_lock("legs", "mdm") == "legs"
    src = load(shared_data / "mdm" / "results" / "running_in_circle.npy")[0].slice(0, 20)  # 1 s
    res = tmp_path / "results.npy"
    res.write_bytes(dump([src], res, "mdm")[res])

    def report(inp, *gains):
        out, rep = tmp_path / f"o{len(gains)}{inp.suffix}", tmp_path / "r.json"
        assert main(["clean", str(inp), "-o", str(out), "--method", "qp", "--keep-failed", "--report", str(rep), *gains]) in (0, 3)
        return [(c["frames_tracked"], c["deviation_mm"]) for c in json.loads(rep.read_text())["clips"]]

    auto = report(res)
    assert auto == report(res, "--gains", "generated") != report(res, "--gains", "mocap")
    assert report(walk_npz) == report(walk_npz, "--gains", "mocap")


def test_clean_smooth_option(tmp_path, walk_npz, capsys):
    """``--smooth HZ`` reaches the projection (the low-passed reference is tracked: the output
    differs from the unsmoothed one) and a bad value is one line, exit 2, nothing written."""
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["clean", str(walk_npz), "-o", str(a)]) == 0
    assert main(["clean", str(walk_npz), "-o", str(b), "--smooth", "3"]) == 0
    qa, qb = np.load(a)["qpos"], np.load(b)["qpos"]
    n = min(len(qa), len(qb))
    assert np.abs(qa[:n] - qb[:n]).max() > 1e-3
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    assert main(["clean", str(walk_npz), "-o", str(bad), "--smooth", "-2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "smooth" in err[0] and not bad.exists()


def test_clean_max_resets_option(tmp_path, shared_data, capsys):
    """``--max-resets N``: a generated dance that the QP loses within a second is put back on the
    clip and tracked on; with ``--keep-failed`` its output covers every frame, the report lists
    the resets and calls it failed (exit 3); without ``--keep-failed`` nothing is written. Bad
    values and ``--method trajopt``: one line, exit 2."""
    src = shared_data / "mdm" / "rhythmic_joints" / "beataware_pca__balanced_2.5_2.5__sample_mHO0_01.npy"
    if not src.is_file():
        pytest.skip(f"{src} not in the shared data")
    inp = tmp_path / "dance.npy"
    np.save(inp, np.load(src)[:60])  # 3 s at 20 fps
    out, rep = tmp_path / "out.npy", tmp_path / "r.json"
    assert main(["clean", str(inp), "-o", str(out), "--method", "qp", "--max-resets", "30", "--keep-failed", "--report", str(rep)]) == 3
    clip = json.loads(rep.read_text())["clips"][0]
    assert not clip["success"] and clip["status"] == "failed" and clip["resets"]
    assert clip["resets"] == sorted(clip["resets"]) and clip["frames_tracked"] < clip["frames"]
    assert clip["error"].startswith("reset to the reference")
    assert np.load(out).shape == np.load(inp).shape  # every frame, through the resets
    gone = tmp_path / "gone.npy"
    assert main(["clean", str(inp), "-o", str(gone), "--method", "qp", "--max-resets", "30"]) == 3
    assert not gone.exists()
    capsys.readouterr()
    for extra in (["--max-resets", "-1"], ["--max-resets", "2", "--method", "trajopt"]):
        assert main(["clean", str(inp), "-o", str(gone), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "max-resets" in err[0] and not gone.exists()


def test_clean_foot_lock_option(tmp_path, walk_npz, capsys):
    """``--foot-lock`` reaches the grounding: each choice writes what ``project`` gives with that
    ``ground`` (same qpos to the bit), the three differ, and an unknown lock is one line, exit 2."""
    from physproj.clean import FOOT_LOCKS
    from physproj.preprocess import SKATE_LOCKS
    from physproj.projection import project

    assert FOOT_LOCKS == ("auto", *SKATE_LOCKS, "off")
    motion = load(walk_npz)[0]
    out = {}
    for lock, ground in (("legs", True), ("root", "root"), ("off", False)):
        o = tmp_path / f"{lock}.npz"
        assert main(["clean", str(walk_npz), "-o", str(o), "--method", "qp", "--foot-lock", lock]) == 0
        out[lock] = np.load(o)["qpos"]
        api = project(motion, "qp", ground=ground).motion
        np.testing.assert_array_equal(out[lock], np.load(save([api], tmp_path / f"api_{lock}.npz", "npz")[0])["qpos"])
    assert np.abs(out["legs"] - out["root"]).max() > 1e-3 and np.abs(out["legs"] - out["off"]).max() > 1e-3
    capsys.readouterr()
    bad = tmp_path / "bad.npz"
    with pytest.raises(SystemExit) as e:  # argparse's choice check: one line naming the choices
        main(["clean", str(walk_npz), "-o", str(bad), "--foot-lock", "hips"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "foot-lock" in err[0] and "legs" in err[0] and not bad.exists()


def test_clean_log_line_says_how_physical(tmp_path, walk_npz):
    """The per-clip line a terminal gets (``clean(log=...)``) carries the report's numbers: frames
    tracked, deviation, the root residual (0 N: the default method) and the unexplained force."""
    from physproj.clean import CleanOptions, clean

    lines: list[str] = []
    s = clean([walk_npz], tmp_path / "o.npz", CleanOptions(method="qp"), log=lines.append)
    (r,) = s.records
    (line,) = [x for x in lines if x.startswith(str(walk_npz))]
    assert r["success"] and r["residual_force_max"] == 0.0
    for part in (f"frames {r['frames_tracked']}/{r['frames']}", f"deviation {r['deviation_mm']:.0f} mm", "root residual 0 N",
                 f"unexplained force {r['after']['unexplained_force']:.4f} BW (p95 {r['after']['unexplained_force_p95']:.4f})"):
        assert part in line, (part, line)
