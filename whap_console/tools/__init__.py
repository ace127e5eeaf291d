"""Headless tools behind the command line: the paper's figures (:mod:`.reproduce_fig3`, :mod:`.reproduce_fig6`),
:mod:`.bench`, :mod:`.compare`, :mod:`.stress`, :mod:`.coverage`, :mod:`.plot_recording`, :mod:`.info` and
:mod:`.soak`.

Imports only :mod:`whap_console.io`, :mod:`whap_console.sim` and :mod:`whap_console.core`.
"""
