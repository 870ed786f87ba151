"""Batch cleaning: the local pool and a real local Ray cluster give identical outputs."""

import json

import pytest

from physproj.clean import CleanOptions, clean
from physproj.io import save
from physproj.procedural import Artifacts, generate


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    for i, kind in enumerate(("walk", "stand")):
        clip = generate(kind, duration=1.0, fps=30, artifacts=Artifacts(float=0.02), seed=i)
        save([clip.motion], d / f"{kind}.npz", "npz")
    (d / "garbage.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    return d


def _outputs(out):
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.npz"))}


def _manifest(out):
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    return [(l["input"].split("/")[-1], l["status"], l["metrics"] and round(l["metrics"].get("unexplained_force", 0), 9)) for l in lines]


def test_local_pool_matches_serial_and_ray(folder, tmp_path):
    ray = pytest.importorskip("ray")
    serial = clean([folder], tmp_path / "serial", CleanOptions(workers=1))
    pool = clean([folder], tmp_path / "pool", CleanOptions(workers=2))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = clean([folder], tmp_path / "ray", CleanOptions(engine="ray", workers=2))
    finally:
        ray.shutdown()
    assert serial.exit_code == pool.exit_code == on_ray.exit_code == 3  # the garbage file fails
    a, b, c = _outputs(tmp_path / "serial"), _outputs(tmp_path / "pool"), _outputs(tmp_path / "ray")
    assert set(a) == {"walk.npz", "stand.npz"}
    assert a == b == c  # byte-identical whatever the engine and worker count
    assert _manifest(tmp_path / "serial") == _manifest(tmp_path / "pool") == _manifest(tmp_path / "ray")
    assert [m[1] for m in _manifest(tmp_path / "serial")] == ["failed", "ok", "ok"]


def test_resume_after_interruption_leaves_no_partial_files(folder, tmp_path):
    out = tmp_path / "out"
    first = clean([folder], out, CleanOptions())
    assert first.exit_code == 3
    # an interrupted run leaves at most a temporary file, never a partial output
    (out / ".walk.npz.x.part").write_bytes(b"partial")
    (out / "walk.npz").unlink()
    again = clean([folder], out, CleanOptions())
    status = {l["input"].split("/")[-1]: l["status"] for l in map(json.loads, (out / "manifest.jsonl").read_text().splitlines())}
    assert status == {"garbage.npy": "failed", "stand.npz": "skipped", "walk.npz": "ok"}
    assert again.exit_code == 3 and (out / "walk.npz").is_file()
    forced = clean([folder], out, CleanOptions(force=True))
    assert all(r["status"] != "skipped" for r in forced.records)


def test_resume_redoes_clips_cleaned_with_other_settings(folder, tmp_path):
    """The manifest keeps the settings that decide an output (method, seed, smoothing...): a re-run
    with the same settings skips the clips done, one with other settings redoes them."""
    out = tmp_path / "out"
    clean([folder], out, CleanOptions())
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert all(l["settings"]["method"] == "auto" and l["settings"]["smooth_hz"] == 0.0 for l in lines)

    def status(summary):
        return {r["input"].split("/")[-1]: r["status"] for r in summary.records}

    assert status(clean([folder], out, CleanOptions()))["stand.npz"] == "skipped"
    assert status(clean([folder], out, CleanOptions(smooth_hz=4.0)))["stand.npz"] == "ok"
    assert status(clean([folder], out, CleanOptions(smooth_hz=4.0)))["stand.npz"] == "skipped"
    assert status(clean([folder], out, CleanOptions(smooth_hz=4.0, seed=1)))["stand.npz"] == "ok"
