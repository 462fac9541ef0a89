"""docs/recipes.md's fidelity table states the paper presets' values; this test reads them back from the presets,
so the table cannot drift from the code."""

import inspect
import re
from pathlib import Path

import pytest
import yaml

from nccflow.models import MODELS
from nccflow.training.config import preset

DOC = Path(__file__).resolve().parents[1] / "docs" / "recipes.md"
PAPER = ("chairs", "sintel", "kitti")
SPAN = re.compile(r"`(?:([a-z,]+): )?([a-z_][\w.]*)=([^`]*)`")


def _value(text):
    if text == "":  # `key=` is the empty string (as on the command line), not YAML's null
        return ""
    value = yaml.safe_load(text)
    if isinstance(value, str) and re.fullmatch(r"[-+]?\d*\.?\d+[eE][-+]?\d+", value):  # YAML 1.1 reads 1e-08 as text
        return float(value)
    return value


def _table_claims():
    text = DOC.read_text()
    table = text[text.index("## Fidelity table"):].split("\n### ")[0]
    claims = []
    for row in table.splitlines():
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        if len(cells) != 5 or cells[0] in ("component", "---"):
            continue
        for presets, key, value in SPAN.findall(cells[3]):
            for name in (presets.split(",") if presets else PAPER):
                claims.append((cells[0], name, key, _value(value)))
    return claims


CLAIMS = _table_claims()


def _actual(name, key):
    cfg = preset(name)
    if key.startswith("net."):
        option = key[4:]
        params = inspect.signature(MODELS[cfg.model.name]).parameters
        return cfg.model.options.get(option, params[option].default)
    value = cfg.to_dict()
    for part in key.split("."):
        value = value[part]
    return value


def test_the_table_covers_every_component():
    components = {c for c, *_ in CLAIMS}
    assert len(CLAIMS) > 60 and len(components) >= 15
    assert {"training length, learning rate", "level dropout", "self-supervision schedule", "smoothness",
            "geometric losses", "initialisation", "flow head", "training pairs", "KITTI training frames",
            "stage chaining", "occlusion"} <= components


@pytest.mark.parametrize("component, name, key, value", CLAIMS, ids=[f"{n}:{k}" for _, n, k, _ in CLAIMS])
def test_table_states_the_presets_values(component, name, key, value):
    actual = _actual(name, key)
    if isinstance(value, float) or isinstance(actual, float):
        assert actual == pytest.approx(value, rel=1e-12), (component, name, key)
    else:
        assert (list(actual) if isinstance(actual, tuple) else actual) == value, (component, name, key)
