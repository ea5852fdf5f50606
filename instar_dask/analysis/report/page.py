"""The report page: HTML and Markdown tables and figures, the section assembly into
``index.html`` and ``summary.md``, and :func:`write_report` (see the package docstring)."""

from __future__ import annotations

import html
import os
import uuid
from pathlib import Path

from instar_dask.analysis.report.atmosphere import (
    _fig_atmosphere_altitude,
    _fig_atmosphere_time,
    _fig_uncertainty,
)
from instar_dask.analysis.report.convergence import (
    CONV_COLUMNS,
    _conv_cells,
    _fig_convergence,
    _status_table,
)
from instar_dask.analysis.report.draw import DPI, _Figure
from instar_dask.analysis.report.estimate import (
    PARAM_HEADER,
    _estimate_table,
    _fig_estimate,
    _param_row_cells,
)
from instar_dask.analysis.report.fads import _fads_section
from instar_dask.analysis.report.histograms import (
    GOF_HEADER,
    _fig_hist_landing,
    _fig_hist_state,
    _gof_cells,
)
from instar_dask.analysis.report.landing import MAX_SCATTER_POINTS, _fig_landing
from instar_dask.analysis.report.load import POSTERIOR, _load, _of, _Run, _shown, _summary, truth_at
from instar_dask.analysis.report.posterior import _fig_generations, _posterior_section
from instar_dask.analysis.report.render import render, workers_for
from instar_dask.analysis.report.render import start as start_workers
from instar_dask.analysis.report.trajectory import _fig_trajectory

__all__ = ["write_report", "DPI", "MAX_SCATTER_POINTS"]


# ------------------------------------------------------------------------------------------
# Formatting
# ------------------------------------------------------------------------------------------


def _html_table(header, rows, table_id=None, cell_values=None) -> str:
    tid = f' id="{table_id}"' if table_id else ""
    out = [f"<table{tid}><thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr></thead><tbody>"]
    for i, row in enumerate(rows):
        tds = []
        for j, c in enumerate(row):
            attr = ""
            if cell_values is not None:
                key, val = cell_values[i][j]
                attr = f' data-key="{html.escape(key)}" data-value="{html.escape(val)}"'
            tds.append(f"<td{attr}>{html.escape(c)}</td>")
        out.append("<tr>" + "".join(tds) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _md_table(header, rows) -> str:
    esc = [[str(c).replace("|", "\\|") for c in r] for r in rows]
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                     + ["| " + " | ".join(r) + " |" for r in esc])


CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0 auto;max-width:1250px;
padding:1em 2em;color:#222;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #446;padding-bottom:.2em}h2{font-size:1.3em;margin-top:2em;
border-bottom:1px solid #bbc}table{border-collapse:collapse;margin:.8em 0;font-size:.88em}
th,td{border:1px solid #ccd;padding:.25em .6em;text-align:right}th{background:#eef;text-align:center}
td:first-child{text-align:left}figure{margin:1.2em 0;padding:.6em;border:1px solid #dde;background:#fafafe}
figure img{max-width:100%;height:auto;display:block;margin:0 auto}figcaption{font-size:.9em;margin-top:.5em}
figcaption b{display:block}.note{background:#fff8e0;border-left:4px solid #e0b000;padding:.4em .8em}
code,pre{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.85em}pre{background:#f4f4f8;padding:.6em;
overflow-x:auto}nav ul{columns:2}
"""


def _html_figure(f: _Figure) -> str:
    return (f'<figure id="{html.escape(Path(f.name).stem)}"><img src="{html.escape(f.name)}" width="{f.width}" '
            f'height="{f.height}" alt="{html.escape(f.title)}">'
            f"<figcaption><b>{html.escape(f.title)}</b>{html.escape(f.caption)}</figcaption></figure>")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------
# The report
# ------------------------------------------------------------------------------------------


GENERATOR = '<meta name="generator" content="instar_dask report">'


def _report_target(run_path: Path, out_dir) -> Path:
    """The report directory: new or empty, or an earlier report of ours (never a user's
    folder, never the run store itself)."""
    from instar_dask.errors import ConfigError
    from instar_dask.store import CUBE, resolve_run

    store, _ = resolve_run(run_path)
    out = (store.where / "report" if out_dir is None else Path(out_dir)).resolve()
    run_dir = store.where.resolve()
    if out == run_dir or out.is_relative_to(run_dir / CUBE) or run_dir.is_relative_to(out):
        raise ConfigError(f"--out {out}: a report cannot be written over the run store {run_dir}; give a new "
                          "directory (default: RUN/report)")
    if out.exists():
        index = out / "index.html"
        ours = out.is_dir() and (not any(out.iterdir()) or (index.exists() and GENERATOR in index.read_text(
            encoding="utf-8", errors="replace")))
        if not ours:
            raise ConfigError(f"--out {out} exists and is not an instar_dask report; refusing to write into it: "
                              "give a new directory")
    return out


def write_report(run_path, out_dir=None, *, max_scatter_points: int = MAX_SCATTER_POINTS,
                 workers: int | None = 1) -> Path:
    """Write the report of the run at ``run_path`` into ``out_dir`` (default: the run's
    ``report`` directory); return the ``index.html`` path.

    The store is checked first (every recorded file against its digest). The report is built
    in a new directory beside ``out_dir``; its files then replace the earlier report's there,
    ``index.html`` last, and stale figures are removed; other files in the directory are left
    alone. Only a new directory or an earlier report of ours is written into. Only the run's
    small products are read (see the package docstring). The figures are drawn in this process
    (``workers=1``) or by ``workers`` processes (None: one per idle core, at most two; the
    command line's default), with the same bytes; as with any ``multiprocessing`` code, a script
    that asks for workers must guard its entry point (``if __name__ == "__main__":``). Raises
    ``ImportError`` when matplotlib is absent.
    """
    import importlib.util
    import shutil

    if importlib.util.find_spec("matplotlib") is None:
        raise ImportError('write_report needs matplotlib: pip install "instar_dask[report]"')
    target = _report_target(Path(run_path), out_dir)
    workers = workers_for(workers)
    start_workers(workers)  # the drawing processes import matplotlib while the run is read
    run = _load(run_path)
    if not run.iterations:
        from instar_dask.errors import ConfigError

        raise ConfigError(f"{run_path}: the run has no completed iteration yet; nothing to report")
    target.parent.mkdir(parents=True, exist_ok=True)
    new = target.with_name(f".{target.name}.new-{uuid.uuid4().hex[:8]}")
    new.mkdir()
    try:
        _write_report(run, new, max_scatter_points, workers)
        target.mkdir(exist_ok=True)
        made = {p.name for p in new.iterdir()}
        for name in sorted(made - {"index.html"}) + ["index.html"]:
            os.replace(new / name, target / name)
        for stale in target.glob("fig_*.png"):
            if stale.name not in made:
                stale.unlink()
    finally:
        shutil.rmtree(new, ignore_errors=True)
    return target / "index.html"


# A section of the page: (id, title, figures, html parts).
_Section = tuple[str, str, list, list[str]]


def _figure_jobs(run: _Run, shown, summ, est_rows: list, out: Path, max_scatter_points: int) -> dict:
    """Every figure of the report as a drawing job (key -> (function, args after the run)),
    the longest first so that the drawing processes finish together."""
    landing = {f"landing_{k}": (_fig_landing, (k, out, max_scatter_points)) for k in run.iterations} \
        if _has_landing(run) else {}
    first = dict(list(landing.items())[:1])
    jobs = first | {"hist_state": (_fig_hist_state, (shown, out))}
    if summ is not None:
        jobs |= {"atmosphere_time": (_fig_atmosphere_time, (summ, shown, out)),
                 "trajectory_errors": (_fig_trajectory, (summ, shown, out, True)),
                 "atmosphere_altitude": (_fig_atmosphere_altitude, (summ, shown, out)),
                 "uncertainty": (_fig_uncertainty, (shown, out)),
                 "trajectory": (_fig_trajectory, (summ, shown, out, False))}
    jobs |= {"convergence": (_fig_convergence, (out,)), "estimate": (_fig_estimate, (est_rows, shown, out)),
             "fads": (_fads_figures, (summ, out))}
    if landing:
        jobs["hist_landing"] = (_fig_hist_landing, (shown, out))
    jobs |= {k: v for k, v in landing.items() if k not in first}
    if POSTERIOR in run.tree.children:
        jobs["generations"] = (_fig_generations, (out,))
    return jobs


def _has_landing(run: _Run) -> bool:
    """False for a problem whose cases end somewhere other than a landing point (its
    ``describe()`` says ``landing_point: false``: Pathfinder's record stops at the mortar)."""
    from instar_dask.analysis.api import problem

    return bool(problem(run.tree).get("landing_point", True))


def _fads_figures(run: _Run, summ, out: Path):
    """The FADS figures and notes (a drawing job)."""
    fads = run.tree["fads"].to_dataset() if "fads" in run.tree.children else None
    return _fads_section(fads, summ, out, run.config.dispersions if run.config is not None else None)


def _write_report(run: _Run, out: Path, max_scatter_points: int, workers: int = 1) -> None:
    shown = _shown(run, run.iterations[-1])  # the weighted posterior of an smc run, else the last iteration
    summ = _summary(run, shown)
    if summ is not None:  # the figures read the truth at the summary's times: pickle only those
        run = truth_at(run, summ["time"].values)
    est_rows = _estimate_table(run, shown)
    drawn = render(run, _figure_jobs(run, shown, summ, est_rows, out, max_scatter_points), workers)
    sections: list[_Section] = []
    md: list[str] = []
    section, md_part = _convergence_section(run, drawn["convergence"])
    sections.append(section)
    md += md_part
    section, md_part = _posterior_section(run, [f for f in [drawn.get("generations")] if f], _html_table,
                                          _md_table)
    if section is not None:
        sections.append(section)
        md += md_part
    if _has_landing(run):
        sections.append(("landing", "2. Landing-site dispersion per iteration",
                         [drawn[f"landing_{k}"] for k in run.iterations], []))
    section, md_part = _estimate_section(run, shown, est_rows, drawn["estimate"])
    sections.append(section)
    md += md_part
    sections.append(_bands_section(run, summ, shown, drawn))
    section, md_part = _histograms_section(drawn["hist_state"], drawn.get("hist_landing", (None, [])))
    sections.append(section)
    md += md_part
    figs, notes = drawn["fads"]
    sections.append(("fads", "6. FADS and the three-way C_A comparison", figs, [f"<p>{n}</p>" for n in notes]))
    from instar_dask.analysis.report.entry import entry_section

    entry = entry_section(run, run.iterations[-1], out)
    if entry is not None:
        sections.append(entry)
    _write_pages(run, out, sections, md, notes)


def _convergence_section(run: _Run, fig) -> tuple[_Section, list[str]]:
    """1. The convergence table, the case-status table and the convergence figure."""
    conv_rows = [_conv_cells(r) for r in run.rows]
    conv_header = [h for _, h, _ in CONV_COLUMNS]
    parts = [_html_table(conv_header, [[c[1] for c in r] for r in conv_rows], "convergence",
                         [[(c[0], c[2]) for c in r] for r in conv_rows]) if conv_rows else
             '<p class="note">No completed iteration yet.</p>']
    sh, srows = _status_table(run)
    parts.append("<p>Case status per iteration (kernel flags; a flagged case is still scored unless its state is "
                 "non-finite):</p>" + _html_table(sh, srows, "status"))
    figs = [f for f in [fig] if f]
    md = ["## 1. Convergence (Table 4.5 form)", "", _md_table(conv_header, [[c[1] for c in r] for r in conv_rows]),
          "", "Case status per iteration:", "", _md_table(sh, srows), ""]
    return ("convergence", "1. Convergence (Table 4.5 form)", figs, parts), md


def _estimate_section(run: _Run, last, est_rows: list, fig) -> tuple[_Section, list[str]]:
    """3. The estimate of the last iteration against the a-priori, as a figure and a table."""
    figs = [f for f in [fig] if f]
    cells = [_param_row_cells(r) for r in est_rows]
    parts = [f"<p>Final estimate: mean and standard deviation of the parameters of {html.escape(_of(run, last))} "
             "(as <code>analysis.final_estimate</code>); angles in degrees, gyro biases in deg/h, scale "
             "factors in ppm.</p>" + _html_table(PARAM_HEADER, cells, "estimate")]
    if not run.truth_params:
        parts.append("<p>The run's flight has no truth group: the truth columns are empty.</p>")
    md = [f"## 3. Final estimate ({'weighted posterior' if last == POSTERIOR else f'iteration {last} valid cases'})",
          "", _md_table(PARAM_HEADER, cells), ""]
    return ("estimate", "3. Initial-state and IMU-error estimate", figs, parts), md


def _bands_section(run: _Run, summ, last, drawn: dict) -> _Section:
    """4. Trajectory and atmosphere bands of the last iteration (none without its summary)."""
    figs, parts = [], []
    if summ is None:
        parts.append(f'<p class="note">{"The posterior" if last == POSTERIOR else f"Iteration {last}"} has no '
                     "summary group (profiles were not kept), so no bands.</p>")
    else:
        figs += [f for f in (drawn[k] for k in ("trajectory", "trajectory_errors", "atmosphere_time",
                                               "atmosphere_altitude")) if f]
        f, notes = drawn["uncertainty"]
        if f:
            figs.append(f)
            parts += [n if n.startswith("<pre>") else f"<p>{html.escape(n)}</p>" for n in notes]
        if not run.truth_profiles:
            parts.append("<p>The run's flight has no truth group: no truth profiles are overlaid.</p>")
    title = "the weighted posterior" if last == POSTERIOR else f"iteration {last}"
    return ("bands", f"4. Trajectory and atmosphere, {title}", figs, parts)


def _histograms_section(state, landing) -> tuple[_Section, list[str]]:
    """5. Histograms of the last iteration and the χ² table (``state``, ``landing``: drawn
    figure and χ² rows)."""
    figs = [f for f, _ in (state, landing) if f]
    gcells = [_gof_cells(g) for g in state[1] + landing[1]]
    parts = ["<p>Pearson χ² goodness of fit at 5 % significance (method.md §9).</p>"
             + _html_table(GOF_HEADER, gcells, "gof")] if gcells else []
    md = ["## 5. χ² goodness of fit", "", _md_table(GOF_HEADER, gcells), ""] if gcells else []
    return ("histograms", "5. Histograms and χ² goodness of fit", figs, parts), md


def _write_pages(run: _Run, out: Path, sections: list[_Section], md: list[str], fads_notes: list[str]) -> None:
    """Assemble the sections into index.html and summary.md (written atomically, the index last)."""
    last = run.iterations[-1]
    attrs = run.tree.attrs
    title = attrs.get("title", f"run {run.path.name}")
    meta = [("run", str(run.path)), ("complete", "yes" if run.complete else "no (partial)"),
            ("created", attrs.get("date_created", "–")), ("config hash", attrs.get("config_hash", "–")[:16]),
            ("flight", attrs.get("flight_path", "–")), ("source", attrs.get("source", "–")),
            ("constraint", (f"landing site, {run.mode}, R = {run.radius:g} m" if run.radius else "landing site")),
            ("iterations", f"{len(run.iterations)} (last: {last})")]
    body = [f"<h1>{html.escape(title)}</h1>",
            "<table id=\"meta\"><tbody>" + "".join(f"<tr><th>{html.escape(a)}</th><td>{html.escape(str(b))}</td></tr>"
                                                  for a, b in meta) + "</tbody></table>"]
    body += [f'<p class="note">{html.escape(n)}</p>' for n in run.notes]
    body.append("<nav><b>Contents</b><ul>" + "".join(f'<li><a href="#sec-{sid}">{html.escape(st)}</a></li>'
                                                   for sid, st, _, _ in sections) + "</ul></nav>")
    all_figs = []
    for sid, st, figs, parts in sections:
        body.append(f'<h2 id="sec-{sid}">{html.escape(st)}</h2>')
        body += parts
        body += [_html_figure(f) for f in figs]
        all_figs += figs
    cfg_text = attrs.get("config_toml", "")
    if cfg_text:
        body.append(f"<details><summary>Run configuration</summary><pre>{html.escape(cfg_text)}</pre></details>")
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">" + GENERATOR +
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>\n" + "\n".join(body)
            + "\n</body></html>\n")
    index = out / "index.html"
    head = [f"# {title}", ""] + [f"- **{a}**: {b}" for a, b in meta] + [""] + [f"> {n}" for n in run.notes]
    figmd = ["## Figures", ""] + [f"![{f.title}]({f.name})\n\n**{f.title}.** {f.caption}\n" for f in all_figs]
    fads_md = ["## 6. FADS", ""] + [html.unescape(n.replace("<code>", "`").replace("</code>", "`"))
                                    for n in fads_notes]
    _atomic_write(out / "summary.md", "\n".join(head + [""] + md + fads_md + [""] + figmd) + "\n")
    _atomic_write(index, page)
