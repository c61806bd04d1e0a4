"""The docs stay wired: every public module has an API page entry, every page is in the nav.

`make docs` (CI) builds the site with warnings as errors; these checks catch what a build
does not: a new module missing from `docs/api/`, a new page missing from `mkdocs.yml`'s
nav, a README link to a file that is gone.
"""

from __future__ import annotations

import re
from pathlib import Path

from test_module_tests import public_modules

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def documented_modules() -> set[str]:
    """Dotted names rendered by `::: name` lines of docs/api/*.md."""
    names = set()
    for page in (DOCS / "api").glob("*.md"):
        for name in re.findall(r"^::: *([\w.]+)", page.read_text(), flags=re.M):
            # integrations/ is collected from its folder, rendered as torchrl_aops.integrations
            names.add("torchrl_aops." + name if name.startswith("integrations.") else name)
    return names


def nav_pages() -> list[str]:
    """The `.md` files named in mkdocs.yml's nav."""
    text = (ROOT / "mkdocs.yml").read_text()
    nav = text[text.index("\nnav:") :]
    return re.findall(r":\s*([\w./-]+\.md)\s*$", nav, flags=re.M)


def test_every_public_module_is_in_the_api_reference():
    missing = sorted(set(public_modules()) - documented_modules())
    assert not missing, (
        "Public modules without an API entry; add `::: <module>` to the wing's page in "
        "docs/api/ (integrations: `::: integrations.<module>` with a `heading:` option):\n"
        + "\n".join(missing)
    )


def test_api_entries_name_existing_modules():
    stale = sorted(documented_modules() - set(public_modules()))
    assert not stale, f"docs/api/ documents modules that do not exist: {stale}"


def test_every_page_is_in_the_nav_and_every_nav_entry_exists():
    pages = {str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md")}
    nav = nav_pages()
    assert nav and len(nav) == len(set(nav))
    assert not sorted(set(nav) - pages), "mkdocs.yml nav names missing pages"
    assert not sorted(pages - set(nav)), "docs pages missing from mkdocs.yml nav"


def test_readme_links_point_to_files():
    readme = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme)
    local = [link for link in links if not re.match(r"\w+://", link)]
    assert local, "the README links to docs/"
    assert not [link for link in local if not (ROOT / link).exists()]
    assert len(readme.splitlines()) <= 160, "the README is for users: keep it short"
