"""The simulation layer: :mod:`.simulation` (one fixed-period step of sensing, control and integration),
:mod:`.loop` (the real-time control loop and its command queue) and :mod:`.scenes` (the paper's set-ups).

Imports only :mod:`whap_console.core`.
"""
