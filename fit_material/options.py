"""Options shared by several ``fit-material`` commands."""
from __future__ import annotations

import click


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
    """``--lobes auto|1..4``: lobes of the fitter's shape prior (fitter.prior)."""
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
