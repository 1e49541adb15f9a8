"""The README's relative links point at files of the repository (a fresh clone has them)."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_links_resolve():
    text = (ROOT / "README.md").read_text()
    links = [target for target in re.findall(r"\]\(([^)\s]+)\)", text)
             if not re.match(r"[a-z]+://|#", target)]
    assert links, "the README links to its measured-results pages"
    missing = [target for target in links if not (ROOT / target.split("#")[0]).is_file()]
    assert not missing, missing
