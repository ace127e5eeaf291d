"""File formats: :mod:`.scenario` (TOML scenarios), :mod:`.recording` (recordings and their re-simulation) and
:mod:`.mapping` (gamepad / keyboard input mappings).

Imports only :mod:`whap_console.sim` and :mod:`whap_console.core`.
"""
