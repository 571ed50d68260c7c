"""sdre: batch studies of SDRE attitude control with Modified Rodrigues Parameters.

Layers, each importing only those below it:

- ``sdre_cli.core``: pure numerics (kinematics, dynamics, Riccati, gain-table
  interpolation, the integrator). No I/O.
- ``sdre_cli.study``: configs, dispersions, the Monte Carlo runner.
- ``sdre_cli.storage``: Parquet files, atomic writes, provenance.
- ``sdre_cli.report``: figures, tables and HTML.
- ``sdre_cli.cli``: the thin Typer command line.
"""

__version__ = "0.1.0"
