"""Motion: IK, trajectories, the Controller interface with its safety layer, and its backends.

- ``kinematics``: UR5e forward kinematics (DH, numpy only) and the tool offset;
- ``ik``: mink differential IK of TCP poses (full pose or free yaw), with outcomes;
- ``trajectory``: joint-space and straight-line Cartesian segments with velocity/acceleration limits;
- ``motions``: pick motions (approach, descend, lift) and transfers built from those segments;
- ``safety``: the limits every backend shares and the checks that enforce them;
- ``controller``: the Controller interface and the backend registry (``make_controller("sim")``);
- ``sim_backend``: the MuJoCo backend; ``serial_backend``: the control-cabinet backend.
"""
