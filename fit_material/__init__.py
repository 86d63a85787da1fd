"""The ``fit-material`` command line: thin click commands over the library layers below
(:mod:`microfacet`, :mod:`mitsuba_plugin`, :mod:`rig`, :mod:`fitter`,
:mod:`material_roundtrip`). ``docs/cli.md`` documents every command and option."""
