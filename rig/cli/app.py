"""The `rig` command. Each group of subcommands lives in its own module; this file only wires them.

Heavy imports (numba, h5py, rerun, canopen) happen inside the commands, so `rig --help` is instant.
"""

from __future__ import annotations

import logging
import os

import click

from rig import __version__
from rig.cli.errors import RigUsageError  # noqa: F401  (re-exported: commands raise rig.cli.RigUsageError)

NUMBA_EXTENSIONS_ENV = "RIG_NUMBA_EXTENSIONS"  # = model._jit.EXTENSIONS_ENV (tested)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="rig")
def main() -> None:
    """meha-rig: run the MEHA test rig and hold every measurement against the physics model.

    Without a rig file every command uses the built-in simulated rig.
    """
    # pymodbus logs each failed request with a dump of its last frames; the flow-meter driver
    # turns the same failure into a typed error that the runner reports and records
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    # python-can's socketcand client warns each time a read ends mid-frame (it keeps the part
    # and reads on): harmless, and frequent on a busy bus
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    # canopen logs every SDO it gives up on; the rig's own error names the node and the object
    logging.getLogger("canopen.sdo.client").setLevel(logging.ERROR)
    # numba's third-party extensions (other packages' types) not loaded in this process and its
    # children: the model uses none (model._jit.EXTENSIONS_ENV, not imported here: numba; a
    # value set already, e.g. `on`, is kept)
    os.environ.setdefault(NUMBA_EXTENSIONS_ENV, "off")


def _register() -> None:
    from rig.cli.catalog import catalog
    from rig.cli.devices import devices
    from rig.cli.export import export
    from rig.cli.fit import fit
    from rig.cli.model import model
    from rig.cli.pause import pause, resume
    from rig.cli.protocols import check, protocols
    from rig.cli.replay import replay
    from rig.cli.report import report
    from rig.cli.run import run
    from rig.cli.sessions import recover, sessions
    from rig.cli.sim import sim
    from rig.cli.trend import trend

    for cmd in (
        run,
        pause,
        resume,
        model,
        devices,
        check,
        protocols,
        sessions,
        recover,
        replay,
        report,
        fit,
        sim,
        export,
        trend,
        catalog,
    ):
        main.add_command(cmd)


_register()
