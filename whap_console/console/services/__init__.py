"""The console's services: what the app does, apart from its threads and its panels.

* :mod:`.driver` — who may drive and how much a browser may send (:class:`~.driver.DriverPolicy`).
* :mod:`.recording` — recording and replay (:class:`~.recording.RecordingService`).
* :mod:`.faults` — fault injection from the panel and the fault read-outs (:class:`~.faults.FaultService`).
* :mod:`.obstacles` — the obstacle editor: drags, orientation, spawn, reset, download
  (:class:`~.obstacles.ObstacleEditor`).
* :mod:`.fig6` — staging the paper's Fig. 6 experiment (:func:`~.fig6.stage_fig6`).

A service never touches the simulation from a UI thread: it posts commands to the control loop
(:mod:`whap_console.sim.loop`) or to the thread-safe input arbiter, and reads snapshots.
"""
