"""What the API answers, as types: the response models (FastAPI's OpenAPI schema is built
from them) and the request body of ``POST /jobs`` as JSON Schema, from the declarations
that validate it."""
from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel


class ErrorInfo(BaseModel):
    kind: str
    message: str
    field: Optional[str] = None
    stage: Optional[str] = None
    step: Optional[int] = None


class ErrorBody(BaseModel):
    error: ErrorInfo


class Progress(BaseModel):
    frames_done: Optional[int]
    frames_total: Optional[int]
    elapsed_s: Optional[float]
    estimate_s: Optional[float]


class JobView(BaseModel):
    id: str
    kind: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: Progress
    error: Optional[ErrorInfo]
    created: float
    attempts: int
    files_removed: bool


class Submitted(BaseModel):
    id: str
    state: Literal["queued"]


class JobList(BaseModel):
    jobs: list[JobView]


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    workers: dict[str, int]
    jobs: dict[str, int]
    cluster: Optional[str] = None


def error_responses(*codes: int) -> dict:
    return {c: {"model": ErrorBody} for c in codes}


def job_body_schema(limits) -> dict:
    """The request body of ``POST /jobs`` as JSON Schema, from the same declarations that
    validate it (the knobs' ranges, the operator's limits); :func:`flamecli.runs.jobs.validate_job`
    is the full check (and names the field when it fails)."""
    from ..runs.jobs import KINDS, OPTION_KEYS
    from ..config.scene import KNOB_PARAMS

    number = {"type": "number"}
    option_types = {
        "duration": {"type": "number", "exclusiveMinimum": 0, "maximum": limits.max_duration},
        "fps": {"type": "number", "exclusiveMinimum": 0},
        "size": {"anyOf": [{"type": "string", "examples": ["256x384", "auto"]},
                           {"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2}]},
        "renderer": {"type": "string", "examples": ["raymarch", "gl", "auto"]},
        "ramp": {"type": "string", "examples": ["blackbody", "thesis"]},
        "camera": {"anyOf": [{"type": "string", "examples": ["elevation=15,azimuth=30"]},
                             {"type": "object", "additionalProperties": {"anyOf": [number, {"type": "string"}]}}]},
        "preview": {"type": "string", "enum": ["gif", "apng"]},
        "flipbook": {"type": "string", "examples": ["6x5"]},
        "preroll": {"type": "number", "minimum": 0, "maximum": limits.max_duration},
        "steps": {"type": "integer", "minimum": 0},
        "every": {"type": "integer", "minimum": 1},
        "window": {"type": "string", "examples": ["auto", "thesis", "0.2:0.4"]},
        "seeds": {"type": "integer", "minimum": 1, "maximum": limits.max_seeds},
        "format": {"anyOf": [{"type": "string", "examples": ["png", "exr", "png,exr"]},
                             {"type": "array", "items": {"type": "string", "enum": ["png", "exr"]}}]},
        "export": {"anyOf": [{"type": "string", "examples": ["vdb", "ply", "vdb,ply"]},
                             {"type": "array", "items": {"type": "string", "enum": ["vdb", "ply"]}}]},
        "motion_vectors": {"type": "boolean", "description": "with a flipbook: its motion-vector sheet"},
    }
    all_options = [k for kind in KINDS for k in OPTION_KEYS[kind]]
    return {
        "type": "object",
        "required": ["kind"],
        "additionalProperties": False,
        "properties": {
            "kind": {"type": "string", "enum": list(KINDS)},
            "preset": {"anyOf": [{"type": "string", "examples": ["default"]}, {"type": "object"}],
                       "description": "a built-in preset name (GET /presets) or an inline preset object"},
            "knobs": {"type": "object", "additionalProperties": False,
                      "properties": {p.name: {"type": "number", "minimum": p.low, "maximum": p.high,
                                              "description": p.description} for p in KNOB_PARAMS}},
            "set": {"type": "object", "description": "any declared parameter (GET /params)",
                    "additionalProperties": {"anyOf": [number, {"type": "string"}, {"type": "boolean"}]}},
            "seed": {"type": "integer", "minimum": 0, "maximum": 2 ** 32 - 1},
            "control": {"type": "boolean"},
            "threads": {"type": "integer", "minimum": 1, "maximum": 1024},
            "options": {"type": "object", "additionalProperties": False,
                        "properties": {k: option_types[k] for k in dict.fromkeys(all_options)}},
        },
        "example": {"kind": "render", "preset": "default", "knobs": {"height": 0.6}, "seed": 1,
                    "options": {"duration": 1, "fps": 30, "size": "256x384", "renderer": "raymarch"}},
    }
