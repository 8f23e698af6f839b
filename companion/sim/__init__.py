"""Vehicle and sensor simulator that writes real, wire-level recorded sessions.

* :mod:`companion.sim.simulator` -- :class:`SimConfig` and :func:`simulate` (in memory);
* :mod:`companion.sim.session_out` -- :func:`write_session` (a session directory, as
  ``companion record`` writes one, plus ``truth.csv`` / ``usbl_pings.csv`` / ``sim.json``);
* :mod:`companion.sim.dataset` -- presets (``paper``) and the ``dataset.json`` manifest;
* :mod:`companion.sim.plot` -- a PNG of a session's track and fixes;
* :mod:`companion.cli.simulate` -- ``companion simulate``.

Models: :mod:`~companion.sim.vehicle` (dynamics), :mod:`~companion.sim.scenarios` (tracks),
:mod:`~companion.sim.waves`, :mod:`~companion.sim.environment` (current, seabed),
:mod:`~companion.sim.sensors`, :mod:`~companion.sim.sonar`, :mod:`~companion.sim.timing`
(clocks and wires). ``docs/simulator.md`` documents every model and parameter.

Imports stay lazy here: ``import companion.sim`` costs nothing.
"""
