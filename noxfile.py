"""The Basilisk cross-validation in an environment of its own: ``nox -s basilisk``.

Basilisk (``bsk==2.12.1``, the ``validate`` extra) pins matplotlib, pandas, pillow and numpy at
or below the releases that ``pip install -e .`` takes (README "Dependencies and why"). Installed
beside the tool it would downgrade the user's environment, so its tests run here, in a venv under
``.nox/`` that nox makes afresh on every run, with the ``test`` and ``validate`` extras. The main
run deselects them (``python -m pytest -m 'not basilisk'``).
"""

from __future__ import annotations

import nox

nox.options.sessions = ["basilisk"]

# One line, so that the log names the simulator the session validated against (and a broken bsk
# install fails here, not as a skip).
_SHOW_BASILISK = (
    "import importlib.metadata as m, Basilisk; print('Basilisk', m.version('bsk'), 'at', Basilisk.__path__[0])"
)


@nox.session
def basilisk(session: nox.Session) -> None:
    """Install ``.[test,validate]`` into the session's venv and run the Basilisk tests there."""
    # Editable, as the README installs the tool: no build/ tree next to the source. --no-compile:
    # pip would byte-compile every module of the ~60 distributions (about half the session's CPU);
    # the tests import a small part of them, which Python compiles on first import.
    session.install("--no-compile", "-e", ".[test,validate]")
    # The resolved versions, in the log, so that a break can be traced to a release.
    session.run("python", "-m", "pip", "freeze")
    session.run("python", "-c", _SHOW_BASILISK)
    # CI=true passes through: a missing bsk fails the tests there instead of skipping them.
    session.run("python", "-m", "pytest", "-m", "basilisk", "tests/test_basilisk.py", *session.posargs)
