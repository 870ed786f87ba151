"""examples/diffusion_physdiff.py's projector: how it counts failures, resets and tracked clips."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "diffusion_physdiff.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("diffusion_physdiff", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def clip_and_project():
    import physproj
    from physproj.procedural import Artifacts, generate
    from physproj.trackers import FailureCriteria

    m = generate("walk", duration=1.5, artifacts=Artifacts(skate=0.3, float=0.04), seed=1).motion
    strict = FailureCriteria(min_height_ratio=0.99, min_fall_drop=0.0)  # a 1 % dip of the root is a fall

    def project(motion, **kw):
        return physproj.project(motion, criteria=strict, **kw)

    return m, project


def test_a_failed_projection_keeps_the_input_and_is_counted(example, clip_and_project):
    from physproj.trackers import QPGains

    m, project = clip_and_project
    pp = example.PhysicsProjector(project, "qp", 0, QPGains.generated())
    out = pp([m])[0]
    assert pp.counts() == (1, 1) and pp.tracked == [False] and pp.resets == 0
    np.testing.assert_array_equal(out.positions, m.positions)


def test_with_resets_the_projection_is_used_but_not_counted_as_tracked(example, clip_and_project):
    from physproj.trackers import QPGains

    m, project = clip_and_project
    pp = example.PhysicsProjector(project, "qp", 0, QPGains.generated(), max_resets=10)  # 9 resets
    out = pp([m])[0]
    assert pp.counts() == (1, 0)  # used: every frame projected
    assert pp.tracked == [False]  # but not one forward simulation to the end
    assert pp.resets >= 1 and pp.reset_clips == 1 and 0 < pp.continuous[0] < 1
    assert out.num_frames == m.num_frames and np.abs(out.positions - m.positions).max() > 1e-3


def test_sources_default_to_mocap_and_unknown_ones_are_refused(example, capsys):
    assert example.parse_args([]).source_names == ("bvh-bandai", "bvh-cmu")
    assert example.parse_args(["--sources", "all"]).source_names == example.SOURCES
    assert example.parse_args(["--sources", "bvh-cmu, mdm-rhythmic"]).source_names == ("mdm-rhythmic", "bvh-cmu")
    with pytest.raises(SystemExit) as e:
        example.parse_args(["--sources", "bvh-cmu,amass"])
    assert e.value.code == 2
    assert "unknown source 'amass'" in capsys.readouterr().err


def test_load_clips_leaves_out_unlisted_sources(example, tmp_path):
    from tiny_mdm import load_clips  # importable once the example module is loaded (it adds examples/ to sys.path)

    (tmp_path / "mdm" / "rhythmic").mkdir(parents=True)
    np.save(tmp_path / "mdm" / "rhythmic" / "x.npy", np.zeros((80, 263), dtype=np.float32))
    clips, notes = load_clips(tmp_path, 64, sources=("bvh-bandai",))
    assert clips == [] and notes["mdm-rhythmic"] == "not used (--sources)"
    assert notes["bvh-bandai"].startswith("0 clips used")
