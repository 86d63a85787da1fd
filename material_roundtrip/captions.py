"""The report's figure captions, kept apart from the code that makes the figures."""

#: How each lighting is named in figure titles, and in captions.
LIGHTING = {"envmap": "the environment map", "point": "a point light"}
LIGHTING_CAPTION = {"envmap": "the procedural environment map", "point": "a point light"}

HELD_OUT_LIGHT = ("Held-out light {file} (not used by any fit), radiance of every texel; top: images "
                  "with PSNR, bottom: |error| ×4.")

NOVEL_VIEW = ("Novel view: the material on a {shape} under {lighting}, rendered in Mitsuba "
              "({config.resolution}², {config.spp} spp, the ground truth {config.reference_spp} spp); "
              "top: ground truth, fit and baselines with PSNR (on the object's pixels); bottom: |error| ×4.")

BRDF_SLICES = ("The BRDF (luminance) of the centre texel along two kinds of curve, in the plane of the "
               "rig's camera azimuth. Left: the mirror configuration θ_i = θ_o = θ, where the specular "
               "peak sits; the rig's camera sees it only near θ = {view_theta:.0f}° (dashed), elsewhere "
               "each model extrapolates with its own form (the microfacet models with 1/(4σ(i)σ(o)), "
               "Ward with 1/√(cos θ_i cos θ_o)). Right: the plane of incidence at fixed θ_o over θ_i "
               "(negative: the mirror side).")

NDFS = ("NDF hemisphere plots (x = sin θ cos φ, y = sin θ sin φ, log colour scale per row): ground "
        "truth, the partial NDF with its unobserved bins hatched, the NDF completed by synthesis with "
        "the synthesised bins hatched, and the GGX baseline's NDF.")

MAPS = ("Maps of k_s, η, albedo, the anisotropy direction (hue: direction of the NDF's widest spread, "
        "0→π; brightness: strength) and coverage (fraction of NDF bins observed) for the ground truth, "
        "the fit and the GGX baseline.")

PSNR = "PSNR (dB) of each method against the ground truth, per comparison."
