import os

# One BLAS / OpenMP thread for the whole suite, set before numpy, scipy or casadi load their
# libraries: Ipopt's MUMPS and numpy's BLAS sum in a thread-count-dependent order, and a clip's
# outcome (tracked to the end or not) can turn on that round-off (session 14: the DeepMimic roll's
# optimum, tracked by qp+mpc's first run with two threads, by its restart with one). The suite
# then gives the same outcomes on every machine and shell (a caller's setting is overridden).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"{DATA} not found: shared data absent")
    return DATA


@pytest.fixture(scope="session")
def retargeted_walk():
    """The procedural 3 s walk (30 fps) on its humanoid: ``(model, motion, qpos (T, nq), feet)``,
    ``feet`` the left and right foot geom groups (the grounding and foot-lock tests' clip)."""
    from physproj.procedural import generate
    from physproj.projection import retarget_to_humanoid

    clip = generate("walk", duration=3.0, fps=30)
    hum, motion, q = retarget_to_humanoid(clip.motion)
    feet = [tuple(hum.foot_geoms[s]) for s in ("left", "right")]
    return hum.model, motion, q, feet


@pytest.fixture(scope="session")
def mdm_joint_batch():
    """``(2, 16, 22, 3)`` float32 torch tensor: the first 0.8 s of two shared MDM joint samples (the
    DDIM-hook tests' batch)."""
    import numpy as np
    import torch

    d = DATA / "mdm" / "rhythmic_joints"
    names = ["v2_pca__balanced_2.5_2.5__sample_mBR0_00.npy", "v2_pca__balanced_2.5_2.5__sample_mHO0_01.npy"]
    if not all((d / n).exists() for n in names):
        pytest.skip(f"{d} not found: shared data absent")
    return torch.tensor(np.stack([np.load(d / n)[:16] for n in names]), dtype=torch.float32)
