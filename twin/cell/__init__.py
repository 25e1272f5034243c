"""The sorting task: perception (height maps from depth and calibration), vision grasps, the episode loop
with verification and retries, the cell layout, ground-truth scoring of simulated episodes, reports, and
the `twin run` / `twin demo` commands. Everything above the Controller and Camera interfaces, so the same
loop drives the simulated cell, the cabinet emulator and a real cell."""
