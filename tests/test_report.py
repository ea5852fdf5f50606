"""The run report: every figure exists, is referenced, has its declared size; the tables are the store's.

The tests need a finished smoke run. They use the session fixture ``smoke_run_path`` when
tests/conftest.py provides one, else the run named by the environment variable
``INSTAR_TEST_RUN`` (for example ``INSTAR_TEST_RUN=/tmp/smoke/run``), else they skip.
"""

from __future__ import annotations

import ast
import math
import os
import shutil
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from instar_dask import analysis  # noqa: E402
from instar_dask.analysis.report import fads as report_fads  # noqa: E402
from instar_dask.analysis.report import load as report_load  # noqa: E402
from instar_dask.analysis.report import page as report  # noqa: E402
from instar_dask.store import RunStore, open_run  # noqa: E402


@pytest.fixture(scope="module")
def report_run(request) -> Path:
    """Path of a finished smoke run (conftest's smoke_run_path, else $INSTAR_TEST_RUN, else skip)."""
    try:
        return Path(request.getfixturevalue("smoke_run_path"))
    except pytest.FixtureLookupError:
        pass
    env = os.environ.get("INSTAR_TEST_RUN")
    if env and (Path(env) / "manifest.json").exists():
        return Path(env)
    pytest.skip("no finished smoke run: provide the smoke_run_path fixture or set INSTAR_TEST_RUN")


class _Page(HTMLParser):
    """The parts of index.html the tests look at."""

    def __init__(self):
        super().__init__()
        self.imgs, self.links, self.scripts, self.figures, self.captions = [], [], [], 0, []
        self.tables: dict[str, list[list[tuple[dict, str]]]] = {}
        self._table = self._row = self._cell = self._caption = None
        self.has_style = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a)
        elif tag in ("a", "link"):
            self.links.append(a.get("href", ""))
        elif tag == "script":
            self.scripts.append(a)
        elif tag == "style":
            self.has_style = True
        elif tag == "figure":
            self.figures += 1
        elif tag == "figcaption":
            self._caption = []
        elif tag == "table":
            self._table = a.get("id", f"table{len(self.tables)}")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = (a, [])

    def handle_endtag(self, tag):
        if tag == "figcaption" and self._caption is not None:
            self.captions.append("".join(self._caption).strip())
            self._caption = None
        elif tag in ("td", "th") and self._cell is not None:
            self._row.append((self._cell[0], "".join(self._cell[1]).strip()))
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[1].append(data)
        if self._caption is not None:
            self._caption.append(data)


def _parse(index: Path) -> _Page:
    p = _Page()
    p.feed(index.read_text(encoding="utf-8"))
    return p


@pytest.fixture(scope="module")
def written(report_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    index = report.write_report(report_run, out)
    return index, out


def test_returns_index_html_and_writes_summary_md(written):
    index, out = written
    assert index == out / "index.html" and index.stat().st_size > 0
    assert (out / "summary.md").stat().st_size > 0


def test_every_referenced_figure_exists_and_every_png_is_referenced(written):
    index, out = written
    page = _parse(index)
    srcs = [i["src"] for i in page.imgs]
    assert srcs, "no figures in the report"
    for s in srcs:
        assert "/" not in s and "\\" not in s and ":" not in s, f"not a relative link into the report: {s}"
        assert (out / s).is_file(), f"{s} is referenced but missing"
    assert sorted(set(srcs)) == sorted(srcs), "a figure is referenced twice"
    assert set(srcs) == {p.name for p in out.glob("*.png")}, "written PNGs and referenced PNGs differ"
    # every figure has a title and a caption that explains it
    assert page.figures == len(srcs) == len(page.captions)
    assert all(len(c) > 80 for c in page.captions), page.captions
    assert all(i.get("alt") for i in page.imgs)


def test_pngs_have_their_declared_pixel_size_and_content(written):
    from matplotlib.image import imread

    index, out = written
    for img in _parse(index).imgs:
        path = out / img["src"]
        assert path.stat().st_size > 1000
        a = imread(path)
        assert a.shape[:2] == (int(img["height"]), int(img["width"])), img["src"]
        assert a.shape[1] >= 800 and a.shape[0] >= 300, f"{img['src']} is too small to read: {a.shape}"
        assert float(np.std(a[..., :3])) > 0.01, f"{img['src']} looks blank"


def test_html_is_self_contained(written):
    index, _ = written
    text = index.read_text(encoding="utf-8")
    page = _parse(index)
    assert page.has_style and not page.scripts
    assert "<link" not in text
    for href in page.links:
        assert href.startswith("#"), f"external link {href}"
    for img in page.imgs:
        assert not img["src"].startswith(("http:", "https:", "data:", "/"))


def test_convergence_table_is_the_stores(written, report_run):
    index, _ = written
    rows = [r for r in _parse(index).tables["convergence"] if r and "data-key" in r[0][0]]
    conv = open_run(report_run)["convergence"].to_dataset().load()
    manifest = RunStore(report_run).manifest()["iterations"]
    assert len(rows) == conv.sizes["iteration"] == len(manifest)
    for i, row in enumerate(rows):
        cells = {a["data-key"]: (float(a["data-value"]), text) for a, text in row}
        assert set(cells) >= {"iteration", "cases", "valid", "valid_pct", "mean_distance_m", "wall_s"}
        for key, (value, text) in cells.items():
            stored = float(conv["iteration"].values[i]) if key == "iteration" else float(conv[key].values[i])
            assert value == stored or (math.isnan(value) and math.isnan(stored)), (key, i)
            if key in manifest[i]:
                assert value == float(manifest[i][key]), (key, i)
            decimals = len(text.split(".")[1]) if "." in text else 0
            assert abs(float(text) - stored) <= 0.5 * 10.0 ** -decimals + 1e-12, (key, text, stored)
    valid = [int(float(a["data-value"])) for r in rows for a, _ in r if a["data-key"] == "valid"]
    assert valid == [s["valid"] for s in analysis.run_summary(report_run)["iterations"]]


def test_expected_figures_and_sections(written, report_run):
    index, out = written
    run = open_run(report_run)
    names = {p.name for p in out.glob("*.png")}
    iters = analysis.iterations(run)
    assert "fig_convergence.png" in names and "fig_estimate.png" in names
    assert {f"fig_landing_iteration_{k:03d}.png" for k in iters} <= names
    assert {"fig_hist_initial_state.png", "fig_hist_landing_site.png"} <= names
    if "summary" in run[f"iteration_{iters[-1]:03d}"].children:
        assert {"fig_trajectory_vs_time.png", "fig_atmosphere_vs_time.png", "fig_atmosphere_vs_altitude.png"} <= names
        assert ("fig_trajectory_error_vs_time.png" in names) == bool(analysis.truth_of(run))
    text = index.read_text(encoding="utf-8")
    # ellipses are labelled by probability, never by "3σ"
    for label in ("39.3 %", "86.5 %", "98.9 %"):
        assert label in text
    if "fads" not in run.children:
        assert "No FADS results in this run" in text
        assert not any(n.startswith("fig_fads") for n in names)
    page = _parse(index)
    est = page.tables["estimate"]
    fe = analysis.final_estimate(run)
    assert [r[0][1] for r in est[1:]] == list(fe)
    gof = page.tables["gof"]
    assert all(r[-1][1] in ("accept", "reject") or r[-1][1].startswith("not computed") for r in gof[1:])


def test_summary_md_has_the_tables_and_existing_figures(written, report_run):
    _, out = written
    md = (out / "summary.md").read_text(encoding="utf-8")
    for r in RunStore(report_run).manifest()["iterations"]:
        assert f"| {r['iteration']} | {r['cases']} | {r['valid']} | {r['valid_pct']:.2f} |" in md
    import re

    for name in re.findall(r"\]\(([^)]+\.png)\)", md):
        assert (out / name).is_file()


def test_without_profiles_or_truth_and_rewrite(report_run, tmp_path, monkeypatch):
    """Profiles are never read (in a copy every profile chunk is garbage of the same size: the
    store's structure is whole, but a read would fail), a flight without truth degrades, and a
    rewrite replaces the old report's figures but nothing else in the directory."""
    run_copy = tmp_path / "run"
    shutil.copytree(report_run, run_copy)
    for p in (run_copy / "cube.zarr").glob("iteration_*/profiles/*/c/**/*"):
        if p.is_file() and p.relative_to(run_copy / "cube.zarr").parts[2] not in ("time", "case"):  # indexes: read on open
            p.write_bytes(b"\xff" * p.stat().st_size)
    monkeypatch.setattr(report_load, "_truth_interpolators", lambda flight: None)
    monkeypatch.setattr(analysis, "truth_of", lambda run: {})
    out = tmp_path / "report"
    report.write_report(run_copy, out)  # an earlier report, with a stale figure and a user's note
    (out / "fig_stale_from_an_old_report.png").write_bytes(b"x")
    (out / "notes.txt").write_text("kept")
    index = report.write_report(run_copy, out)
    page = _parse(index)
    srcs = {i["src"] for i in page.imgs}
    assert srcs == {p.name for p in out.glob("*.png")}
    assert "fig_trajectory_error_vs_time.png" not in srcs
    assert {"fig_estimate.png", "fig_trajectory_vs_time.png"} <= srcs
    assert "no truth group" in index.read_text(encoding="utf-8")
    assert (out / "notes.txt").read_text() == "kept"


def test_fads_section_degrades_and_draws_when_present(tmp_path):
    import xarray as xr

    figs, notes = report_fads._fads_section(None, None, tmp_path)
    assert figs == [] and "No FADS results in this run" in notes[0]
    t = np.linspace(540.0, 800.0, 120)
    stats = ["mean", "std", "p0.135", "p16", "p50", "p84", "p99.865", "count"]
    off = np.array([0.0, 0.01, -0.03, -0.01, 0.0, 0.01, 0.03, 50])[:, None]

    def band(base):
        return (("stat", "time"), base + off * np.ones_like(t))

    coords = {"stat": stats, "time": t}
    fads = xr.Dataset({"ca_meads": band(1.5), "ca_aerodb_meads": band(1.48), "mach_meads": band(20.0)}, coords=coords)
    summary = xr.Dataset({"axial_force_coefficient": band(1.49)}, coords=coords)
    figs, notes = report_fads._fads_section(fads, summary, tmp_path)
    assert [f.name for f in figs] == ["fig_fads_vs_time.png", "fig_fads_ca_comparison.png"]
    assert all((tmp_path / f.name).is_file() for f in figs) and not notes
    figs, notes = report_fads._fads_section(xr.Dataset({"x": ("n", np.zeros(3))}), summary, tmp_path)
    assert figs == [] and "no (stat, time) statistics" in notes[0]
    # the caveat on independent per-point Cp draws, only when the run used them
    from instar_dask.config import DispersionConfig

    for disp, shown in ((DispersionConfig(cp=True), True), (DispersionConfig(cp=True, cp_correlation_points=2.0), False),
                        (DispersionConfig(cp=False), False), (None, False)):
        _, notes = report_fads._fads_section(fads, summary, tmp_path, disp)
        assert any("dispersed independently at every grid point" in n for n in notes) == shown, disp


def test_report_uses_no_pyplot_and_no_zarr():
    files = sorted(Path(report.__file__).parent.glob("*.py"))
    assert len(files) > 2, files
    for path in files:
        src = path.read_text()
        mods = set()
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.Import):
                mods.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods.add(node.module)
        assert not any(m.startswith("matplotlib.pyplot") or m == "zarr" for m in mods), (path.name, mods)
        assert "matplotlib.use(" not in src, path.name


def test_worker_processes_write_the_same_report(written, report_run, tmp_path):
    """Figures drawn by two worker processes are byte for byte those drawn in this process."""
    _, out = written
    par = report.write_report(report_run, tmp_path / "par", workers=2).parent
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(p.name for p in par.iterdir())
    for name in names:
        assert (out / name).read_bytes() == (par / name).read_bytes(), name


def test_a_sampled_scatter_states_its_count(report_run):
    """A landing layer larger than the cap is drawn from a seeded sample, and says so."""
    from instar_dask.analysis.report import landing

    run = report_load._load(report_run)
    d = landing._landing_points(run, 0, 10)
    again = landing._landing_points(run, 0, 10)
    n = d.allpts.shape[0]
    assert d.ia.size == 10 < n and np.array_equal(d.ia, again.ia)
    assert f"Shown: 10 of the {n:,} cases" in landing._landing_caption(0, d, True, False)
    assert landing._shown(10, n) == f"(10 of {n:,} shown)" and landing._shown(n, n) == f"({n:,})"


def test_png_bytes_round_trip():
    """The report's PNG writer: lossless (Pillow reads back the same pixels), RGB when opaque,
    RGBA otherwise, with the figure resolution recorded."""
    import io

    from PIL import Image

    from instar_dask.analysis.report.draw import png_bytes

    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 256, (37, 53, 4), dtype=np.uint8)
    rgba[..., 3] = 255
    im = Image.open(io.BytesIO(png_bytes(rgba, 100)))
    assert im.mode == "RGB" and im.size == (53, 37)
    assert np.array_equal(np.asarray(im), rgba[..., :3])
    assert im.info["dpi"] == pytest.approx((100, 100), abs=0.01)
    rgba[5, 7, 3] = 10
    im = Image.open(io.BytesIO(png_bytes(rgba, 72)))
    assert im.mode == "RGBA" and np.array_equal(np.asarray(im), rgba)


def test_truth_sampled_at_the_report_times_is_the_truth_there():
    """What the drawing processes receive (the truth at the summary's times) equals the truth
    at its own rate there, NaN outside its window included."""
    t = np.linspace(0.0, 100.0, 20_001)
    y = np.where((t > 3.0) & (t < 90.0), np.sin(t / 7.0) * 1e3, np.nan)
    full = report_load._Interpolated(t, y)
    x = np.arange(-2.0, 104.0, 1.0) + 0.25
    sampled = full.sampled(x)
    assert sampled.t.size < 110
    np.testing.assert_array_equal(sampled(x), full(x))
    assert np.isnan(sampled(x)).sum() == np.isnan(full(x)).sum() > 0
