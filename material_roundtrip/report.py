"""The round trip's report: ``report.json`` (every number) and ``index.html`` (a static page
of tables and the figures of :mod:`.figures`)."""
from __future__ import annotations

import html
import json
from pathlib import Path
from string import Template

import numpy as np

from fitter.eta_pool import pooled_eta_lines
from microfacet.files import write_text_atomic

from .export_stage import export_section

TEMPLATE = Path(__file__).with_name("report_template.html")


def _fmt(v):
    if v is None:
        return "–"
    if isinstance(v, float):
        return "∞" if v == float("inf") else f"{v:.4g}" if abs(v) < 1 else f"{v:.2f}"
    return html.escape(str(v))


def html_table(rows: dict[str, dict], columns: list[str]) -> str:
    """An HTML table: one row per entry of ``rows``, one cell per column."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in [""] + columns)
    body = []
    for name, r in rows.items():
        cells = []
        for c in columns:
            v = r.get(c)
            cells.append(f"<td>{_fmt(v)}</td>")
        body.append(f"<tr><th>{html.escape(name)}</th>{''.join(cells)}</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if np.isfinite(x) else ("inf" if x > 0 else "-inf" if x < 0 else None)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def write_json(path, data: dict) -> Path:
    return write_text_atomic(path, json.dumps(_json_safe(data), indent=2) + "\n")


def write_html(folder, title: str, sections: list[tuple[str, str, list[tuple[str, str]]]]) -> Path:
    """``index.html`` in ``folder``: sections of (heading, html text, [(png, caption)])."""
    folder = Path(folder)
    parts = []
    for heading, text, figures in sections:
        figs = "".join(f'<figure><img src="{html.escape(str(Path(p).relative_to(folder)))}" '
                       f'alt="{html.escape(c)}"><figcaption>{html.escape(c)}</figcaption></figure>'
                       for p, c in figures)
        parts.append(f"<section><h2>{html.escape(heading)}</h2>{text}{figs}</section>")
    page = Template(TEMPLATE.read_text()).substitute(title=html.escape(title), body="\n".join(parts))
    return write_text_atomic(folder / "index.html", page)


def psnr_table(summary: dict) -> dict:
    """{method: {"held-out lights": dB, "<view>": dB, ..., "views mean": dB}}."""
    out = {}
    for n, v in summary["held_out_lights"].items():
        out.setdefault(n, {})["held-out lights"] = v["psnr"]
    for key, mm in summary.get("views", {}).items():
        for n, v in mm.items():
            out.setdefault(n, {})[key] = v["psnr"]
    for n, row in out.items():
        views = [v for k, v in row.items() if k != "held-out lights"]
        if views:
            row["views mean"] = float(np.mean(views))
    return out


def noise_floor_line(summary: dict) -> str:
    """The views' noise floor (see :func:`_render`) as one line of text; empty without views."""
    floor = summary.get("views_noise_floor")
    if not floor:
        return ""
    c = summary["config"]
    return (f"noise floor of the views (ground truth at {c['spp']} spp against its {c['reference_spp']}-spp "
            f"reference): " + ", ".join(f"{k} {v['psnr']:.1f}" for k, v in floor.items()))


def reciprocity_line(summary: dict) -> str:
    """The ground truth's reciprocity (:func:`.ground_truth.reciprocity`) as one line of
    text; empty where the summary has none."""
    rec = summary.get("ground_truth_reciprocity")
    if not rec:
        return ""
    return ("ground truth's reciprocity, one direction within 60° and the other in each band: median "
            "|f(i,o) − f(o,i)| / (f(i,o) + f(o,i)), and camera-in-band over light-in-band: "
            + "; ".join(f"{k}°: {v['asymmetry']:.3f}, {v['camera_over_light']:.2f}" for k, v in rec.items()))


def format_table(table: dict) -> str:
    """The summary table as aligned text (methods as rows)."""
    cols = list(dict.fromkeys(c for r in table.values() for c in r))
    w0 = max(len(n) for n in table) + 2
    head = "method".ljust(w0) + "".join(c.rjust(max(len(c), 8) + 2) for c in cols)
    lines = [head, "-" * len(head)]
    for n, r in table.items():
        lines.append(n.ljust(w0) + "".join((f"{r[c]:.2f}" if c in r else "–").rjust(max(len(c), 8) + 2)
                                           for c in cols))
    return "\n".join(lines)


def _flags_html(summary: dict) -> str:
    """What the fit could not determine: texels per flag (docs/material-folder.md)."""
    flags = {k: v for k, v in summary.get("fit_flags", {}).items() if v}
    r = summary.get("fit_residual_percentiles_50_95")
    res = "" if r is None else (f" The fit's relative residual on each texel's own samples: median {r[0]:.3g}, "
                                f"95th percentile {r[1]:.3g}.")
    limits = "".join(f"<p>Not determined by the data: {html.escape(u)}.</p>"
                     for u in summary.get("fit_undetermined", []))
    if not flags:
        return f"<p>No texel is flagged: every fitted value came out physical.{res}</p>{limits}"
    return (f"<p>Texels flagged by the fit (quality.exr in the material folder):{res}</p>"
            + html_table({"texels": flags}, list(flags)) + limits)


def _per_camera_html(summary: dict, cols: list[str]) -> str:
    """The held-out lights camera by camera (``held_out_lights_per_camera``, several
    cameras only): one row per camera and method; empty with one camera."""
    per = summary.get("held_out_lights_per_camera")
    if not per:
        return ""
    rows = {f"{cam}: {n}": v for cam, mm in per.items() for n, v in mm.items()}
    return ("<p>The held-out lights camera by camera (a held-out light is held out for every "
            "camera; each camera's images seen from that camera):</p>"
            + html_table(rows, cols + ["images"]))


def write_report(out: Path, summary: dict, figures: dict) -> None:
    """report.json and index.html in ``out``."""
    write_json(out / "report.json", summary)
    table = summary["psnr_table"]
    cols = list(dict.fromkeys(c for r in table.values() for c in r))
    best = {c: max((r.get(c, -np.inf), n) for n, r in table.items())[1] for c in cols}
    cams = summary.get("cameras")
    cams = (f" (images of {len(cams)} cameras, {', '.join(map(str, cams))}: a held-out light is held out "
            f"for every camera)" if cams else "")
    intro = (f"<p>Ground truth: <code>{summary['ground_truth']}</code> ({summary['ground_truth_name']}); "
             f"{summary['texels'][0]}×{summary['texels'][1]} texels; {summary['lights']['fit']} lights fitted, "
             f"{summary['lights']['held_out']} held out{cams}. PSNR in dB (peak = the ground truth's maximum); "
             f"best per column: {', '.join(f'{c}: {b}' for c, b in best.items())}.</p>")
    line = html.escape(reciprocity_line(summary))
    if line:
        intro += (f"<p>{line[0].upper() + line[1:]}. Every method is reciprocal, so "
                  f"views from where the ground truth is not are predicted from the swapped "
                  f"configuration.</p>")
    sections = [("Summary: PSNR (dB) against the ground truth", intro + html_table(table, cols)
                 , figures.get("psnr", []))]
    held = summary["held_out_lights"]
    cols = ["psnr", "psnr_min", "psnr_pooled", "rel_rmse", "ssim"]
    sections.append(("Held-out lights (texel space)",
                     html_table(held, cols) + _per_camera_html(summary, cols)
                     + "<p>For reference, the same metrics on an equal number of the lights the fits "
                       "used:</p>" + html_table(summary["fit_lights"], cols),
                     figures["lights"]))
    if "views" in summary:
        rows = {f"{k}: {n}": v for k, mm in summary["views"].items() for n, v in mm.items()}
        rows.update({f"{k}: noise floor": v for k, v in summary["views_noise_floor"].items()})
        cfg = summary["config"]
        sections.append(("Novel views (Mitsuba)", html_table(rows, ["psnr", "rel_rmse", "ssim"])
                         + f"<p>Noise floor: the ground truth rendered like the methods ({cfg['spp']} spp, "
                           f"their seed) against the reference ({cfg['reference_spp']} spp, its own seed). "
                           f"Differences between methods well above it are differences of the BSDFs, "
                           f"not of Monte Carlo noise.</p>", figures["views"]))
    if "export" in summary:
        sections.append(export_section(summary, html_table))
    nd = ""
    if "ndf_errors" in summary:
        nd = html_table({"fit vs ground truth": summary["ndf_errors"]}, list(summary["ndf_errors"]))
    sections.append(("NDFs", nd, figures["ndf"]))
    sections.append(("BRDF slices", "", figures.get("slices", [])))
    eta = summary["fit_eta"]
    pooled = "".join(f" {line}." for line in pooled_eta_lines(summary["fit"].get("pooled_eta")))
    dic = summary.get("fit_dictionary")
    dic = ("" if dic is None else f" The fit is written as a dictionary of {dic['atoms']} canonical NDFs with a "
           f"per-texel index and rotation (fit --dictionary), {dic['relative_error']:.1%} relative error "
           f"against its per-texel tables.")
    sections.append(("Parameter maps", f"<p>Mean coverage of the fit {summary['coverage_mean']:.3f}; fitted η "
                     f"(5th/50th/95th percentile) {', '.join(f'{v:.3g}' for v in eta['percentiles_5_50_95'])}, "
                     f"{eta['fraction_below_1.1']:.0%} of the texels below 1.1 (where the normalised Fresnel "
                     f"term rises steeply towards grazing angles).{pooled}{dic}</p>" + _flags_html(summary),
                     figures["maps"]))
    tim = html_table({"seconds": summary["timings_s"]}, list(summary["timings_s"]))
    sections.append(("Timings", tim, []))
    write_html(out, f"Round trip: {summary['ground_truth_name']}", sections)
