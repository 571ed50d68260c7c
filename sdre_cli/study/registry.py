"""The names of the known controllers, below both the config and the simulation.

The config checks a controller's name against :data:`CONTROLLERS` without importing the
simulation (and with it the numba engine); :func:`sdre_cli.study.simulate.make_controller`
builds one by name.
"""

CONTROLLERS = ("sdre-table", "lqr", "sdre-online")
"""Names of the known controllers (:func:`~sdre_cli.study.simulate.make_controller`)."""
