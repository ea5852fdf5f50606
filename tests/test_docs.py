"""The README stays true: its test command is CI's, its schema and store tables are the registries', its
calibration table is the published studies'."""

from pathlib import Path

from instar_dask.inputs import schema
from instar_dask.store import registry

ROOT = Path(__file__).resolve().parent.parent


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    cmd = 'python3.12 -m venv .venv && .venv/bin/pip install -q -e ".[test]" && .venv/bin/python -m pytest -q'
    assert cmd in readme
    assert '-m venv .venv && .venv/bin/pip install -q -e ".[test]" && .venv/bin/python -m pytest -q' in ci


def test_readme_schema_table_is_current():
    assert schema.markdown_table() in (ROOT / "README.md").read_text()


def test_readme_run_store_table_is_current():
    assert registry.markdown_table() in (ROOT / "README.md").read_text()


def test_readme_calibration_table_is_the_published_studies():
    from instar_dask.analysis import calibration

    assert calibration.markdown_table(ROOT / "data" / "calibration") in (ROOT / "README.md").read_text()
