"""rig.yaml: load, validate against the format's schema, and turn into a PatternSet."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import jsonschema
import yaml

from .errors import SlscanError
from .patterns import PatternSet, from_rig, pattern_set_problems, make_pattern_set

FORMAT = "slscan-archive/1"


def _schema() -> dict:
    return json.loads(resources.files("slscan").joinpath("schemas/rig.schema.json").read_text())


def rig_problems(rig, where: str = "rig.yaml") -> list:
    """Every problem with a parsed rig.yaml, one line each, naming the key."""
    if not isinstance(rig, dict):
        return [f"{where}: expected a mapping of keys, got {type(rig).__name__}"]
    out = []
    validator = jsonschema.Draft202012Validator(_schema())
    for err in sorted(validator.iter_errors(rig), key=lambda e: list(map(str, e.path))):
        key = ".".join(str(p) for p in err.path) or "(top level)"
        out.append(f"{where}: {key}: {err.message}")
    if out:
        return out
    try:
        pset = _pattern_set_unchecked(rig)
    except (TypeError, ValueError) as e:
        return [f"{where}: patterns: {e}"]
    out += [f"{where}: patterns: {p}" for p in pattern_set_problems(pset)]
    return out


def _pattern_set_unchecked(rig: dict) -> PatternSet:
    proj, pat = rig["projector"], rig["patterns"]
    bx, by = pat.get("bits_x", 0), pat.get("bits_y", 0)
    return PatternSet(int(proj["width"]), int(proj["height"]), int(bx), int(by),
                      float(pat.get("stripe_px_x") or (proj["width"] / 2 ** bx if bx else proj["width"])),
                      float(pat.get("stripe_px_y") or (proj["height"] / 2 ** by if by else proj["height"])),
                      tuple(pat["sequence"]))


def parse_rig(text: str, where: str = "rig.yaml") -> dict:
    """Parse and validate rig.yaml text; raise SlscanError with every problem found."""
    try:
        rig = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        what = str(getattr(e, "problem", None) or e).strip().splitlines()[0]
        raise SlscanError(f"{where}: not valid YAML{at}: {what}") from None
    problems = rig_problems(rig, where)
    if problems:
        raise SlscanError("; ".join(problems))
    return rig


def load_rig(path) -> dict:
    """Read and validate ``path`` (a rig.yaml file)."""
    path = Path(path)
    if not path.is_file():
        raise SlscanError(f"{path}: rig.yaml is missing")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SlscanError(f"{path}: cannot read rig.yaml: {e}") from None
    return parse_rig(text, str(path))


def pattern_set(rig: dict) -> PatternSet:
    """PatternSet of a validated rig."""
    return from_rig(rig)


def make_rig(pset: PatternSet, board: dict | None = None, turntable: dict | None = None) -> dict:
    """A rig.yaml mapping for ``pset`` (and optional board and turntable blocks)."""
    rig = {"format": FORMAT, **pset.to_rig()}
    if board:
        rig["board"] = board
    if turntable:
        rig["turntable"] = turntable
    return rig


def dump_rig(rig: dict) -> str:
    """rig.yaml text, with the sequence on one line as the format shows it."""
    return yaml.safe_dump(rig, sort_keys=False, default_flow_style=None, width=100)


__all__ = ["load_rig", "parse_rig", "rig_problems", "pattern_set", "make_rig", "dump_rig",
           "make_pattern_set", "FORMAT"]
