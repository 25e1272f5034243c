"""Rerun logging: the one package that knows rerun. One module per subject:
``cell`` (the cell and camera frames), ``dataset`` (generated samples), ``motion`` (planned vs executed
motion), ``calib`` (hand-eye poses and estimates)."""

from twin.viz.cell import CellLogger, start_recording
from twin.viz.dataset import log_dataset_sample
from twin.viz.motion import MotionLogger

__all__ = ["CellLogger", "MotionLogger", "log_dataset_sample", "start_recording"]
