"""The round trip's pictures (matplotlib, Agg): image comparisons with error maps, NDF
hemisphere plots (the projected disc x = sin θ cos φ, y = sin θ sin φ, on a log scale;
unobserved bins hatched in grey), BRDF slices, parameter maps (k_s, η, albedo, the
anisotropy direction from the NDF's second moment, coverage) and a PSNR bar chart."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from microfacet.files import write_atomic
from microfacet.grid import NDFGrid

from .metrics import display_scale, material_anisotropy, tonemap


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    write_atomic(path, lambda f: fig.savefig(f, dpi=fig.dpi, format="png", bbox_inches="tight"))
    _plt().close(fig)
    return Path(path)


def comparison_figure(path, images: dict[str, np.ndarray], reference: str, title: str,
                      metrics: dict | None = None, error_gain: float = 4.0) -> Path:
    """A row of tone-mapped images (reference first) and a row of |error| × gain maps."""
    plt = _plt()
    names = [reference] + [n for n in images if n != reference]
    ref = images[reference]
    s = display_scale(ref)
    fig, ax = plt.subplots(2, len(names), figsize=(2.3 * len(names), 4.9), dpi=90, squeeze=False)
    for j, n in enumerate(names):
        ax[0, j].imshow(tonemap(images[n], s), interpolation="nearest")
        lab = n
        if metrics and n in metrics:
            lab += f"\n{metrics[n]['psnr']:.1f} dB"
        ax[0, j].set_title(lab, fontsize=9)
        err = np.abs(images[n] - ref).mean(-1) * s
        ax[1, j].imshow(err, cmap="inferno", vmin=0.0, vmax=1.0 / error_gain, interpolation="nearest")
        ax[1, j].set_title("|error|" if n != reference else f"error scale: ×{error_gain:g}", fontsize=8)
        for a in ax[:, j]:
            a.set_xticks([]), a.set_yticks([])
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def brdf_slices_figure(path, slices: dict, view_theta: float, title: str) -> Path:
    """Line plots of :func:`material_roundtrip.compare.brdf_slices`: the mirror configuration over θ
    (the rig's view polar angle ``view_theta`` dashed), then one panel per fixed θ_o."""
    plt = _plt()
    planes = slices["plane_of_incidence"]
    fig, ax = plt.subplots(1, 1 + len(planes), figsize=(3.2 * (1 + len(planes)), 3.0), dpi=90,
                           squeeze=False)
    ax = ax[0]
    for n, v in slices["mirror"].items():
        ax[0].plot(slices["theta_deg"], v, label=n)
    ax[0].axvline(view_theta, color="0.5", ls="--", lw=0.8)
    ax[0].set(xlabel="θ_i = θ_o (deg)", title="mirror configuration")
    for a, (t, curves) in zip(ax[1:], planes.items()):
        for n, v in curves.items():
            if n != "theta_i_deg":
                a.plot(curves["theta_i_deg"], v, label=n)
        a.set(xlabel="θ_i (deg; < 0: mirror side)", title=f"plane of incidence, θ_o = {t}°")
    first = next(iter(slices["mirror"]))         # the reference method (the ground truth)
    ref = np.concatenate([slices["mirror"][first]] + [c[first] for c in planes.values()])
    lo = max(ref[ref > 0].min() / 20.0, 1e-30) if np.any(ref > 0) else None
    for a in ax:
        a.set_yscale("log")
        a.set_ylim(bottom=lo)       # the reference's range: a lobe falling to 1e-15 would hide it
        a.tick_params(labelsize=7, which="both")
    ax[0].set_ylabel("f (1/sr)")
    ax[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def ndf_disc(grid: NDFGrid, table, n: int = 129) -> np.ndarray:
    """The NDF on the projected disc (x, y) = (sin θ cos φ, sin θ sin φ); NaN outside."""
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    r2 = x * x + y * y
    z = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    h = np.stack([x, y, z], -1)
    d = grid.evaluate(np.asarray(table, np.float64), h)
    return np.where(r2 < 1.0, d, np.nan)


def ndf_figure(path, grid: NDFGrid, rows: list[tuple[str, dict]], title: str) -> Path:
    """NDF hemisphere plots. ``rows``: (texel label, {panel title: (table, hatched mask
    or None)}); all panels of a row share one log colour scale over three decades, whose
    top is the first panel's maximum (the ground truth where there is one), so a
    spurious spike elsewhere saturates instead of darkening the row."""
    plt = _plt()
    ncol = max(len(p) for _, p in rows)
    fig, ax = plt.subplots(len(rows), ncol, figsize=(2.4 * ncol, 2.4 * len(rows)), dpi=90,
                           squeeze=False)
    for i, (label, panels) in enumerate(rows):
        vals = [ndf_disc(grid, t) for t, _ in panels.values()]
        top = float(np.nanmax(vals[0]))
        top = top if top > 0 else max(float(np.nanmax(v)) for v in vals)
        lo = top * 1e-3
        for j, ((name, (table, unobserved)), v) in enumerate(zip(panels.items(), vals)):
            a = ax[i, j]
            a.imshow(np.log10(np.clip(v, lo, top)), cmap="viridis", vmin=np.log10(lo),
                     vmax=np.log10(top), origin="lower", extent=(-1, 1, -1, 1))
            if unobserved is not None:
                m = ndf_disc(grid, np.asarray(unobserved, np.float64))
                a.contourf(np.linspace(-1, 1, m.shape[1]), np.linspace(-1, 1, m.shape[0]),
                           np.nan_to_num(m), levels=[0.5, 1.5], colors="none", hatches=["///"])
                a.contour(np.linspace(-1, 1, m.shape[1]), np.linspace(-1, 1, m.shape[0]),
                          np.nan_to_num(m), levels=[0.5], colors="white", linewidths=0.8)
            a.set_title(f"{label}: {name}" if j == 0 else name, fontsize=8)
            a.set_xticks([]), a.set_yticks([])
        for j in range(len(panels), ncol):
            ax[i, j].axis("off")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def maps_figure(path, materials: dict, title: str) -> Path:
    """k_s, η, albedo, anisotropy direction (hue = angle, brightness = strength) and
    coverage per material (one row each)."""
    plt = _plt()
    from matplotlib.colors import hsv_to_rgb

    cols = ["k_s", "η", "albedo", "anisotropy direction", "coverage"]
    fig, ax = plt.subplots(len(materials), len(cols), figsize=(2.5 * len(cols), 2.5 * len(materials)),
                           dpi=90, squeeze=False)
    ks_top = max(float(np.max(m.ks)) for m in materials.values()) or 1.0
    eta_lo = min(float(np.min(m.eta)) for m in materials.values())
    eta_hi = max(float(np.max(m.eta)) for m in materials.values())
    for i, (name, m) in enumerate(materials.items()):
        angle, strength = material_anisotropy(m)
        hsv = np.stack([angle / np.pi, np.ones_like(angle), np.clip(strength / 0.25, 0, 1)], -1)
        panels = [(np.clip(m.ks / ks_top, 0, 1), None, None),
                  (m.eta, "magma", (eta_lo, max(eta_hi, eta_lo + 1e-3))),
                  (np.clip(m.albedo, 0, 1) ** (1 / 2.2), None, None),
                  (hsv_to_rgb(hsv), None, None),
                  (m.coverage, "gray", (0.0, 1.0))]
        for j, (img, cmap, lim) in enumerate(panels):
            a = ax[i, j]
            im = a.imshow(img, cmap=cmap, vmin=None if lim is None else lim[0],
                          vmax=None if lim is None else lim[1], interpolation="nearest")
            if cmap is not None:
                fig.colorbar(im, ax=a, fraction=0.046, pad=0.04)
            a.set_title(f"{name}: {cols[j]}" if j == 0 else cols[j], fontsize=8)
            a.set_xticks([]), a.set_yticks([])
    fig.suptitle(title + f"  (k_s shown ÷ {ks_top:.3g}; direction hue 0→π, dark = isotropic)",
                 fontsize=9)
    return _save(fig, path)


def psnr_bar_figure(path, table: dict[str, dict[str, float]], title: str) -> Path:
    """Grouped bars: one group per comparison (rows of ``table``), one bar per method."""
    plt = _plt()
    groups = list(table)
    methods = list(dict.fromkeys(m for g in groups for m in table[g]))
    fig, ax = plt.subplots(figsize=(1.2 + 1.3 * len(groups), 3.2), dpi=90)
    width = 0.8 / max(len(methods), 1)
    for k, m in enumerate(methods):
        v = [min(table[g].get(m, np.nan), 99.0) for g in groups]
        ax.bar(np.arange(len(groups)) + (k - (len(methods) - 1) / 2) * width, v, width, label=m)
    ax.set_xticks(np.arange(len(groups)), groups, rotation=20, fontsize=8)
    ax.set_ylabel("PSNR (dB)")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


