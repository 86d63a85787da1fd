"""From a capture folder to a material folder: per-texel partial NDFs (method.md §5) and
their completion by example-based microfacet synthesis (method.md §6)."""
