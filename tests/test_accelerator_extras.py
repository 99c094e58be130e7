"""The accelerator extras of pyproject.toml: pinned to the core jax, as jax pins them, and resolvable.

``test_pins_follow_jax`` is offline: each extra's pins must satisfy what the installed jax
0.10.2 itself requires for ``jax[cuda12]`` / ``jax[tpu]``. ``test_pip_resolves_the_extra`` is
the one test that asks a package registry (pip's configured index, as an install would): a
``pip install --dry-run --ignore-installed --no-deps --report`` of the extra's requirements
must find every pinned distribution for this platform; it is skipped, saying why, when the
registry cannot be reached (or with ``RMJAX_NO_REGISTRY=1``), and fails when pip cannot
resolve a pin.
"""

import importlib.metadata
import json
import os
import pathlib
import subprocess
import sys
import tomllib

import pytest
from packaging.requirements import Requirement

PYPROJECT = pathlib.Path(__file__).resolve().parents[1] / "pyproject.toml"
EXTRAS = {"cuda12": "jax-cuda12-plugin", "tpu": "libtpu"}  # extra -> the runtime it adds
# pip's words for "the index cannot be reached" (anything else failing is a resolution failure).
UNREACHABLE = ("NewConnectionError", "Max retries exceeded", "Temporary failure in name resolution",
               "Network is unreachable", "Could not fetch URL", "ConnectTimeout", "ReadTimeout",
               "Name or service not known", "Connection refused")


def _project():
    return tomllib.loads(PYPROJECT.read_text())["project"]


def _pins(requirements) -> dict[str, Requirement]:
    return {Requirement(r).name: Requirement(r) for r in requirements}


def _exact(requirement: Requirement) -> str:
    (spec,) = requirement.specifier
    assert spec.operator == "==", f"{requirement} is not pinned with =="
    return spec.version


@pytest.mark.parametrize("extra", sorted(EXTRAS))
def test_pins_follow_jax(extra):
    project = _project()
    core = _pins(project["dependencies"])
    pins = _pins(project["optional-dependencies"][extra])
    assert _exact(pins["jax"]) == _exact(core["jax"]) == importlib.metadata.version("jax")
    assert extra in pins["jax"].extras
    jax_wants = [Requirement(r) for r in importlib.metadata.requires("jax")]
    jax_wants = [r for r in jax_wants if r.marker is not None and r.marker.evaluate({"extra": extra})]
    runtime = [r for r in jax_wants if r.name == EXTRAS[extra]]
    assert runtime, f"jax {core['jax']} has no {EXTRAS[extra]} requirement for [{extra}]"
    for wanted in jax_wants:
        if wanted.name in pins:
            assert wanted.specifier.contains(_exact(pins[wanted.name])), (
                f"[{extra}] pins {pins[wanted.name]}, jax {core['jax']} requires {wanted}")


@pytest.mark.parametrize("extra", sorted(EXTRAS))
def test_pip_resolves_the_extra(extra):
    if os.environ.get("RMJAX_NO_REGISTRY") == "1":
        pytest.skip("RMJAX_NO_REGISTRY=1: not asking the package registry")
    requirements = _project()["optional-dependencies"][extra]
    command = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--no-deps", "--quiet",
               "--disable-pip-version-check", "--timeout", "30", "--retries", "1", "--report", "-", *requirements]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        pytest.skip(f"the package registry did not answer within 600 s (pip install --dry-run of [{extra}])")
    if result.returncode != 0:
        if any(words in result.stderr for words in UNREACHABLE):
            pytest.skip(f"the package registry is unreachable: {result.stderr.strip().splitlines()[-1]}")
        pytest.fail(f"pip cannot resolve rmjax[{extra}] ({' '.join(requirements)}):\n{result.stderr[-3000:]}")
    resolved = {item["metadata"]["name"].lower(): item for item in json.loads(result.stdout)["install"]}
    for name, pin in _pins(requirements).items():
        assert name in resolved, f"pip did not resolve {pin}"
        assert resolved[name]["metadata"]["version"] == _exact(pin), (pin, resolved[name]["metadata"]["version"])
    if extra == "cuda12":  # the plugin's own pin on its PJRT runtime must be ours
        plugin_needs = [Requirement(r) for r in resolved["jax-cuda12-plugin"]["metadata"].get("requires_dist", [])]
        pjrt = [r for r in plugin_needs if r.name == "jax-cuda12-pjrt"]
        assert pjrt and all(r.specifier.contains(_exact(_pins(requirements)["jax-cuda12-pjrt"])) for r in pjrt)
