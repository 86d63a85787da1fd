"""From a capture folder to a material folder: per-texel partial NDFs (docs/method.md §5) and
their completion by example-based microfacet synthesis (docs/method.md §6)."""
