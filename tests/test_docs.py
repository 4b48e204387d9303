"""The documents against the code: CI's commands, links, and every job key."""

import re
from pathlib import Path

from distga.config import SCHEMA, TOP_LEVEL

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def test_the_readme_gives_the_commands_ci_runs():
    readme = (REPO / "README.md").read_text()
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    test = ci[ci.index(next(ln for ln in ci if "(keep the two identical)" in ln)) + 1]
    assert test.startswith("python3 -m venv .venv && ") and test in readme
    first = "python3 -m venv .venv && .venv/bin/pip install -q -e '.[mpich]' && .venv/bin/mpiexec"
    assert first in readme and "run jobs/paper-active.toml --out paper-active.h5" in readme


def test_every_relative_link_of_the_documents_leads_to_a_file():
    links = 0
    for doc in DOCS:
        for target in re.findall(r"\]\(([^)]+)\)", doc.read_text()):
            if "://" in target:
                continue
            path = target.split("#")[0]
            if path:
                assert (doc.parent / path).exists(), (doc.name, target)
                links += 1
    assert links > 20


def test_every_job_key_is_in_jobs_md():
    text = (REPO / "docs" / "jobs.md").read_text()
    sections = dict(re.findall(r"^### ([^\n]+)\n(.*?)(?=^### |^## |\Z)", text, re.M | re.S))

    def documented(key: str, where: str, section: str = "") -> bool:
        forms = (f"`{key}`", f"`{key} =", f"[{section}.{key}]")
        return any(form in where for form in forms)

    for key in TOP_LEVEL:
        assert documented(key, sections["Top level"]), key
    for section, keys in SCHEMA.items():
        where = sections[f"`[{section}]`"]
        for key in keys:
            assert documented(key, where, section), f"{section}.{key}"
