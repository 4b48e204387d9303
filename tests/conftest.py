"""Shared fixtures: job files written from a dict, over one of the project's jobs."""

from __future__ import annotations

import itertools
import json
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

JOBS = Path(__file__).resolve().parents[1] / "jobs"


def toml_text(values: dict) -> str:
    """``values`` as TOML: top-level keys, then a ``[section]`` (``[section.sub]``) a table."""
    lines = [f"{k} = {_value(v)}" for k, v in values.items() if not isinstance(v, dict)]
    for name, table in values.items():
        if isinstance(table, dict):
            lines += _table(name, table)
    return "\n".join(lines) + "\n"


def _table(name: str, table: dict) -> list[str]:
    lines = [f"\n[{name}]"]
    lines += [f"{k} = {_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    for k, sub in table.items():
        if isinstance(sub, dict):
            lines += _table(f"{name}.{k}", sub)
    return lines


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float, str)):
        return json.dumps(v)  # TOML's basic strings take JSON's escapes
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"no TOML value for {v!r}")


def merged(base: dict, changes: dict) -> dict:
    """``base`` with ``changes`` laid over it, table by table."""
    out = dict(base)
    for k, v in changes.items():
        out[k] = merged(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


@pytest.fixture(scope="session")
def job_file(tmp_path_factory) -> Callable[..., Path]:
    """A factory of job files: ``job_file({"ga": {"population": 30}})`` writes the paper's
    active job (``base``, a file of ``jobs/``; None: an empty job) with those keys changed,
    and returns its path (``name``: the file's name, else a new one each call)."""
    folder = tmp_path_factory.mktemp("jobs")
    numbers = itertools.count()

    def make(
        changes: dict | None = None, base: str | None = "paper-active", name: str | None = None
    ) -> Path:
        raw = tomllib.loads((JOBS / f"{base}.toml").read_text()) if base else {}
        path = folder / (name or f"job-{next(numbers)}.toml")
        path.write_text(toml_text(merged(raw, changes or {})))
        return path

    return make
