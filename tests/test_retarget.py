"""Motion <-> humanoid qpos: the round-trip errors are tested numbers."""

import numpy as np
import pytest

from physproj.humanoid import build_humanoid
from physproj.io import load
from physproj.motion import Motion
from physproj.procedural import generate
from physproj.projection import retarget_to_humanoid, sizing_reference
from physproj.retarget import fit_branch_offsets, rotations_from_positions, solve_ik, with_rotations


def test_analytic_ik_is_exact_on_rigid_position_data():
    """Positions made by FK on the skeleton itself are reproduced to numerical precision."""
    clip = generate("walk", duration=1.0, fps=30).clean
    pos_only = Motion.from_positions(clip.skeleton, clip.fps, clip.positions)
    solved = with_rotations(pos_only, smooth_sigma=0.0)
    err = np.linalg.norm(solved.positions - clip.positions, axis=-1)
    assert err.max() < 1e-6


def test_analytic_ik_has_zero_twist_on_single_child_joints():
    clip = generate("walk", duration=0.5, fps=30).clean
    _, rot = rotations_from_positions(clip.skeleton, clip.positions, smooth_sigma=0.0)
    sk = clip.skeleton
    knee = sk.index("l_knee")
    bone = sk.offsets[sk.children(knee)[0]]
    bone = bone / np.linalg.norm(bone)
    # swing-only: the rotation axis is orthogonal to the rest bone
    axis = rot[:, knee, 1:]
    assert np.all(np.abs(axis @ bone) < 1e-9)


def test_rotation_data_maps_directly(shared_data):
    m = load(shared_data / "deepmimic" / "humanoid3d_walk.txt")[0]
    hum, m2, qpos = retarget_to_humanoid(m)
    back = hum.motion_from_qpos(qpos, m.fps, m)
    assert np.abs(back.positions - m.positions).max() < 1e-6


def test_position_only_round_trip_on_mdm_output(shared_data):
    """MDM outputs are not rigid (bone lengths vary per frame): the IK error is what is left."""
    m = load(shared_data / "mdm" / "results" / "running_in_circle.npy")[0].slice(0, 60)
    fitted = m.replace(skeleton=fit_branch_offsets(m.skeleton, m.positions))
    hum = build_humanoid(fitted.skeleton, reference=sizing_reference(fitted))
    res = solve_ik(hum, fitted)
    back = hum.body_positions(res.qpos)
    err = np.linalg.norm(back - m.positions, axis=-1)
    assert abs(err.mean() - res.error_mean) < 1e-9
    # measured 5 mm mean / 27 mm max on the full clip (analytic alignment alone: 11 mm)
    assert err.mean() < 0.010
    assert err.max() < 0.06


@pytest.mark.parametrize("name", ["toolbox_x3.npy", "running_in_circle.npy"])
def test_branch_fit_reduces_ik_error(shared_data, name):
    m = load(shared_data / "mdm" / "results" / name)[0].slice(0, 40)
    plain = build_humanoid(m.skeleton, reference=sizing_reference(m))
    e_plain = solve_ik(plain, m).error_mean
    fitted = m.replace(skeleton=fit_branch_offsets(m.skeleton, m.positions))
    e_fit = solve_ik(build_humanoid(fitted.skeleton, reference=sizing_reference(fitted)), fitted).error_mean
    assert e_fit < 0.5 * e_plain
