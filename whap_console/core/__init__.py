"""The numerical core: robot model, sensor skin, sensor models, sensor Jacobian (Eq. 15–16), WHAP filter
(Eq. 10–14), differential IK (Eq. 4, 17), avoidance strategies, ground-truth clearance and faults.

Imports nothing above it (no simulation, no file formats, no tools, no viser): see ``tests/test_layering.py``.
"""
