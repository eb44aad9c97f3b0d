"""docs/api.md runs: its ```python blocks, in order, in one namespace (a tiny model, CPU, a few seconds)."""

from __future__ import annotations

import re
from pathlib import Path

PAGE = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def test_the_api_page_runs_as_written(tmp_path, monkeypatch, one_torch_thread):
    blocks = re.findall(r"^```python\n(.*?)^```", PAGE.read_text(encoding="utf-8"), flags=re.S | re.M)
    assert len(blocks) >= 5  # build, predict on arrays, load, AcfLoss, the terms and their oracle
    monkeypatch.chdir(tmp_path)  # the page writes demo.pt in the working folder
    namespace: dict = {}
    for index, block in enumerate(blocks):
        exec(compile(block, f"{PAGE}:block {index + 1}", "exec"), namespace)
    assert (tmp_path / "demo.pt").is_file() and namespace["disparity"].shape == (30, 50)
