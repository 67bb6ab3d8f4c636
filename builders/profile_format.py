"""profile.json's schema: what `rmuscle profile` writes and `build-pack --profile` reads
(documented in docs/profile_format.md). A file that does not match is refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

from runtime.errors import BadInputError

FORMAT = "rmuscle-profile"
VERSION = 1

_curve = {"type": "array", "items": {"type": "number", "minimum": 0, "maximum": 1.0000001}}
_curves = {"type": "object", "required": ["input_ranked", "optimal", "random"],
           "properties": {k: _curve for k in ("input_ranked", "optimal", "random")}}
PROFILE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["format", "format_version", "model_fingerprint", "model_config", "dataset", "task", "calls", "pairs",
                 "targets", "rho_p", "rho_n", "fractions", "token_coverage", "neuron_coverage", "overlap",
                 "group_masks", "coverage_at_chosen", "coverage_at_default", "seconds", "tool_version"],
    "properties": {
        "format": {"const": FORMAT}, "format_version": {"const": VERSION},
        "model_fingerprint": {"type": "string"}, "model_config": {"type": "string"},
        "dataset": {"type": "string"}, "task": {"type": "string"},
        "calls": {"type": "integer", "minimum": 1}, "pairs": {"type": "integer", "minimum": 1},
        "targets": {"type": "object", "required": ["coverage_p", "coverage_n"]},
        "rho_p": {"type": "number", "exclusiveMinimum": 0, "maximum": 1},
        "rho_n": {"type": "number", "exclusiveMinimum": 0, "maximum": 1},
        "fractions": _curve,
        "token_coverage": {"type": "object", "required": ["mean", "per_layer"],
                           "properties": {"mean": _curves, "per_layer": {"type": "object", "additionalProperties": _curves}}},
        "neuron_coverage": {"type": "object", "required": ["mean", "per_layer"],
                            "properties": {"mean": _curve, "per_layer": {"type": "object", "additionalProperties": _curve}}},
        "overlap": {"type": "object", "required": ["k", "same_task", "different_task"]},
        "group_masks": {"type": "object", "required": ["step_specific", "one_shared", "two_groups"],
                        "properties": {k: _curve for k in ("step_specific", "one_shared", "two_groups")}},
        "coverage_at_chosen": {"type": "object", "required": ["p", "n"]},
        "coverage_at_default": {"type": "object", "required": ["p", "n"]},
        "sweep": {"type": ["object", "null"]},
        "fidelity": {"type": "object", "required": ["calls", "max_error_vs_noise", "ratios"],
                     "properties": {"ratios": {"type": "array", "items": {
                         "type": "object", "required": ["name", "rho_p", "rho_n", "ok", "error_vs_noise", "warnings",
                                                        "token_coverage", "neuron_coverage"]}}}},
        "choice": {"type": "object", "required": ["rho_p", "rho_n", "by", "ok", "coverage_choice", "reason"]},
        "plots": {"type": "object"},
        "seconds": {"type": "number"}, "tool_version": {"type": "string"},
    },
}


def validate_profile(d: dict) -> None:
    import jsonschema

    try:
        jsonschema.validate(d, PROFILE_SCHEMA)
    except jsonschema.ValidationError as exc:
        where = "/".join(map(str, exc.absolute_path)) or "the root"
        raise BadInputError(f"profile does not match its schema at {where}: {exc.message[:160]}") from None


def read_profile(path: Path) -> dict:
    """profile.json, checked against the schema before anything uses it."""
    try:
        d = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BadInputError(f"profile file {path} does not exist; run `rmuscle profile` first") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"cannot read profile file {path} ({type(exc).__name__}); pass the profile.json "
                            "`rmuscle profile` wrote") from None
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise BadInputError(f"{path} is not a `rmuscle profile` output (a JSON object)")
    try:
        validate_profile(d)
    except BadInputError as exc:
        raise BadInputError(f"{path}: {exc}; re-run `rmuscle profile`") from None
    return d
