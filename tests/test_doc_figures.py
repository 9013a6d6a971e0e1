"""The docs' generated tables (bench/doc_figures.py): each equals what its benchmark's JSON
renders, the JSON comes from a clean commit of this repository, and the doc names the command
that wrote it."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest
from bench import doc_figures

REGIONS = [region for doc in doc_figures.doc_files() for region in doc_figures.regions(doc)]


def test_the_docs_have_generated_tables():
    assert {region.json_path.name for region in REGIONS} >= {"ros_two_stages.json"}


def test_every_generated_table_equals_its_json():
    assert doc_figures.stale() == []


@pytest.mark.parametrize("region", REGIONS, ids=lambda region: region.where)
def test_the_figures_come_from_a_clean_commit_and_a_named_command(region):
    data = doc_figures.load_figures(region)
    assert data["git"]["dirty"] is False, f"{region.json_path}: made from a changed tree"
    commit = data["git"]["commit"]
    ancestor = subprocess.run(
        ["git", "merge-base", "--is-ancestor", commit, "HEAD"], cwd=doc_figures.ROOT
    )
    assert ancestor.returncode == 0, f"{commit} is not in this repository's history"
    relative = region.json_path.relative_to(doc_figures.ROOT)
    assert f"--out {relative}" in region.doc.read_text(), "no command in the doc writes it"


def test_a_figure_that_changes_is_caught(tmp_path):
    """A copy of the docs whose JSON has one figure changed: the check names the table."""
    region = next(r for r in REGIONS if r.json_path.name == "ros_two_stages.json")
    shutil.copytree(doc_figures.ROOT / "docs", tmp_path / "docs")
    shutil.copy(doc_figures.ROOT / "README.md", tmp_path / "README.md")
    assert doc_figures.stale(tmp_path) == []
    copy = tmp_path / region.json_path.relative_to(doc_figures.ROOT)
    data = json.loads(copy.read_text())
    first = next(iter(data["results"].values()))
    first["dropped"] += 1
    copy.write_text(json.dumps(data))
    assert doc_figures.stale(tmp_path) == [region.where]
    assert doc_figures.write(tmp_path) == 1 and doc_figures.stale(tmp_path) == []
    lines = (tmp_path / region.doc.relative_to(doc_figures.ROOT)).read_text().splitlines()
    assert f"| {first['dropped']} / {first['lost']} |" in "\n".join(lines)


def test_a_region_without_its_end_is_an_error(tmp_path):
    doc = tmp_path / "README.md"
    doc.write_text("<!-- figures: docs/figures/x.json bench.bench_ros:markdown_table -->\n| a |\n")
    with pytest.raises(doc_figures.FiguresError, match=r"README.md:1: no <!-- /figures -->"):
        list(doc_figures.regions(doc, tmp_path))
