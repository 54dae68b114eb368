"""Writing an :class:`~reconstruct.accuracy.AccuracyReport`: ``accuracy.json``, a self-contained
``accuracy.html`` (matplotlib figures embedded as base64 PNG, no external files), and the text table
the command prints.

Figures (Agg backend, headless): the deviation from the fitted surface on the unrolled surface
(azimuth x axial height; a sphere: azimuth x elevation) and on the object in 3D, the deviation
histogram (fitted, nominal and true surface), the radius profile along the axis with the fitted and
nominal lines, the coverage map, and with per-point sigmas the observed error against the predicted one.
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path

import numpy as np

from calib.errors import FabScanError
from calib.fileformat import write_json_atomic
from reconstruct.accuracy import AccuracyReport, DeviationStats, Verdict

__all__ = ["write_report", "write_json", "write_html", "report_html", "format_report", "report_figures",
           "format_verdict", "write_verdict"]

_MAX_PLOT_POINTS = 30_000


def write_report(report: AccuracyReport, out_dir: Path | str, *, html_report: bool = True) -> dict[str, Path]:
    """Write ``accuracy.json`` (and ``accuracy.html``) into ``out_dir`` (created); returns their paths."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FabScanError(f"cannot create {out}: {e.strerror}") from None
    paths = {"json": write_json(report, out / "accuracy.json")}
    if html_report:
        paths["html"] = write_html(report, out / "accuracy.html")
    return paths


def write_json(report: AccuracyReport, path: Path | str) -> Path:
    """``fabscan.accuracy/1`` JSON, written atomically."""
    write_json_atomic(path, report.to_dict())
    return Path(path)


def write_html(report: AccuracyReport, path: Path | str) -> Path:
    """The self-contained HTML report, written atomically."""
    from reconstruct.export import atomic_write_bytes

    return atomic_write_bytes(path, report_html(report).encode("utf-8"))


# ---------------------------------------------------------------- text


def _f(v: float | None, nd: int = 3) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def _flag(ok: bool | None) -> str:
    return {True: "yes", False: "NO", None: "—"}[ok]


def _dimension_rows(report: AccuracyReport) -> list[list[str]]:
    rows = []
    for c in report.dimensions:
        rows.append([c.name, _f(c.nominal), _f(c.fitted), _f(c.sigma, 4), _f(c.error), _f(c.tolerance, 2),
                     _flag(c.within_tolerance), c.note])
    return rows


def _deviation_rows(report: AccuracyReport) -> list[list[str]]:
    def row(name: str, s: DeviationStats) -> list[str]:
        return [name, str(s.n), _f(s.mean_mm), _f(s.rms_mm), _f(s.p95_mm), _f(s.max_mm), _f(s.robust_sigma_mm),
                str(s.n_outliers)]

    rows = [row("points to fitted surface", report.deviation_fitted),
            row("points to nominal surface (fitted pose)", report.deviation_nominal)]
    t = report.truth
    if t is not None:
        if t.mesh_to_truth is None:  # a mesh's samples: the mesh row says it
            rows.append(row("points to true surface" + ("" if t.signed else " (unsigned)"), t.points))
        if t.mesh_to_truth is not None:
            rows.append(row("mesh to true surface", t.mesh_to_truth))
        if t.truth_to_mesh is not None:
            rows.append(row("true surface to mesh", t.truth_to_mesh))
    return rows


_DEV_HEAD = ["deviation (mm)", "n", "mean", "RMS", "P95 |d|", "max |d|", "robust σ", "outliers"]
_DIM_HEAD = ["dimension", "nominal", "fitted", "1σ", "error", "tol", "within", "note"]


def _text_table(head: list[str], rows: list[list[str]]) -> str:
    w = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    line = lambda r: "  ".join(str(c).ljust(w[i]) if i == 0 or i == len(r) - 1 else str(c).rjust(w[i]) for i, c in enumerate(r))
    return "\n".join([line(head), "  ".join("-" * x for x in w), *(line(r) for r in rows)])


def format_report(report: AccuracyReport) -> str:
    """The report as the printed tables (plain text)."""
    ref, f = report.reference, report.fit
    ok = report.within_tolerance
    verdict = {True: "all dimensions within tolerance", False: "OUT OF TOLERANCE", None: "no tolerance stated"}[ok]
    src = report.scan.path or "points"
    parts = [f"{ref.name or ref.type} ({ref.type}, tolerance {_f(ref.tolerance_mm, 2)} mm) from {src}: "
             f"{len(report.scan.points)} {'surface samples of a mesh' if report.scan.kind == 'mesh' else 'points'}, "
             f"{int(f.inliers.sum())} inliers — {verdict}",
             "", _text_table(_DIM_HEAD, _dimension_rows(report)),
             "", _text_table(_DEV_HEAD, _deviation_rows(report))]
    cov = report.coverage.fractions
    parts += ["", "coverage: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in cov.items())]
    if report.truth is not None:
        t = report.truth
        s = f"truth: Hausdorff points→truth {_f(t.hausdorff_points_mm)} mm"
        if t.hausdorff_mesh_mm is not None:
            s += f", mesh↔truth {_f(t.hausdorff_mesh_mm)} mm"
        parts.append(s)
    if report.honesty is not None:
        h = report.honesty
        parts.append(f"honesty (against the {h.against}): observed RMS error {_f(h.observed_rms_mm, 4)} mm against "
                     f"predicted RMS σ {_f(h.predicted_rms_mm, 4)} mm, ratio {h.rms_error_ratio:.2f}; RMS(error/σ) = "
                     f"{h.rms_ratio:.2f}, robust {h.robust_ratio:.2f}, {100 * h.within_2sigma:.1f}% within 2σ "
                     f"(95.4% if honest)")
        for part in (h.per_point, h.shared):
            if part is not None:
                parts.append(f"  {part.part} part: observed RMS {_f(part.observed_rms_mm, 4)} mm, predicted RMS σ "
                             f"{_f(part.predicted_rms_mm, 4)} mm, RMS(observed/σ) = {part.ratio:.2f}"
                             + (" (one draw of the calibration: scatters from scan to scan)" if part.part == "shared" else ""))
    if report.mesh is not None:
        m = report.mesh
        parts.append(f"mesh: watertight {_flag(m.watertight)}, volume {m.volume_mm3:.0f} mm³ vs nominal "
                     f"{m.nominal_volume_mm3:.0f} mm³ ({m.volume_error_percent:+.2f}%)")
    parts += [f"note: {n}" for n in f.notes]
    parts += [f"warning: {w}" for w in report.warnings]
    return "\n".join(parts)


def format_verdict(verdict: Verdict) -> str:
    """Points and mesh side by side (plain text): one row per dimension and surface figure, each input's
    value, error and whether it is within tolerance; the mesh's measured and filled area; the verdict."""
    names = list(verdict.inputs)
    head = ["", "nominal", "tol"]
    for k in names:
        head += [k, "error", "within"]
    rows = []
    for r in verdict.rows:
        row = [r.name, _f(r.nominal), _f(r.tolerance, 2)]
        for k in names:
            row += [_f(r.values.get(k)), "" if r.name.startswith(("truth_", "surface_")) else _f(r.errors.get(k)),
                    _flag(r.within.get(k)) if r.within.get(k) is not None else ""]
        rows.append(row)
    tol = "no tolerance stated" if verdict.tolerance_mm is None else f"tolerance {verdict.tolerance_mm:g} mm"
    out = [f"points and mesh against {verdict.reference} ({tol}):", "", _text_table(head, rows)]
    a = verdict.mesh_area
    if a:
        total = a["measured_mm2"] + a["filled_mm2"]
        out += ["", f"mesh area: {a['measured_mm2']:.0f} mm² measured, {a['filled_mm2']:.0f} mm² filled "
                    f"({100 * a['filled_mm2'] / total:.1f} % of the mesh never measured: closed holes and caps)"]
    for k in names:
        state = {True: "within tolerance", False: "OUT OF TOLERANCE", None: "not judged"}[verdict.ok[k]]
        out.append(f"{k}: {state}" + (f" — {'; '.join(verdict.reasons[k])}" if verdict.reasons[k] else ""))
    out.append(verdict.summary())
    return "\n".join(out)


def write_verdict(verdict: Verdict, path: Path | str) -> Path:
    """``verdict.json`` (``fabscan.verdict/1``), written atomically."""
    write_json_atomic(path, verdict.to_dict())
    return Path(path)


# ---------------------------------------------------------------- figures


def _subsample(n: int, k: int = _MAX_PLOT_POINTS, seed: int = 0) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, k, replace=False))


def _dev_limit(report: AccuracyReport) -> float:
    d = report.deviation_fitted
    return float(max(3 * d.robust_sigma_mm, d.p95_mm, 1e-3))


def _png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def report_figures(report: AccuracyReport) -> dict[str, str]:
    """The report's figures, as base64 PNGs by name (``deviation_map``, ``deviation_3d``,
    ``histogram``, ``profile``, ``coverage``, and ``honesty`` when sigmas are known)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    pts = report.scan.points
    f = report.fit
    d = f.residuals
    lim = _dev_limit(report)
    norm = TwoSlopeNorm(vcenter=0.0, vmin=-lim, vmax=lim)
    cmap = "RdBu_r"
    idx = _subsample(len(pts))
    c = f.solid.surface_coords(pts)
    figs: dict[str, str] = {}
    sphere = f.type == "sphere"

    # deviation on the unrolled surface (and the top cap seen from above)
    has_top = not sphere and f.top_seen
    fig, axes = plt.subplots(1, 2 if has_top else 1, figsize=(11 if has_top else 9, 4.2),
                             gridspec_kw={"width_ratios": [3, 1]} if has_top else None, squeeze=False)
    ax = axes[0, 0]
    az = np.degrees(c["azimuth"][idx])
    if sphere:
        y = 90.0 - np.degrees(c["polar"][idx])
        ax.set_ylabel("elevation from the centre (°)")
        m = np.ones(len(idx), bool)
    else:
        y = c["s"][idx]
        ax.set_ylabel("height along the axis (mm)")
        m = f.part[idx] == 1
    sc = ax.scatter(az[m], y[m], c=d[idx][m], s=2, cmap=cmap, norm=norm, linewidths=0, rasterized=True)
    ax.set_xlim(-180, 180)
    ax.set_xlabel("azimuth about the axis (°)")
    ax.set_title("deviation from the fitted surface, unrolled" + ("" if sphere else " (side)"))
    if has_top:
        ax2 = axes[0, 1]
        mt = f.part[idx] == 2
        q = f.solid.to_object(pts[idx][mt])
        ax2.scatter(q[:, 0], q[:, 1], c=d[idx][mt], s=2, cmap=cmap, norm=norm, linewidths=0, rasterized=True)
        rt = f.solid.radii_height[1]
        t = np.linspace(0, 2 * np.pi, 200)
        ax2.plot(rt * np.cos(t), rt * np.sin(t), "k-", lw=0.6)
        ax2.set_aspect("equal")
        ax2.set_title("top cap, from above")
        ax2.set_xlabel("x (mm)")
    fig.colorbar(sc, ax=axes.ravel().tolist(), label="signed deviation (mm, + outside)", shrink=0.9)
    figs["deviation_map"] = _png(fig)

    # 3D scatter
    fig = plt.figure(figsize=(6.5, 6))
    ax = fig.add_subplot(projection="3d")
    i3 = _subsample(len(pts), 15_000, 1)
    ax.scatter(pts[i3, 0], pts[i3, 1], pts[i3, 2], c=d[i3], s=1.5, cmap=cmap, norm=norm, linewidths=0, rasterized=True)
    span = (pts[i3].max(axis=0) - pts[i3].min(axis=0)).max() / 2
    mid = (pts[i3].max(axis=0) + pts[i3].min(axis=0)) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_zlim(max(mid[2] - span, -1), mid[2] + span)
    ax.set_xlabel("x (mm)"), ax.set_ylabel("y (mm)"), ax.set_zlabel("z (mm)")
    ax.set_title("deviation on the object (turntable frame)")
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.6, label="mm")
    figs["deviation_3d"] = _png(fig)

    # histogram
    fig, ax = plt.subplots(figsize=(8, 4))
    hl = max(lim * 1.5, float(np.percentile(np.abs(report.residual_nominal), 99)) if report.residual_nominal is not None else lim)
    bins = np.linspace(-hl, hl, 121)
    ax.hist(np.clip(d, -hl, hl), bins=bins, histtype="stepfilled", alpha=0.45, label="to fitted surface", color="C0")
    if report.residual_nominal is not None:
        ax.hist(np.clip(report.residual_nominal, -hl, hl), bins=bins, histtype="step", lw=1.4,
                label="to nominal surface", color="C1")
    if report.truth_error is not None:
        ax.hist(np.clip(report.truth_error, -hl, hl), bins=bins, histtype="step", lw=1.4,
                label="to true surface", color="C2")
    s = f.robust_sigma_mm
    if s > 0:
        x = np.linspace(-hl, hl, 400)
        ax.plot(x, len(d) * (bins[1] - bins[0]) * np.exp(-x * x / (2 * s * s)) / (s * math.sqrt(2 * math.pi)),
                "k--", lw=0.8, label=f"Gaussian, σ = {s:.3f} mm")
    tol = report.reference.tolerance_mm
    if tol is not None and tol < hl:
        for v in (-tol, tol):
            ax.axvline(v, color="0.4", lw=0.8, ls=":")
    ax.set_xlabel("signed deviation (mm); dotted: ± tolerance")
    ax.set_ylabel("points")
    ax.legend(fontsize=8)
    ax.set_title("deviation histogram (ends clipped)")
    figs["histogram"] = _png(fig)

    # radius profile along the axis: absolute (left) and against the nominal (right), where the
    # hundredths of a millimetre show
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1, 2]})
    nom = report.nominal_solid
    tol = report.reference.tolerance_mm
    if sphere:
        x = 90.0 - np.degrees(c["polar"])
        rad = c["rho"]
        e = np.linspace(-90, 90, 61)
        fit_x, fit_r = np.array([-90.0, 90.0]), np.full(2, f.dims["radius_mm"])
        nom_r = lambda xx: np.full_like(xx, nom.dims["radius_mm"], dtype=float)  # noqa: E731
        sel = np.ones(len(pts), bool)
        xlabel, ylabel = "elevation from the centre (°)", "distance from the centre (mm)"
        lab_fit = f"fitted r = {f.dims['radius_mm']:.3f} mm"
        lab_nom = f"nominal r = {nom.dims['radius_mm']:g} mm"
    else:
        x, rad = c["s"], c["r"]
        rb, rt, h = f.solid.radii_height
        nb, nt, nh = nom.radii_height
        e = np.linspace(0, h, max(10, int(h)) + 1)
        fit_x, fit_r = np.array([0.0, h]), np.array([rb, rt])
        nom_r = lambda xx: nb + (nt - nb) * np.asarray(xx, float) / nh  # noqa: E731
        sel = f.part == 1
        xlabel, ylabel = "height along the fitted axis (mm)", "distance from the axis (mm)"
        lab_fit = f"fitted: {rb:.3f} mm at 0 → {rt:.3f} mm at {h:.2f} mm"
        lab_nom = f"nominal: {nb:g} → {nt:g} mm"
    xx, med = _binned_median(x[sel], rad[sel], e)
    isel = idx[sel[idx]]
    ax.scatter(x[isel], rad[isel], s=1, color="0.6", alpha=0.4, rasterized=True, label="points")
    ax.plot(fit_x, fit_r, color="C3", lw=1.2, label=lab_fit)
    ax.plot(fit_x, nom_r(fit_x), "k--", lw=1, label=lab_nom)
    ax.set_xlabel(xlabel), ax.set_ylabel(ylabel)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("radius profile")
    ax2.scatter(x[isel], rad[isel] - nom_r(x[isel]), s=1, color="0.6", alpha=0.3, rasterized=True, label="points")
    ax2.plot(xx, med - nom_r(xx), "C0.-", ms=3, lw=0.8, label="median per bin")
    ax2.plot(fit_x, fit_r - nom_r(fit_x), color="C3", lw=1.5, label="fitted")
    ax2.axhline(0.0, color="k", ls="--", lw=1, label="nominal")
    if tol is not None:
        ax2.axhspan(-tol, tol, color="C2", alpha=0.08, label=f"± tolerance {tol:g} mm")
    spread = max(float(np.nanmax(np.abs(med - nom_r(xx)))) if len(xx) else 0.0, 3 * f.robust_sigma_mm, tol or 0.0)
    ax2.set_ylim(-1.6 * spread, 1.6 * spread)
    ax2.set_xlabel(xlabel), ax2.set_ylabel("radius minus nominal (mm)")
    ax2.legend(fontsize=7, loc="best", ncol=2)
    ax2.set_title("radius against the nominal, along the axis")
    figs["profile"] = _png(fig)

    # coverage
    grid = report.coverage.grid
    names = [n for n in ("side", "top", "bottom", "surface") if n in grid]
    fig, axes = plt.subplots(1, len(names), figsize=(4 + 2.5 * len(names), 3.4), squeeze=False,
                             gridspec_kw={"width_ratios": [3 if n in ("side", "surface") else 1.4 for n in names]})
    for ax, n in zip(axes[0], names):
        g = grid[n]
        ax.imshow(g, origin="lower", aspect="auto", cmap="Greens", vmin=0, vmax=1.4,
                  extent=(-180, 180, 0, g.shape[0]))
        ax.set_title(f"{n}: {100 * report.coverage.fractions[n]:.0f}% covered")
        ax.set_xlabel("azimuth (°)")
        ax.set_ylabel({"side": "axial bin (bottom → top)", "surface": "polar band (top → bottom)"}.get(n, "ring (centre → rim)"))
    fig.suptitle("coverage: bins holding points near the surface (dark = points)", fontsize=10, y=1.06)
    figs["coverage"] = _png(fig)

    # predicted against observed
    if report.scan.sigma is not None and report.honesty is not None:
        err = report.truth_error if report.truth_error is not None else d
        sig = report.scan.sigma
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        z = err / np.where(sig > 0, sig, np.nan)
        zb = np.linspace(-5, 5, 101)
        axes[0].hist(np.clip(z[np.isfinite(z)], -5, 5), bins=zb, density=True, alpha=0.5, label="error / predicted σ")
        xx = np.linspace(-5, 5, 300)
        axes[0].plot(xx, np.exp(-xx * xx / 2) / math.sqrt(2 * math.pi), "k--", lw=1, label="N(0, 1): honest")
        axes[0].set_xlabel(f"normalised error (against the {report.honesty.against})")
        axes[0].legend(fontsize=8)
        axes[0].set_title(f"RMS(error/σ) = {report.honesty.rms_ratio:.2f}")
        qb = np.quantile(sig, np.linspace(0, 1, 11))
        qb = np.unique(qb)
        if len(qb) < 3:  # (nearly) one sigma for all points
            pred, obs = np.array([np.median(sig)]), np.array([math.sqrt(np.mean(err * err))])
            axes[1].plot(pred, obs, "o", label="observed RMS")
            hi = max(pred.max(), obs.max()) * 1.3
            axes[1].plot([0, hi], [0, hi], "k--", lw=1, label="observed = predicted")
            axes[1].set_xlim(0, hi), axes[1].set_ylim(0, hi)
        else:
            which = np.clip(np.searchsorted(qb, sig, side="right") - 1, 0, len(qb) - 2)
            pred = np.array([np.median(sig[which == k]) for k in range(len(qb) - 1)])
            obs = np.array([math.sqrt(np.mean(err[which == k] ** 2)) for k in range(len(qb) - 1)])
            axes[1].plot(pred, obs, "o-", label="observed RMS per σ decile")
            hi = max(pred.max(), obs.max()) * 1.1
            axes[1].plot([0, hi], [0, hi], "k--", lw=1, label="observed = predicted")
            axes[1].set_xlim(0, hi), axes[1].set_ylim(0, hi)
        axes[1].set_xlabel("predicted σ (mm)")
        axes[1].set_ylabel("observed RMS error (mm)")
        axes[1].legend(fontsize=8)
        axes[1].set_title("calibration's prediction against the observed error")
        figs["honesty"] = _png(fig)
    return figs


def _binned_median(x: np.ndarray, y: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = np.digitize(x, edges) - 1
    xs, ms = [], []
    for i in range(len(edges) - 1):
        m = k == i
        if m.sum() >= 3:
            xs.append(0.5 * (edges[i] + edges[i + 1]))
            ms.append(float(np.median(y[m])))
    return np.array(xs), np.array(ms)


# ---------------------------------------------------------------- HTML

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1180px;color:#222;padding:0 16px}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd;padding-bottom:.2em}
table{border-collapse:collapse;margin:.5em 0;font-size:.92em} td,th{padding:3px 10px;border-bottom:1px solid #eee;text-align:right}
td:first-child,th:first-child{text-align:left} td.note{text-align:left;color:#666} th.note{text-align:left}
.ok{color:#176f2c;font-weight:600} .bad{color:#b00020;font-weight:600} .na{color:#888}
.verdict{display:inline-block;padding:6px 14px;border-radius:6px;font-weight:600;margin:.4em 0}
.v-ok{background:#e3f5e6;color:#176f2c} .v-bad{background:#fde7ea;color:#b00020} .v-na{background:#eee;color:#555}
.cards{display:flex;flex-wrap:wrap;gap:12px;margin:.8em 0} .card{background:#f6f7f9;border-radius:8px;padding:10px 14px;min-width:150px}
.card .v{font-size:1.4em;font-weight:600} .card .l{font-size:.8em;color:#666}
img{max-width:100%;height:auto;display:block;margin:.6em 0} .warn{color:#8a5a00} .small{font-size:.85em;color:#666}
"""


def _html_table(head: list[str], rows: list[list[str]], note_col: int | None = None, flag_col: int | None = None) -> str:
    out = ["<table><tr>" + "".join(f"<th class='{'note' if i == note_col else ''}'>{html.escape(h)}</th>"
                                   for i, h in enumerate(head)) + "</tr>"]
    for r in rows:
        cells = []
        for i, c in enumerate(r):
            cls = ""
            if i == flag_col:
                cls = {"yes": "ok", "NO": "bad"}.get(c, "na")
            if i == note_col:
                cls = "note"
            cells.append(f'<td class="{cls}">{html.escape(str(c))}</td>')
        out.append("<tr>" + "".join(cells) + "</tr>")
    return "\n".join(out) + "</table>"


def report_html(report: AccuracyReport) -> str:
    """The whole report as one HTML page with every figure inline (base64 PNG)."""
    ref, f = report.reference, report.fit
    figs = report_figures(report)
    ok = report.within_tolerance
    verdict = {True: ("v-ok", "all dimensions within tolerance"), False: ("v-bad", "out of tolerance"),
               None: ("v-na", "no tolerance stated")}[ok]
    cards = [
        (f"{_f(report.deviation_fitted.rms_inliers_mm)} mm", "RMS deviation from the fitted surface"),
        (f"{_f(report.deviation_nominal.p95_mm)} mm", "P95 |deviation| from the nominal surface"),
        (f"{100 * report.coverage.fractions['visible']:.0f}%", "visible surface covered"),
    ]
    if report.truth is not None:
        cards.append((f"{_f(report.truth.points.rms_mm)} mm", "RMS error against the truth"))
    if report.honesty is not None:
        cards.append((f"{report.honesty.rms_error_ratio:.2f}", f"observed / predicted RMS error vs the {report.honesty.against} "
                      f"(1 = honest; RMS(error/σ) {report.honesty.rms_ratio:.2f})"))
    body = [
        f"<h1>Accuracy: {html.escape(ref.name or ref.type)}</h1>",
        f"<div class='small'>{html.escape(str(report.scan.path or 'points'))} · {len(report.scan.points)} "
        f"{'surface samples of a mesh' if report.scan.kind == 'mesh' else 'points'} · {int(f.inliers.sum())} inliers · "
        f"reference {html.escape(str(ref.path or ''))} ({html.escape(ref.type)}, tolerance {_f(ref.tolerance_mm, 2)} mm) · "
        f"fit loss {html.escape(f.loss)}; turntable frame, mm</div>",
        f"<div class='verdict {verdict[0]}'>{verdict[1]}</div>",
        "<div class='cards'>" + "".join(f"<div class='card'><div class='v'>{html.escape(v)}</div>"
                                        f"<div class='l'>{html.escape(l)}</div></div>" for v, l in cards) + "</div>",
    ]
    body += [f"<div class='warn'>⚠ {html.escape(w)}</div>" for w in report.warnings]
    body += ["<h2>Dimensions: fitted against nominal</h2>",
             _html_table(_DIM_HEAD, _dimension_rows(report), note_col=7, flag_col=6),
             "<div class='small'>1σ from the fit's covariance (Jacobian at the optimum, scaled by the residual "
             "variance). Angles in degrees.</div>"]
    body += [f"<div class='small'>{html.escape(n)}</div>" for n in f.notes]
    body += ["<h2>Deviation of the points</h2>", _html_table(_DEV_HEAD, _deviation_rows(report)),
             f"<img alt='deviation map' src='data:image/png;base64,{figs['deviation_map']}'>",
             f"<img alt='deviation on the object' style='max-width:640px' src='data:image/png;base64,{figs['deviation_3d']}'>",
             f"<img alt='deviation histogram' src='data:image/png;base64,{figs['histogram']}'>",
             "<h2>Radius profile</h2>", f"<img alt='radius profile' src='data:image/png;base64,{figs['profile']}'>",
             "<h2>Coverage</h2>",
             _html_table(["part", "covered", "area (mm²)"],
                         [[k, f"{100 * v:.1f}%", _f(report.coverage.areas_mm2.get(k), 0)]
                          for k, v in report.coverage.fractions.items()]),
             f"<img alt='coverage' src='data:image/png;base64,{figs['coverage']}'>"]
    if report.truth is not None:
        t = report.truth
        rows = [["mean signed error, bias (mm)" if t.signed else "mean error (mm)", _f(t.points.mean_mm)],
                ["RMS error (mm)", _f(t.points.rms_mm)], ["P95 |error| (mm)", _f(t.points.p95_mm)],
                ["Hausdorff, points → truth (mm)", _f(t.hausdorff_points_mm)]]
        if t.hausdorff_mesh_mm is not None:
            rows.append(["Hausdorff, mesh ↔ truth (mm)", _f(t.hausdorff_mesh_mm)])
        body += ["<h2>Against the truth</h2>", _html_table(["", "value"], rows)]
    if report.honesty is not None:
        h = report.honesty
        body += ["<h2>Calibration honesty</h2>",
                 _html_table(["", "value"], [
                     ["against", h.against], ["points", str(h.n)], ["RMS(error / σ)  (1 = honest)", f"{h.rms_ratio:.3f}"],
                     ["robust (1.4826 MAD)", f"{h.robust_ratio:.3f}"],
                     ["within 2σ (95.4% if honest)", f"{100 * h.within_2sigma:.1f}%"],
                     ["median predicted σ (mm)", _f(h.median_sigma_mm, 4)], ["observed RMS error (mm)", _f(h.observed_rms_mm, 4)],
                     ["predicted RMS σ (mm)", _f(h.predicted_rms_mm, 4)],
                     ["observed RMS / predicted RMS (1 = honest)", f"{h.rms_error_ratio:.3f}"]]
                     + [[f"{p.part} part: observed RMS / predicted RMS σ (mm); RMS(observed/σ)",
                         f"{_f(p.observed_rms_mm, 4)} / {_f(p.predicted_rms_mm, 4)}; {p.ratio:.3f}"]
                        for p in (h.per_point, h.shared) if p is not None]),
                 "<div class='small'>Per point: the stripe centre's noise against the scatter about the fitted "
                 "surface. Shared: the laser plane's and turntable axis' uncertainty against the distance of the "
                 "true surface from the fitted one — one draw per calibration, so one scan's ratio scatters "
                 "widely; many calibrations test it.</div>",
                 f"<img alt='honesty' src='data:image/png;base64,{figs['honesty']}'>" if "honesty" in figs else ""]
    if report.mesh is not None:
        m = report.mesh
        body += ["<h2>Mesh</h2>", _html_table(["", "value"], [
            ["watertight", _flag(m.watertight)], ["faces", str(m.n_faces)], ["volume (mm³)", f"{m.volume_mm3:.0f}"],
            ["nominal volume (mm³)", f"{m.nominal_volume_mm3:.0f}"], ["volume error", f"{m.volume_error_percent:+.2f}%"]]),
            f"<div class='small'>{html.escape(m.check)}</div>"]
    title = html.escape(f"Accuracy: {ref.name or ref.type}")
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"<title>{title}</title><style>{_CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
