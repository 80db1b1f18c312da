"""The Khronos glTF-Validator (npm ``gltf-validator``, run through node) finds nothing wrong with our files."""

from __future__ import annotations

import json

import pytest

from _clients import run

pytestmark = pytest.mark.clients


def _validate(gltf_validator: dict, path) -> dict:
    proc = run(gltf_validator["cmd"] + [str(path)], timeout=240, env=gltf_validator["env"])
    return json.loads(proc.stdout)


@pytest.mark.parametrize("fmt", ["glb", "gltf"])
def test_gltf_validator_reports_no_errors(gltf_validator, demo_exports, fmt):
    report = _validate(gltf_validator, demo_exports[fmt])
    issues = report["issues"]
    messages = [f"{m['code']} {m.get('pointer', '')}: {m['message']}" for m in issues["messages"]]
    print(f"{fmt}: gltf-validator {report['validatorVersion']}: {issues['numErrors']} errors, {issues['numWarnings']} "
          f"warnings, {issues['numInfos']} infos, {issues['numHints']} hints; {report['info']['totalVertexCount']} vertices, "
          f"{report['info']['animationCount']} animation")  # fmt: skip
    assert issues["numErrors"] == 0, messages
    assert issues["numWarnings"] == 0, messages
    assert not issues["truncated"]
    info = report["info"]
    assert info["hasSkins"] and info["animationCount"] == 1 and info["maxInfluences"] == 4
    if fmt == "gltf":
        assert [r["storage"] for r in info["resources"]] == ["external"]  # the .bin beside it was read
