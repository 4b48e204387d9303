"""Job files: TOML, validated against a schema before any compute.

Every key has a type, a range or a set of allowed values and a default; an
unknown section or key, a wrong type or an out-of-range value is a
``JobError`` that names the key and what is allowed. ``--set section.key=value``
overrides are parsed as TOML values and validated the same way. ``job_text``
writes the resolved job back as TOML (the text stored in every run log).
"""

from __future__ import annotations

import json
import math
import os
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .ga import FitnessConfig, GAConfig
from .problems import PROBLEMS
from .problems.suspension import steps_of
from .schema import MAX_ISLANDS, SCHEMA, TOP_LEVEL, JobError, coerce


@dataclass(frozen=True)
class Job:
    """A validated job: the resolved values of every key."""

    values: dict[str, Any]

    @property
    def seed(self) -> int:
        return self.values["seed"]

    def section(self, name: str) -> dict[str, Any]:
        return self.values[name]

    def problem_spec(self) -> dict:
        """The description ``make_problem`` builds the job's problem from: its kind and
        the ``[problem]`` keys that kind reads (an empty table left out)."""
        p = self.values["problem"]
        spec = {"problem": p["kind"]}
        for k in PROBLEMS.get(p["kind"]).keys:
            if not (isinstance(p[k], dict) and not p[k]):
                spec[k] = p[k]
        if "bounds" in spec:
            spec["bounds"] = {k: tuple(v) for k, v in spec["bounds"].items()}
        return spec

    def ga_config(self) -> GAConfig:
        return GAConfig(**self.values["ga"])

    def hybrid_config(self):
        from .hybrid import HybridConfig

        return HybridConfig(**self.values["hybrid"])

    def fitness_config(self) -> FitnessConfig:
        return FitnessConfig(**self.values["fitness"])

    def text(self) -> str:
        return job_text(self.values)


def _check_bounds(bounds: dict) -> dict:
    out = {}
    for name, lu in bounds.items():
        where = f"problem.bounds.{name}"
        if (
            not isinstance(lu, list)
            or len(lu) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in lu)
        ):
            raise JobError(f"{where}: expected [lower, upper] (two numbers); got {lu!r}")
        try:
            lo, hi = float(lu[0]), float(lu[1])
        except OverflowError:
            raise JobError(f"{where}: a bound is out of range; need finite numbers") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise JobError(f"{where}: need 0 <= lower < upper, both finite; got [{lo}, {hi}]")
        out[name] = [lo, hi]
    return out


def validate(raw: dict, stored: bool = False) -> Job:
    """Check a parsed TOML document against ``SCHEMA``; fill defaults. ``stored``:
    a run log's job, as an earlier version ran it: ``[problem]`` keys that the job's kind
    does not read, and island limits added since, are let through."""
    values: dict[str, Any] = {}
    for k, v in raw.items():
        if k in TOP_LEVEL:
            continue
        if k not in SCHEMA:
            allowed = ", ".join(list(TOP_LEVEL) + [f"[{s}]" for s in SCHEMA])
            raise JobError(
                f"unknown {'section' if isinstance(v, dict) else 'key'} {k!r}; allowed: {allowed}"
            )
        if not isinstance(v, dict):
            raise JobError(f"{k}: expected a table [{k}]; got {v!r}")
    for k, key in TOP_LEVEL.items():
        values[k] = coerce(k, key, raw[k]) if k in raw else key.default
    for section, keys in SCHEMA.items():
        given = raw.get(section, {})
        for k in given:
            if k not in keys:
                raise JobError(f"[{section}]: unknown key {k!r}; allowed: {', '.join(keys)}")
        out = {}
        for k, key in keys.items():
            if k in given:
                out[k] = coerce(f"{section}.{k}", key, given[k])
            else:
                out[k] = key.default
        values[section] = out
    values["problem"]["bounds"] = _check_bounds(values["problem"]["bounds"])
    if "class" in raw.get("problem", {}) and "kind" not in raw["problem"]:
        values["problem"]["kind"] = "class"  # a class alone names the kind
    _check_user_problem(values["problem"])
    if not stored:
        _check_kind_keys(values["problem"])
    _cross_checks(values, new=not stored)
    return Job(values)


def _check_kind_keys(prob: dict) -> None:
    """A ``[problem]`` key that the job's kind does not read is an error (unless it has
    its default value, as a stored job lists every key)."""
    mine = PROBLEMS.get(prob["kind"]).keys
    for k, key in SCHEMA["problem"].items():
        if k == "kind" or k in mine or prob[k] == key.default:
            continue
        readers = [name for name in PROBLEMS if k in PROBLEMS.get(name).keys]
        raise JobError(
            f"problem.{k}: only the {' or '.join(readers)} problem reads it (this job's "
            f"problem.kind is {prob['kind']!r}); remove it or set kind = {readers[0]!r}"
        )


def _check_user_problem(prob: dict) -> None:
    """``problem.class`` is given where the kind reads it; ``problem.params`` holds plain
    values that the run log's TOML text can hold (numbers, strings, booleans, arrays)."""
    if "class" in PROBLEMS.get(prob["kind"]).keys and prob["class"] is None:
        raise JobError(
            f"problem.class: needed with problem.kind = {prob['kind']!r}; allowed: "
            f"{SCHEMA['problem']['class'].allowed}"
        )
    for name, v in prob["params"].items():
        if not name.isidentifier():
            raise JobError(f"problem.params.{name}: not a keyword argument name")
        if not _plain(v):
            raise JobError(
                f"problem.params.{name}: expected a number, a string, a boolean or an "
                f"array of them; got {v!r}"
            )


def _plain(v: Any) -> bool:
    if isinstance(v, list):
        return all(_plain(x) for x in v)
    return isinstance(v, (bool, int, float, str))


def _cross_checks(v: dict, new: bool = True) -> None:
    """The checks across keys; ``new``: also those a stored job (run by an earlier version,
    which took it) is let through."""
    ga, prob, isl = v["ga"], v["problem"], v["islands"]
    if ga["elitism"] >= ga["population"]:
        raise JobError(
            f"ga.elitism: {ga['elitism']} is out of range; allowed: an integer in "
            f"0..{ga['population'] - 1} (below ga.population)"
        )
    if prob["kind"] == "suspension":
        _check_suspension(prob)
    try:
        from .hybrid import HybridConfig

        HybridConfig(**v["hybrid"])
    except ValueError as e:
        raise JobError(str(e)) from None
    par = v["parallel"]
    if new and par["threads"] and par["backend"] != "threads":
        raise JobError('parallel.threads: only read with parallel.backend = "threads"')
    _check_islands(isl, ga, v["cache"], new)


def _check_suspension(prob: dict) -> None:
    try:
        steps_of(prob["t_end"], prob["dt"])
    except ValueError as e:
        raise JobError(f"problem.t_end / problem.dt: {e}") from None
    from .model.params import ACTIVE_NAMES, PASSIVE_NAMES

    names = ACTIVE_NAMES if prob["variant"] == "active" else PASSIVE_NAMES
    for name in prob["bounds"]:
        if name not in names:
            raise JobError(
                f"problem.bounds.{name}: unknown variable for the "
                f"{prob['variant']} variant; allowed: {', '.join(names)}"
            )


def _check_islands(isl: dict, ga: dict, cache: dict, new: bool) -> None:
    if new and isl["count"] > MAX_ISLANDS:
        raise JobError(
            f"islands.count: {isl['count']} is out of range; allowed: an integer in "
            f"1..{MAX_ISLANDS}"
        )
    if isl["migrants"] > ga["population"]:
        raise JobError(
            f"islands.migrants: {isl['migrants']} is out of range; allowed: "
            f"0..{ga['population']} (at most ga.population)"
        )
    if isl["count"] > 1 and isl["cache"] == "shared" and cache["scope"] == "generation":
        raise JobError('islands.cache: "shared" needs cache.scope = "run" or "none"')
    if isl["topology"] != "edges":
        if isl["edges"]:
            raise JobError('islands.edges: only used with islands.topology = "edges"')
        return
    edges = isl["edges"]
    for e in edges:
        if (
            not isinstance(e, list)
            or len(e) != 2
            or not all(
                isinstance(i, int) and not isinstance(i, bool) and 0 <= i < isl["count"] for i in e
            )
        ):
            raise JobError(
                f"islands.edges: each edge must be [source, target] with islands "
                f"0..{isl['count'] - 1}; got {e!r}"
            )
        if new and e[0] == e[1]:
            raise JobError(f"islands.edges: {e!r} leads an island to itself")
        if new and edges.count(e) > 1:
            raise JobError(f"islands.edges: {e!r} is given {edges.count(e)} times")


_TOO_LONG = f"an integer of more than {sys.get_int_max_str_digits()} digits is out of range"


def is_utf8(text: str) -> bool:
    """False for a string with lone surrogates: an argument or file name whose bytes are
    not UTF-8 (Python keeps them as surrogates), which no run log or TOML text can hold."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` -> (section, key, value); value parsed as TOML, else a string."""
    if not is_utf8(text):  # bytes that are not UTF-8 reach Python as lone surrogates
        raise JobError(
            f"--set {os.fsencode(text)!r}: is not UTF-8 text; allowed: section.key=value in UTF-8"
        )
    if "=" not in text:
        raise JobError(f"--set {text!r}: expected section.key=value")
    path, _, value = text.partition("=")
    path = path.strip()
    parts = path.split(".")
    if len(parts) == 1 and parts[0] in TOP_LEVEL:
        section, key = "", parts[0]
    elif len(parts) >= 2:
        section, key = parts[0], ".".join(parts[1:])
    else:
        raise JobError(f"--set {text!r}: expected section.key=value, e.g. ga.population=50")
    try:
        doc = tomllib.loads(f"v = {value.strip()}")
    except tomllib.TOMLDecodeError:
        return section, key, value.strip()
    except ValueError:  # an integer of thousands of digits
        raise JobError(f"--set {path}: {_TOO_LONG}") from None
    if len(doc) != 1:  # a newline in the value let more TOML in
        raise JobError(f"--set {path}: the value must be one TOML value, not {value!r}")
    return section, key, doc["v"]


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for text in overrides:
        section, key, value = parse_override(text)
        if not section:
            raw[key] = value
            continue
        if section in TOP_LEVEL or not isinstance(raw.setdefault(section, {}), dict):
            raise JobError(
                f"--set {text!r}: {section} is not a section; "
                f"allowed: {', '.join(TOP_LEVEL)} or a [section] key, e.g. ga.population=50"
            )
        if "." in key:  # problem.bounds.k1=[..]
            sub, _, leaf = key.partition(".")
            table = raw[section].get(sub, {})
            if not isinstance(table, dict) or "." in leaf:
                raise JobError(
                    f"--set {text!r}: {section}.{sub} is not a table of plain keys "
                    "(such tables are problem.bounds and problem.params, e.g. "
                    "problem.bounds.k1=[0, 1e5])"
                )
            raw[section][sub] = {**table, leaf: value}
        else:
            raw[section][key] = value
    return raw


def load_job(path: str | Path, overrides: list[str] | None = None, seed: int | None = None) -> Job:
    """Read, override and validate a job file."""
    p = Path(path)
    try:
        # TOML is UTF-8, whatever the locale says; a byte-order mark (Windows editors
        # write one) is not TOML, and is dropped
        text = p.read_bytes().decode("utf-8-sig")
    except FileNotFoundError:
        raise JobError(f"{p}: job file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise JobError(f"{p}: cannot read job file ({e})") from None
    return job_from_text(text, overrides, seed, source=str(p))


def job_from_text(
    text: str,
    overrides: list[str] | None = None,
    seed: int | None = None,
    source: str = "job",
    stored: bool = False,
) -> Job:
    """Parse and validate a job's TOML text. ``stored``: the job text of a run log, as
    it ran: keys of the other problem kind, which earlier versions took and ignored,
    are let through (they change nothing), so such a log can still be resumed and read."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise JobError(f"{source}: invalid TOML ({e})") from None
    except ValueError:  # an integer of thousands of digits
        raise JobError(f"{source}: {_TOO_LONG}") from None
    raw = apply_overrides(raw, overrides or [])
    if seed is not None:
        raw["seed"] = seed
    return validate(raw, stored=stored)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):  # a TOML basic string: JSON's escapes are TOML's
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def job_text(values: dict) -> str:
    """The resolved job as TOML (every key, defaults included)."""
    lines = [f"{k} = {_toml_value(values[k])}" for k in TOP_LEVEL]
    for section in SCHEMA:
        lines.append(f"\n[{section}]")
        sub = []
        for k, v in values[section].items():
            if isinstance(v, dict):
                sub.append((k, v))
            elif v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, table in sub:
            if table:
                lines.append(f"\n[{section}.{k}]")
                lines += [f"{n} = {_toml_value(x)}" for n, x in table.items()]
    return "\n".join(lines) + "\n"
