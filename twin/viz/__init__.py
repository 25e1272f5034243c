"""Rerun logging: the one package that knows rerun. One module per subject:
``cell`` (the cell and camera frames); later modules add datasets, motion and calibration."""

from twin.viz.cell import CellLogger, start_recording

__all__ = ["CellLogger", "start_recording"]
