"""The browser console (viser): :mod:`.console` (the app, ``run_console``), :mod:`.scene` (robot, sensor skin,
obstacles), :mod:`.panel` (per-browser GUI), :mod:`.plots` (live uPlots), :mod:`.colors`, :mod:`whap_console.core.rotations` (the
only quaternion conversions) and :mod:`.bench_scene` (benchmark)."""
