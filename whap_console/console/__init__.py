"""The browser console (viser): :mod:`.app` (the app, ``run_console``), :mod:`.scene` (robot, sensor skin,
obstacles), :mod:`.panel` (per-browser GUI), :mod:`.plots` (live uPlots), :mod:`.colors`, :mod:`.labels`,
:mod:`.ghost`, :mod:`.camera`, :mod:`.bench_scene` (benchmark) and :mod:`.input` (the operator-input path)."""
