"""The workflow's config: schema, defaults, and which archives to process."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import jsonschema
import yaml

from .archive import is_packed
from .errors import SlscanError


def config_schema_path() -> str:
    """Path of the JSON schema (YAML) that config.yaml is validated against."""
    return str(resources.files("slscan").joinpath("schemas/config.schema.yaml"))


def _fill_defaults(schema: dict, cfg: dict) -> dict:
    for key, sub in schema.get("properties", {}).items():
        if key not in cfg and "default" in sub:
            cfg[key] = yaml.safe_load(yaml.safe_dump(sub["default"]))
        if sub.get("type") == "object" and isinstance(cfg.get(key), dict):
            _fill_defaults(sub, cfg[key])
    return cfg


def load_config(path=None, overrides: dict | None = None) -> dict:
    """config.yaml (or the defaults alone), validated, with defaults filled in.

    Raises
    ------
    SlscanError
        Naming the key and the problem.
    """
    cfg = {}
    if path is not None:
        path = Path(path)
        try:
            cfg = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise SlscanError(f"{path}: cannot read config: {e}") from None
    for k, v in (overrides or {}).items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            cfg[k] = {**cfg[k], **v}
        else:
            cfg[k] = v
    schema = yaml.safe_load(Path(config_schema_path()).read_text())
    cfg = _fill_defaults(schema, cfg)
    errors = sorted(jsonschema.Draft202012Validator(schema).iter_errors(cfg), key=lambda e: list(map(str, e.path)))
    if errors:
        e = errors[0]
        key = ".".join(map(str, e.path)) or "(top level)"
        raise SlscanError(f"{path or 'config'}: {key}: {e.message}")
    return cfg


def discover_archives(folder) -> list:
    """Every scan archive directly under ``folder``: folders with rig.yaml, and .zip/.tar files."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    out = []
    for p in sorted(folder.iterdir()):
        if (p.is_dir() and (p / "rig.yaml").is_file()) or is_packed(p):
            out.append(str(p))
    return out
