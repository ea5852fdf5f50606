"""Histogram figures: Scott-binned histograms of the initial state and the landing residuals
with their fitted models, and the rows of the Pearson χ² goodness-of-fit table."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from instar_dask.analysis.report.draw import (
    PARAM_DISPLAY,
    SITE_AXES,
    SITE_LABELS,
    _Figure,
    _figure,
    _save,
)
from instar_dask.analysis.report.load import POSTERIOR, _cases, _label, _of, _Run
from instar_dask.store import iteration_group


def _gof_line(g) -> str:
    op = "≤" if g.statistic <= g.critical_value else ">"
    return f"χ²={g.statistic:.3g} {op} {g.critical_value:.3g} (ν={g.dof}): {g.verdict}"


def _hist_panel(ax, x, title, unit, models, gof_rows, quantity, weights=None):
    """Histogram of x with Scott bins and each (label, model, kwargs, pdf-callable, style) model.

    ``weights`` (importance weights): the weighted histogram in effective cases (Kish ESS), with
    the weighted normal (mean, standard deviation) drawn; no χ² (it needs unweighted counts)."""
    from instar_dask.stats import StatisticsError, chi2_gof, kish_ess, scott_bins

    x = np.asarray(x, float)
    ok = np.isfinite(x) if weights is None else np.isfinite(x) & (np.asarray(weights) > 0)
    x = x[ok]
    if x.size < 2:
        ax.text(0.5, 0.5, f"{x.size} sample(s): no histogram", ha="center", transform=ax.transAxes)
        ax.set_title(title, fontsize=9)
        return
    if weights is not None:
        _weighted_panel(ax, x, np.asarray(weights, float)[ok], title, unit, models, gof_rows, quantity, kish_ess)
        return
    edges, _, kbins = scott_bins(x)
    _bars(ax, np.histogram(x, bins=edges)[0], edges)
    width = float(edges[1] - edges[0]) if edges.size > 1 else 1.0
    lines = [title]
    for label, model, kw, style in models:
        try:
            g = chi2_gof(x, model, **kw)
        except StatisticsError as exc:
            lines.append(f"{label}: χ² not computed")
            gof_rows.append({"quantity": quantity, "model": label, "n": x.size, "bins": kbins, "error": str(exc)})
            continue
        gof_rows.append({"quantity": quantity, "model": label, "n": x.size, "bins": kbins, "gof": g})
        dist = _dist_of(model, g, kw)
        lo, hi = (float(v) for v in dist.support())
        if not (math.isfinite(lo) and math.isfinite(hi)):  # normal: ±4σ around the fit
            lo, hi = min(edges[0], g.params[0] - 4 * g.params[1]), max(edges[-1], g.params[0] + 4 * g.params[1])
        xx = np.linspace(lo, hi, 400)
        ax.plot(xx, x.size * width * dist.pdf(xx), style, lw=1.4, label=label)
        lines.append(f"{label}: {_gof_line(g)}")
    ax.set_title("\n".join(lines), fontsize=8)
    ax.set_xlabel(unit, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_ylabel("cases", fontsize=8)


def _weighted_panel(ax, x, w, title, unit, models, gof_rows, quantity, kish_ess):
    """The weighted histogram (Scott bins from the effective sample size) and the weighted normal."""
    from scipy import stats as sps

    ess = kish_ess(w)
    w = w / w.sum()
    mean = float(np.sum(w * x))
    sd = float(np.sqrt(np.sum(w * (x - mean) ** 2)))
    width = 3.5 * sd * ess ** (-1.0 / 3.0) if sd > 0 else 1.0
    k = int(np.clip(np.ceil((x.max() - x.min()) / width), 1, 200))
    edges = np.linspace(x.min(), x.max(), k + 1)
    _bars(ax, np.histogram(x, bins=edges, weights=w * ess)[0], edges)
    width = float(edges[1] - edges[0])
    lines = [title, f"weighted: ESS {ess:,.0f} of {x.size:,} cases"]
    for label, model, kw, style in models:
        if model == "normal":
            dist, label = sps.norm(mean, sd), "weighted normal"
        elif model == "uniform":
            lo, hi = kw["bounds"]
            dist = sps.uniform(lo, hi - lo)
        else:
            dist = model
        lo, hi = (float(v) for v in dist.support())
        if not (math.isfinite(lo) and math.isfinite(hi)):
            lo, hi = mean - 4 * sd, mean + 4 * sd
        xx = np.linspace(lo, hi, 400)
        ax.plot(xx, ess * width * dist.pdf(xx), style, lw=1.4, label=label)
        gof_rows.append({"quantity": quantity, "model": label, "n": x.size, "bins": k,
                         "error": "weighted sample (importance weights); Pearson's χ² needs unweighted counts"})
    ax.set_title("\n".join(lines), fontsize=8)
    ax.set_xlabel(unit, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_ylabel("effective cases", fontsize=8)


def _bars(ax, counts, edges) -> None:
    """A histogram's bars as one collection (what ``ax.hist`` draws as one patch per bin, at a
    fraction of the cost: each patch updates the data limits on its own)."""
    from matplotlib.collections import PolyCollection

    lo, hi = edges[:-1], edges[1:]
    z = np.zeros_like(lo, dtype=float)
    c = np.asarray(counts, float)
    verts = np.stack([np.column_stack(v) for v in ((lo, z), (lo, c), (hi, c), (hi, z))], axis=1)
    bars = PolyCollection(verts, facecolors="C0", edgecolors="white", linewidths=0.5, alpha=0.55)
    bars.sticky_edges.y.append(0.0)
    ax.add_collection(bars, autolim=True)
    ax.autoscale_view()


def _dist_of(model, g, kw):
    from scipy import stats as sps

    if model == "normal":
        return sps.norm(*g.params)
    if model == "uniform":
        return sps.uniform(*g.params)
    return model


def _fig_hist_state(run: _Run, k: int, out: Path) -> tuple[_Figure | None, list]:
    """The initial-state histograms of iteration k and their χ² rows."""
    gof_rows: list = []
    c = _cases(run, k, ["valid", "params"])
    g = run.tree[POSTERIOR] if k == POSTERIOR else run.tree[f"{iteration_group(k)}/cases"]
    names = [str(x) for x in g["param"].values]
    units = [str(x) for x in g["param_units"].values]
    p = np.asarray(c["params"], float)[c["valid"] == 1]
    w = c.get("weight")
    part = next((q for q in run.layout.parts if q.name == "state"), run.layout.parts[0])
    cols = [names.index(n) for n in part.names[:9] if n in names]
    if not cols or p.shape[0] < 2:
        return None, gof_rows
    fig = _figure(14, 11)
    axes = fig.subplots(3, 3).ravel()
    for ax, j in zip(axes, cols, strict=False):
        u, s = PARAM_DISPLAY.get(units[j], (units[j], 1.0))
        m = p[:, j].mean() if w is None else float(np.sum(w * p[:, j]) / np.sum(w))
        x = (p[:, j] - m) * s
        _hist_panel(ax, x, f"{names[j]} − mean ({m * s:.7g} {u})", f"[{u}]",
                    [("normal fit", "normal", {}, "C3-")], gof_rows, names[j], weights=w)
    for ax in axes[len(cols):]:
        ax.set_visible(False)
    fig.suptitle(f"Initial-state parameters, {_label(run, k, p.shape[0])}")
    what = ("the nine initial-state parameters (position, velocity, 3-2-1 Euler angles)" if part.name == "state"
            else f"the parameters of part {part.name!r}")
    cap = (f"Histograms of {what} of {_of(run, k)}, as deviations from their mean (angles in degrees), with "
           "Scott's bins (h = 3.5 σ n^(−1/3)) and the maximum-likelihood normal fit (red, scipy.stats.norm.fit). "
           "Each title gives Pearson's χ² statistic against the fitted normal, the 5 % critical value with "
           "ν = k − 1 − 2 degrees of freedom (after pooling bins whose expected count is below 5) and the "
           "verdict: 'accept' means normality is not rejected at 5 %."
           if w is None else
           f"Weighted histograms of {what} of {_of(run, k)}, as deviations from the weighted mean (angles in "
           "degrees), in effective cases (the weights scaled to the Kish ESS), Scott's bins from the ESS, and the "
           "normal with the weighted mean and standard deviation (red). Pearson's χ² is not computed: it needs "
           "unweighted counts.")
    return _save(fig, out, "fig_hist_initial_state.png", "Initial-state histograms and χ² tests", cap), gof_rows


def _fig_hist_landing(run: _Run, k: int, out: Path) -> tuple[_Figure | None, list]:
    """The landing-residual histograms of iteration k and their χ² rows."""
    from scipy import stats as sps

    gof_rows: list = []
    c = _cases(run, k, ["valid", "landing_residual_site"])
    r = np.asarray(c["landing_residual_site"], float)[c["valid"] == 1]
    w = c.get("weight")
    if r.shape[0] < 2:
        return None, gof_rows
    R = run.radius
    fig = _figure(15, 5.3)
    axes = fig.subplots(1, 3)
    for j, (ax, axis) in enumerate(zip(axes, SITE_AXES, strict=True)):
        if R and run.mode == "uniform":
            models = [(f"uniform(−R, R), R = {R:g} m", "uniform", {"bounds": (-R, R)}, "C3-"),
                      ("marginal of a uniform sphere", sps.beta(2, 2, loc=-R, scale=2 * R), {}, "C2--")]
        else:
            models = [("normal fit", "normal", {}, "C3-")]
        _hist_panel(ax, r[:, j], SITE_LABELS[axis].replace(" [m]", ""), "[m]", models, gof_rows,
                    f"landing {axis}", weights=w)
        if R:
            ax.axvline(-R, color="k", ls=":", lw=0.8)
            ax.axvline(R, color="k", ls=":", lw=0.8)
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncols=3, fontsize=8)
    fig.suptitle(f"Landing-site residuals, {_label(run, k, r.shape[0])}")
    if R and run.mode == "uniform":
        models_txt = (f"two models on the constraint's bounds [−R, R], R = {R:g} m (dotted): a uniform "
                      "distribution (red, the dissertation's reading of a uniform landing-site uncertainty) and "
                      "the marginal of a uniform distribution in the constraint sphere, a Beta(2, 2) on [−R, R] "
                      "(green dashed). Neither has fitted parameters, so ν = k − 1")
    else:
        models_txt = "a fitted normal model (ν = k − 3)"
    cap = (f"Histograms (Scott's bins) of the East-longitude, latitude and radius differences of {_of(run, k)} "
           f"from the reference site, tested by Pearson's χ² against {models_txt} (a weighted posterior: weighted "
           "histograms, no χ²). Titles give the "
           "statistic, the 5 % critical value and the verdict. The valid cases are the prior dispersion "
           "truncated by the constraint, so a rejection says their distribution inside the sphere is not the "
           "model's.")
    return (_save(fig, out, "fig_hist_landing_site.png", "Landing-site residual histograms and χ² tests", cap),
            gof_rows)


def _gof_cells(g: dict) -> list[str]:
    if "gof" not in g:
        return [g["quantity"], g["model"], str(g["n"]), str(g["bins"]), "–", "–", "–", "–",
                "not computed: " + g["error"]]
    x = g["gof"]
    return [g["quantity"], g["model"], str(g["n"]), f"{g['bins']} → {x.expected.size}", f"{x.statistic:.3f}",
            str(x.dof), f"{x.critical_value:.3f}", f"{x.p_value:.3g}", x.verdict]


GOF_HEADER = ["quantity", "model", "n", "Scott bins → after pooling", "χ²", "ν", "critical (5 %)", "p-value",
              "verdict"]

