"""The user documentation says what the code does: the node's parameter table and
config/predictor.yaml are the node's declarations, and every link of README.md and docs/ leads to
a file and heading that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from pcpnet_ros.ros.node_settings import FIXED, PredictorSettings, parameter_table

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_the_node_page_holds_the_parameter_table_of_the_declarations():
    assert parameter_table() in (ROOT / "docs" / "node.md").read_text()


def test_the_parameter_file_sets_every_parameter_to_its_default_and_names_the_fixed_ones():
    text = (ROOT / "config" / "predictor.yaml").read_text()
    values = yaml.safe_load(text)["pcpnet_predictor"]["ros__parameters"]
    defaults = PredictorSettings()
    assert set(values) == set(parameter_table_names())
    for name, value in values.items():
        assert value == getattr(defaults, name), name
    header = text.split("pcpnet_predictor:")[0]
    listed = re.search(r"Fixed once the node runs.*?works\): (.*?)\.\n", header, re.DOTALL)
    assert listed is not None
    names = {name.strip() for name in re.sub(r"#", " ", listed.group(1)).split(",")}
    assert names == set(FIXED)


def parameter_table_names() -> list[str]:
    return re.findall(r"^\| `(\w+)` \|", parameter_table(), re.MULTILINE)


def _anchors(page: Path) -> set[str]:
    """GitHub's anchors of the page's headings (outside code blocks)."""
    anchors, fenced = set(), False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            title = re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower())
            anchors.add(title.replace(" ", "-"))
    return anchors


@pytest.mark.parametrize("page", PAGES, ids=lambda page: str(page.relative_to(ROOT)))
def test_every_link_leads_to_a_file_and_heading_that_exist(page):
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if target.startswith(("http://", "https://")):
            continue
        path, _, anchor = target.partition("#")
        linked = (page.parent / path).resolve() if path else page
        assert linked.exists(), f"{page.name}: {target}"
        if anchor:
            assert anchor in _anchors(linked), f"{page.name}: {target}"
