"""The calibration study's report: rank histograms, coverage against the nominal level, and
mean z², per policy and condition (instar_dask.analysis.calibration)."""

from __future__ import annotations

import html
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
from scipy import stats as sps

from instar_dask.analysis.calibration import DEPLOY, LSD
from instar_dask.analysis.report.draw import _figure, _save, style

SHOWN = LSD + DEPLOY


def _combos(s: dict):
    return [(p, c, r) for p, per in s["policies"].items() for c, r in per.items()]


def _fig_ranks(s: dict, out: Path):
    combos = _combos(s)
    shown = [q for q in SHOWN if q in s["quantities"]]
    fig = _figure(2.1 * len(shown), 1.9 * len(combos) + 0.6)
    axes = np.atleast_2d(fig.subplots(len(combos), len(shown), sharex=True))
    for row, (policy, cond, r) in zip(axes, combos, strict=True):
        for ax, q in zip(row, shown, strict=True):
            pq = r["per_quantity"][q]
            counts = np.asarray(pq["rank_counts"])
            n = int(counts.sum())
            k = counts.size
            ax.bar((np.arange(k) + 0.5) / k, counts, width=1 / k, color="C0", alpha=0.6, edgecolor="white")
            if n:
                lo, hi = sps.binom.ppf([0.025, 0.975], n, 1 / k)
                ax.axhspan(lo, hi, color="0.85", zorder=0)
                ax.axhline(n / k, color="0.4", lw=0.8)
            ax.set_title(f"{q}: p = {pq['rank_p_holm']:.2g}", fontsize=8)
            ax.tick_params(labelsize=7)
        row[0].set_ylabel(f"{policy}\n{cond}\nflights", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("rank of the truth", fontsize=8)
    fig.suptitle("Rank of the truth in each flight's reconstruction (uniform when calibrated)")
    cap = ("Histogram over flights of the truth's rank, the reconstruction's (weighted) CDF at the truth, for the "
           "landing-sensitive directions lsd_1..3 and the inertial state at parachute deployment. Calibrated "
           "intervals make it uniform: grey, the 95 % range of each bin's count under uniformity; p, the χ² test "
           "against uniform, Holm-corrected over the quantities of the row. A ∪ shape: intervals too narrow "
           "(over-confident); ∩: too wide; a slope: a bias.")
    return _save(fig, out, "fig_calibration_ranks.png", "Rank histograms", cap)


def _fig_coverage(s: dict, out: Path):
    combos = _combos(s)
    fig = _figure(3.6 * len(combos), 3.8)
    axes = np.atleast_1d(fig.subplots(1, len(combos), sharey=True))
    levels = np.asarray(s["levels"])
    for ax, (policy, cond, r) in zip(axes, combos, strict=True):
        n = r["flights_ok"]
        if n:
            lo = sps.binom.ppf(0.025, n, levels) / n
            hi = sps.binom.ppf(0.975, n, levels) / n
            ax.fill_between(levels, lo, hi, color="0.85", label="95 % band (calibrated)")
        ax.plot([0, 1], [0, 1], color="0.4", lw=0.8)
        for q, pq in r["per_quantity"].items():
            y = [pq["coverage"][f"{lv:.2f}"] for lv in levels]
            key = q.startswith("lsd_") or q.endswith("_pd")
            ax.plot(levels, y, "o-" if key else ".", ms=4 if key else 3, lw=1 if key else 0,
                    color=None if key else "0.6", alpha=1 if key else 0.5, label=q if q.startswith("lsd_") else None)
        ax.set_title(f"{policy}, {cond} ({n} flights)", fontsize=9)
        ax.set_xlabel("nominal level")
        ax.set_xlim(0.4, 1.0)
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("observed coverage")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Coverage of the central 50 / 68 / 95 % intervals against their nominal level" if len(combos) > 1
                 else "Coverage against the nominal level")  # one panel: a title that fits its width
    cap = ("Fraction of flights whose truth lies inside each central interval of the reconstruction, per quantity "
           "(coloured: lsd_1..3; lines without markers' labels: the state at parachute deployment; grey dots: the "
           "24 parameters), against the nominal level; grey, the binomial 95 % band of a calibrated "
           "reconstruction over this many flights. Below the diagonal: intervals too narrow.")
    return _save(fig, out, "fig_calibration_coverage.png", "Coverage against nominal", cap)


def write_calibration_report(path, out=None) -> Path:
    """index.html and figures of a study (built aside, then swapped in)."""
    from instar_dask.analysis.calibration import study_summary, summary_text

    path = Path(path)
    target = Path(out) if out is not None else path / "report"
    new = target.with_name(f".{target.name}.new-{uuid.uuid4().hex[:8]}")
    new.mkdir(parents=True)
    try:
        s = study_summary(path)
        with style():
            figs = [_fig_coverage(s, new), _fig_ranks(s, new)]
        (new / "summary.json").write_text(json.dumps(s, indent=1))
        body = [f"<h1>Calibration study {html.escape(path.name)}</h1>", f"<pre>{html.escape(summary_text(s))}</pre>"]
        body += [f'<figure><img src="{f.name}" width="{f.width}" alt="{html.escape(f.title)}"><figcaption><b>'
                 f"{html.escape(f.title)}.</b> {html.escape(f.caption)}</figcaption></figure>" for f in figs]
        page = ('<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><meta name="generator" '
                'content="instar_dask report"><title>calibration</title></head><body>' + "\n".join(body)
                + "</body></html>\n")
        (new / "index.html").write_text(page, encoding="utf-8")
        target.mkdir(parents=True, exist_ok=True)
        for p in sorted(new.iterdir(), key=lambda p: p.name == "index.html"):
            os.replace(p, target / p.name)
    finally:
        shutil.rmtree(new, ignore_errors=True)
    return target / "index.html"
