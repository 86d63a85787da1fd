"""The ``fit-material`` command line.

Subcommands live in the modules that implement them and are imported only when run,
so ``fit-material --help`` is fast and one broken piece does not take down the rest.
"""
from __future__ import annotations

import errno
import importlib
import sys
import warnings

import click

from microfacet.errors import FormatError

#: name -> "module:attribute" of a click command.
COMMANDS = {
    "tabulate": "fit_material.tabulate:tabulate",
    "capture": "fit_material.capture:capture",
    "fit": "fit_material.fit:fit",
    "roundtrip": "fit_material.roundtrip:roundtrip",
    "demo": "fit_material.roundtrip:demo",
    "render": "fit_material.render:render",
    "export": "fit_material.export:export",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module, attr = COMMANDS[name].split(":")
        return getattr(importlib.import_module(module), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
def cli():
    """Capture, fit and render spatially varying anisotropic materials
    (example-based microfacet synthesis, Wang et al. 2008)."""


def _one_line(message, category, filename, lineno, line=None) -> str:
    return f"warning: {message}\n"


def main(argv=None):
    """Entry point: a clear one-line error and exit status 2 for bad input files, 1 for
    a full disk."""
    from fitter.heap import keep_freed_memory

    keep_freed_memory()       # the fit's large temporaries would page-fault on every iteration
    formatwarning, warnings.formatwarning = warnings.formatwarning, _one_line   # as the commands print theirs
    try:
        cli.main(args=argv, standalone_mode=False)
    except FormatError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        click.echo(f"error: {e.filename or 'writing a file'}: {e.strerror}. Free space there (or give "
                   "`fit --work` a folder on another disk) and run the same command again: it resumes "
                   "from the checkpoints already written", err=True)
        sys.exit(1)
    except click.exceptions.Abort:
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except SystemExit:
        raise
    finally:
        warnings.formatwarning = formatwarning     # a caller in this process keeps its own
    return 0
