"""Path and option rules of the CLI that a review found broken (session 16): side outputs that
would overwrite inputs or other outputs, numbered outputs of two inputs colliding, options that
were silently ignored, errors without a file name."""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from physproj.cli import main
from physproj.errors import InputError
from physproj.io import ReadOptions, load, output_format
from physproj.io.samples import sample_files

S = sample_files()


@pytest.fixture()
def inputs(tmp_path: Path) -> Path:
    d = tmp_path / "in"
    d.mkdir()
    for key in ("npz", "bvh", "mdm", "hml-joints"):
        name, data = S[key]
        (d / name).write_bytes(data)
    return d


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(
    "extra, problem",
    [
        (["--report", "{in}/sample.npz"], "overwrite the input"),
        (["--report", "{tmp}"], "names a folder"),
        (["--report", "{out}/manifest.jsonl"], "resume manifest"),
        (["--report", "{out}/sample.npz"], "output of"),
        (["--plot", "{tmp}/p.xyz"], r"unknown --plot type '.xyz'"),
        (["--plot", "{in}/sample.npz"], r"unknown --plot type|overwrite the input"),
    ],
)
def test_side_outputs_are_checked_before_any_clip_is_tracked(tmp_path, inputs, capsys, extra, problem):
    out = tmp_path / "out"
    out.mkdir()
    before = _files(tmp_path)
    fill = {"in": inputs, "tmp": tmp_path, "out": out}
    argv = ["clean", str(inputs / "sample.npz"), "-o", str(out), "--method", "pd", *[a.format(**fill) for a in extra]]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(problem, err[0]), err
    assert _files(tmp_path) == before  # nothing written, inputs untouched


def test_one_plot_file_takes_one_input(tmp_path, inputs, capsys):
    argv = ["clean", str(inputs / "sample.npz"), str(inputs / "sample.bvh"), "-o", str(tmp_path / "o"), "--plot", str(tmp_path / "p.png")]
    assert main(argv) == 2 and "takes one input" in capsys.readouterr().err


def test_diff_never_overwrites_its_inputs(tmp_path, inputs, capsys):
    a = inputs / "sample.npz"
    html = tmp_path / "a.html"
    html.write_bytes(S["bvh"][1])  # BVH text under an .html name: both an input and the output
    data = html.read_bytes()
    assert main(["diff", str(html), str(a), "-o", str(html)]) == 2
    assert "overwrite the input" in capsys.readouterr().err and html.read_bytes() == data


def test_seed_kind_and_empty_paths_are_refused_up_front(tmp_path, inputs, capsys):
    for argv in (["clean", str(inputs / "sample.npz"), "-o", str(tmp_path / "o"), "--seed", "-1"], ["demo", "-o", str(tmp_path / "d"), "--seed", "-1"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2 and "non-negative integer" in capsys.readouterr().err
    assert main(["demo", "-o", str(tmp_path / "d"), "--kind", "bogus"]) == 2
    assert "walk, run, jump, stand" in capsys.readouterr().err and not (tmp_path / "d").exists()
    assert main(["clean", "", "-o", str(tmp_path / "o")]) == 2 and "input path is empty" in capsys.readouterr().err
    assert main(["clean", str(inputs / "sample.npz"), "-o", ""]) == 2 and "output path is empty" in capsys.readouterr().err
    assert main(["clean", "/dev/zero", "-o", str(tmp_path / "o")]) == 2
    assert "/dev/zero: not a regular file" in capsys.readouterr().err
    assert main(["clean", str(inputs / "sample.npz"), str(inputs / "sample.npz"), "-o", str(tmp_path / "o")]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["humanoid", str(inputs / "sample.bvh"), "-o", str(tmp_path / "h.txt")]) == 2
    assert "written as MJCF" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_read_options_are_honoured_and_validated(tmp_path, inputs, capsys):
    # --from: a BVH read as DeepMimic JSON fails as JSON (it used to be detected as BVH anyway)
    assert main(["clean", str(inputs / "sample.bvh"), "-o", str(tmp_path / "x.bvh"), "--from", "deepmimic"]) == 2
    assert "sample.bvh: malformed JSON" in capsys.readouterr().err
    # --units is checked whatever the input format
    assert main(["clean", str(inputs / "results.npy"), "-o", str(tmp_path / "o"), "--units", "furlong"]) == 2
    assert "choose one of: auto, m, cm" in capsys.readouterr().err


def test_resume_settings_include_how_the_input_was_read():
    from physproj.clean import CleanOptions, _settings

    base = _settings(CleanOptions())
    assert _settings(CleanOptions(read=ReadOptions(units="mm"))) != base
    assert _settings(CleanOptions(read=ReadOptions(up="z"))) != base
    assert _settings(CleanOptions(from_format="bvh")) != base


def test_npy_output_format_follows_the_input():
    assert output_format("x.npy", "hml263") == "hml263" and output_format("x.npy", "mdm") == "mdm"
    assert output_format("x.npy", "bvh") == "hml-joints" and output_format("x.npy", "npz") == "hml-joints"
    assert output_format("x.bvh", "npz") == "bvh"


def test_numbered_outputs_of_two_inputs_do_not_overwrite_each_other(tmp_path, capsys):
    d = tmp_path / "in"
    d.mkdir()
    (d / "results.npy").write_bytes(S["mdm"][1])  # 2 samples -> results_000.npz, results_001.npz
    (d / "results_001.npy").write_bytes(S["hml-joints"][1])  # -> results_001.npz as well
    out = tmp_path / "o"
    rc = main(["clean", str(d), "-o", str(out), "--to", "npz", "--method", "pd+residual", "--report", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 3 and "also an output of" in err and str(d / "results_001.npy") in err
    recs = json.loads((tmp_path / "r.json").read_text())["clips"]
    owners = {r["output"]: r["input"] for r in recs if r["output"]}
    assert len(owners) == 2 and owners[str(out / "results_001.npz")] == str(d / "results.npy")


def test_a_subset_of_mdm_samples_is_written_consistently(tmp_path):
    from physproj.io.mdm import build_results

    f = tmp_path / "results.npy"
    f.write_bytes(S["mdm"][1])
    motions = load(f)
    out = build_results(motions[1:], f)  # sample 0 failed and was left out
    assert out["motion"].shape[0] == 1 and out["text"] == ["a person walks backward"]
    assert out["num_samples"] == 1 and out["num_repetitions"] == 1 and out["source_index"].tolist() == [1]
    full = build_results(motions, f)
    assert full["num_samples"] == 2 and full["text"] == ["a person walks forward", "a person walks backward"]
    assert "source_index" not in full


def test_a_batch_names_each_failed_input_on_stderr(tmp_path, inputs, capsys):
    bad = inputs / "broken.bvh"
    bad.write_bytes(S["bvh"][1].replace(b"Frame Time: 0.0333333", b"Frame Time: 1e30"))
    rc = main(["clean", str(inputs / "sample_joints.npy"), str(bad), "-o", str(tmp_path / "o"), "--method", "pd+residual"])
    err = capsys.readouterr().err.splitlines()
    assert rc == 3
    assert any(line.startswith(f"physproj: {bad}: frame rate") for line in err), err
    assert err[-1] == "physproj: 1 of 2 clips failed"


def test_normalised_features_are_written_normalised(shared_data, tmp_path):
    """``clean --mean/--std`` on normalised 263 features writes normalised features (it wrote
    de-normalised ones: the next model step would have read them as 100x off)."""
    mean, std = shared_data / "humanml3d" / "t2m_mean.npy", shared_data / "humanml3d" / "t2m_std.npy"
    raw = np.load(io.BytesIO(S["hml263"][1]))
    mu, sd = np.load(mean), np.load(std)
    src = tmp_path / "feats.npy"
    np.save(src, ((raw - mu) / sd).astype(np.float32))
    out = tmp_path / "out.npy"
    argv = ["clean", str(src), "-o", str(out), "--method", "pd+residual", "--keep-failed", "--mean", str(mean), "--std", str(std)]
    assert main(argv) in (0, 3)
    norm = ReadOptions(mean=str(mean), std=str(std))
    a, b = load(src, "hml263", norm)[0], load(out, "hml263", norm)[0]
    n = min(a.num_frames, b.num_frames)
    assert np.linalg.norm(a.positions[:n] - b.positions[:n], axis=-1).mean() < 0.3
    # read as raw features the output is no human (it holds normalised ones)
    with pytest.raises(InputError, match="not a human"):
        load(out, "hml263")


def test_an_internal_error_on_one_input_does_not_lose_the_others(tmp_path, inputs, capsys, monkeypatch):
    """A bug while cleaning one input of a batch used to abort the run (nothing written for the
    inputs after it, no manifest): now it is that input's failure and the run exits 1."""
    import physproj.clean as C

    real = C._project_clip

    def flaky(motion, options, in_format):
        if in_format == "mdm":
            raise ZeroDivisionError("a bug")
        return real(motion, options, in_format)

    monkeypatch.setattr(C, "_project_clip", flaky)
    out = tmp_path / "o"
    rc = main(["clean", str(inputs / "results.npy"), str(inputs / "sample_joints.npy"), "-o", str(out), "--method", "pd+residual"])
    err = capsys.readouterr().err
    assert rc == 1 and "results.npy: internal error: ZeroDivisionError: a bug" in err
    assert (out / "sample_joints.npy").is_file() and (out / "manifest.jsonl").is_file()


@pytest.mark.parametrize("key, up, ok", [("mdm", "z", False), ("mdm", "y", True), ("npz", "y", False), ("npz", "z", True), ("bvh", "y", True)])
def test_up_axis_that_contradicts_a_fixed_format_is_refused(tmp_path, inputs, capsys, key, up, ok):
    """``--up`` was accepted and silently ignored for formats whose up axis is fixed (MDM and
    HumanML3D are Y-up, physproj's .npz Z-up): now a contradiction is one error line naming the
    file, exit 2; the format's own axis (and any axis for BVH) is accepted."""
    name = S[key][0]
    rc = main(["metrics", str(inputs / name), "--up", up])
    err = capsys.readouterr().err.strip().splitlines()
    if ok:
        assert rc == 0, err
        return
    assert rc == 2 and len(err) == 1, err
    assert name in err[0] and f"up axis {up!r} does not apply" in err[0] and "bvh" in err[0], err[0]
    with pytest.raises(InputError, match="does not apply"):
        load(inputs / name, options=ReadOptions(up=up))
