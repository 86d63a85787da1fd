"""From a capture folder to a material folder (docs/fitting.md): BRDF samples
(:mod:`.samples`), the per-texel partial fit (:mod:`.partial` with :mod:`.prior`,
:mod:`.splat`, :mod:`.sigma`, :mod:`.diffuse`, :mod:`.eta_search`; docs/method.md §5), η
pooled per material (:mod:`.eta_pool`), the fit's quality (:mod:`.quality`), synthesis
(:mod:`.synthesis` and the modules it names; docs/method.md §6), the dictionary output
(:mod:`.dictionary`), the analytic baselines (:mod:`.baselines`) and the pipeline of
chunks, checkpoints and workers (:mod:`.pipeline`)."""
