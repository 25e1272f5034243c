"""Rerun logging: the one package that knows rerun. One module per subject:
``recording`` (where a recording goes: .rrd file, native or web viewer), ``labels`` (class and instance
label tables), ``blueprint`` (the operator's layout), ``cell`` (the cell's transform tree and camera
frames), ``sort`` (a sorting episode), ``dataset`` (generated samples), ``motion`` (planned vs executed
motion), ``calib`` (hand-eye poses and estimates)."""

from twin.viz.cell import CellLogger
from twin.viz.dataset import log_dataset_sample
from twin.viz.motion import MotionLogger
from twin.viz.recording import LiveView, start_live, start_recording

__all__ = ["CellLogger", "LiveView", "MotionLogger", "log_dataset_sample", "start_live", "start_recording"]
