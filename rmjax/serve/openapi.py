"""The HTTP service's request and response schema (OpenAPI 3.0), served at ``GET /openapi.json``.

``document(bundle, limits)`` fills in the bundle's cameras and phases and the service's limits;
``tests/test_http_service.py`` validates the service's real answers against it.
"""

from __future__ import annotations

from typing import Any

FRAME_CONTENT_TYPES = ("image/png", "image/jpeg", "application/octet-stream")

_NUMBER = {"type": "number"}
_STRING = {"type": "string"}
_INTEGER = {"type": "integer"}


def _object(properties: dict, required=None, additional: bool = False) -> dict:
    return {"type": "object", "properties": properties, "required": list(required or properties),
            "additionalProperties": additional}


def _ref(name: str) -> dict:
    return {"$ref": f"#/components/schemas/{name}"}


def _json(schema: dict) -> dict:
    return {"content": {"application/json": {"schema": schema}}}


def _errors(*codes: int) -> dict:
    return {str(code): {"description": "error", **_json(_ref("Error"))} for code in codes}


def schemas(cameras, phases) -> dict[str, Any]:
    """``components/schemas``: every request and answer body of the service."""
    probability = {"type": "number", "minimum": 0.0, "maximum": 1.0}
    prediction = {
        "timestep": {"type": "integer", "minimum": 0},
        "phase": {"type": "string", "enum": list(phases)},
        "phase_probs": _object({name: probability for name in phases}),
        "p_fail": probability, "p_comp": probability,
        "frame_change": {"oneOf": [{"type": "null"}, {"type": "number", "minimum": 0.0}], "nullable": True,
                         "description": "mean |frame t - frame t-1| of the resized input frames in intensity levels; "
                                        "null at timestep 0"},
        "latency_ms": {"type": "number", "minimum": 0.0},
        "alarm": {"type": "boolean", "description": "the bundle's operating point (k-of-n rule over p_fail, with its "
                                                    "phase-progress and stillness alarms where it has them); only "
                                                    "with an operating_point.json"},
    }
    prediction["done"] = {"type": "boolean", "description": "the operating point's completion rule (p_comp >= "
                                                "threshold for `steps` steps in a row); only where it has one"}
    required = [name for name in prediction if name not in ("alarm", "done")]
    frame = {"oneOf": [
        _object({"image": {"type": "string", "format": "byte", "description": "base64 PNG or JPEG"}}),
        _object({"data": {"type": "string", "format": "byte", "description": "base64 raw C-order uint8"},
                 "shape": {"type": "array", "items": _INTEGER, "minItems": 3, "maxItems": 3,
                           "description": "[h, w, 3]"},
                 "dtype": {"type": "string", "enum": ["uint8"]}}, required=["data", "shape"]),
    ]}
    return {
        "Error": _object({"error": _STRING}),
        "CreateSession": _object({"instruction": {"type": "string", "minLength": 1}}),
        "Created": _object({"session_id": _STRING}),
        "Frame": frame,
        "Frames": _object({"frames": _object({camera: _ref("Frame") for camera in cameras})}),
        "Prediction": _object({"session_id": _STRING, **prediction}, required=["session_id", *required]),
        "LastPrediction": {"oneOf": [{"type": "null"}, _object(prediction, required=required)], "nullable": True},
        "SessionState": _object({"session_id": _STRING, "instruction": _STRING,
                                 "num_steps": {"type": "integer", "minimum": 0},
                                 "last_prediction": _ref("LastPrediction")}),
        "Deleted": _object({"deleted": _STRING}),
        "Health": _object({
            "status": {"type": "string", "enum": ["ok", "draining"]}, "bundle": _STRING,
            "cameras": {"type": "array", "items": _STRING}, "image_hw": {"type": "array", "items": _INTEGER},
            "window": _INTEGER, "phases": {"type": "array", "items": _STRING},
            "sessions": _INTEGER, "max_sessions": _INTEGER, "session_idle_s": _NUMBER,
            "max_instruction_tokens": _INTEGER, "batching": {"type": "boolean"}, "max_batch": _INTEGER,
            "max_wait_ms": _NUMBER, "device_calls": _INTEGER, "steps": _INTEGER,
            "limits": {"type": "object"},
        }),
    }


def document(bundle, limits) -> dict[str, Any]:
    """The OpenAPI document of a service over ``bundle`` with ``limits`` (``ServiceLimits``)."""
    session = {"name": "session_id", "in": "path", "required": True, "schema": _STRING}
    arm_command = {"name": "arm_command", "in": "query", "required": False,
                   "description": "|the arm's command| behind these frames: the stillness alarm's motion gate "
                                  "(a frame the arm was not asked to move in is never still)",
                   "schema": {"type": "number", "minimum": 0}}
    multipart = {"multipart/form-data": {"schema": {
        "type": "object", "properties": {camera: {"type": "string", "format": "binary"} for camera in bundle.cameras},
        "description": "one part per camera, named by it (Content-Disposition name), with Content-Type image/png, "
                       "image/jpeg or application/octet-stream; shape=\"h,w,3\" (raw C-order uint8)"}}}
    return {
        "openapi": "3.0.3",
        "info": {"title": "rmjax execution monitor", "version": "1",
                 "description": f"Frames of any size are resized to {list(bundle.image_hw)} with the training "
                                f"pipeline's resize. Limits: {limits.describe()}. Every malformed request is a 4xx "
                                "with {\"error\": message naming the field}."},
        "paths": {
            "/health": {"get": {"responses": {"200": {"description": "service state", **_json(_ref("Health"))}}}},
            "/openapi.json": {"get": {"responses": {"200": {"description": "this document"}}}},
            "/sessions": {"post": {
                "requestBody": {"required": True, **_json(_ref("CreateSession"))},
                "responses": {"201": {"description": "created", **_json(_ref("Created"))},
                              **_errors(400, 411, 413, 503)}}},
            "/sessions/{session_id}": {
                "parameters": [session],
                "get": {"responses": {"200": {"description": "state", **_json(_ref("SessionState"))},
                                      **_errors(404)}},
                "delete": {"responses": {"200": {"description": "deleted", **_json(_ref("Deleted"))},
                                         **_errors(404)}}},
            "/sessions/{session_id}/frames": {"parameters": [session, arm_command], "post": {
                "requestBody": {"required": True, "content": {**_json(_ref("Frames"))["content"], **multipart}},
                "responses": {"200": {"description": "the monitor's prediction at the new timestep",
                                      **_json(_ref("Prediction"))}, **_errors(400, 404, 411, 413, 503)}}},
        },
        "components": {"schemas": schemas(bundle.cameras, bundle.phases)},
    }
