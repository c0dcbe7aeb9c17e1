"""``docs/foxglove-layout.json`` is the layout :mod:`sectormap.tools.foxglove.layout` builds,
and names only topics sectormap writes."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

pytest.importorskip("foxglove")
from sectormap.tools.foxglove import messages as fm  # noqa: E402
from sectormap.tools.foxglove.layout import layout_json  # noqa: E402

DOC = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"


def test_the_documented_layout_is_the_built_one():
    assert DOC.read_text() == layout_json(), "regenerate docs/foxglove-layout.json"


def test_the_layout_names_only_our_topics():
    text = json.dumps(json.loads(DOC.read_text()))
    topics = set(re.findall(r'"(/[a-z]+)', text))
    assert topics and topics <= set(fm.TOPICS)
