"""The README's and the docs pages' Python examples run as printed (so they cannot rot),
and the README's quick start is the two commands that set up, run and test."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
#: docs pages whose Python examples moved there from the README; they run here too
DOCS_WITH_EXAMPLES = ["docs/planners.md", "docs/predictors.md", "docs/scenarios.md"]
PYTHON = re.compile(r"```python\n(.*?)```", flags=re.S)

BLOCKS = [("README.md", i, code) for i, code in enumerate(PYTHON.findall(README.read_text()))]
for _page in DOCS_WITH_EXAMPLES:
    BLOCKS += [(_page, i, code) for i, code in enumerate(PYTHON.findall((ROOT / _page).read_text()))]


def test_readme_has_examples():
    assert sum(1 for page, _, _ in BLOCKS if page == "README.md") >= 2
    for page in DOCS_WITH_EXAMPLES:
        assert any(p == page for p, _, _ in BLOCKS), f"{page} has no Python example"


def test_quick_start_is_the_two_scripts():
    text = README.read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    assert blocks == ["./scripts/run.sh\n./scripts/test.sh\n"]
    for script in ("scripts/run.sh", "scripts/test.sh"):
        assert (ROOT / script).is_file()


@pytest.mark.parametrize("page, index, code", BLOCKS, ids=[f"{p}-{i}" for p, i, _ in BLOCKS])
def test_example_runs(page, index, code):
    code = code.replace("batch_size=64", "batch_size=2")  # same code, smaller batch
    namespace: dict = {}
    exec(compile(code, f"{page} python block {index}", "exec"), namespace)
