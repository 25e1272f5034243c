"""YOLOv5 / YOLOv5s-I detector (CBAM + EIoU): model, loss, training, evaluation, inference, ONNX export."""

import os

# Shared CPUs: with OpenMP's default active spin-wait, torch's threads slowed ~10x when the cores were
# oversubscribed (measured here: a 320 px forward pass 4 s vs 0.17 s). Must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
