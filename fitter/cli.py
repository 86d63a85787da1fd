"""The ``fit-material`` command line.

Subcommands live in the modules that implement them and are imported only when run,
so ``fit-material --help`` is fast and one broken piece does not take down the rest.
"""
from __future__ import annotations

import importlib
import sys

import click

from microfacet.exr import FormatError

#: name -> "module:attribute" of a click command.
COMMANDS = {
    "tabulate": "fitter.tabulate_cli:tabulate",
    "capture": "rig.cli:capture",
    "fit": "fitter.fit_cli:fit",
    "roundtrip": "fitter.roundtrip_cli:roundtrip",
    "demo": "fitter.roundtrip_cli:demo",
    "render": "fitter.render_cli:render",
}


def rgb_option(low: float | None = None, high: float | None = None, low_open: bool = False):
    """A click callback reading "x" or "r,g,b" as three floats within [low, high]
    (``low_open``: (low, high]), for colour options such as --ks and --albedo."""
    def parse(ctx, param, value):
        if value is None:
            return None
        try:
            v = [float(x) for x in value.split(",")]
        except ValueError:
            raise click.BadParameter(f"expected a number or R,G,B, got {value!r}")
        if len(v) not in (1, 3):
            raise click.BadParameter(f"expected a number or R,G,B, got {value!r}")
        too_low = low is not None and (min(v) <= low if low_open else min(v) < low)
        if too_low or (high is not None and max(v) > high):
            lo = "(" if low_open else "["
            raise click.BadParameter(f"expected values in {lo}{low}, {high}], got {value!r}")
        return tuple(v * 3 if len(v) == 1 else v)
    return parse


def lobes_option(f):
    """``--lobes auto|1..4``: lobes of the fitter's shape prior (fitter.partial)."""
    def parse(ctx, param, value):
        if value == "auto":
            return value
        try:
            k = int(value)
        except ValueError:
            k = 0
        if not 1 <= k <= 4:
            raise click.BadParameter(f"expected 'auto' or an integer 1-4, got {value!r}")
        return k
    return click.option("--lobes", default="auto", show_default=True, callback=parse,
                        help="GGX lobes of the shape prior and fallback: 1-4, or auto (1 or 2 "
                             "per texel, whichever the data support)")(f)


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


def main(argv=None):
    """Entry point: a clear one-line error and exit status 2 for bad input files."""
    from .heap import keep_freed_memory

    keep_freed_memory()       # the fit's large temporaries would page-fault on every iteration
    try:
        cli.main(args=argv, standalone_mode=False)
    except FormatError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        sys.exit(130)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except SystemExit:
        raise
    return 0
