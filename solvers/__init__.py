"""Trajectory optimisation (installed as ``physproj.solvers``)."""
