"""Tracking controllers (installed as ``physproj.trackers``)."""
