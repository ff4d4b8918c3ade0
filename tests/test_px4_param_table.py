"""The shim's PX4 parameter table (``sitl_shim.px4_params``) against PX4 v1.16's own parameter
metadata (``etc/extras/parameters.json.xz`` of the build in ``PX4_SIH_DIR``, default
``../shared/px4``): every parameter the shim knows exists in PX4 with the same type, default
and documented range (an enumeration's lowest and highest value). Skipped, with the reason,
where that build is missing."""

from __future__ import annotations

import json
import lzma
import math
from typing import Any

import pytest

from fleet.px4 import default_px4_dir
from sitl_shim.px4_params import PX4_PARAMS, ParamSpec

META = default_px4_dir() / "etc" / "extras" / "parameters.json.xz"


@pytest.fixture(scope="module")
def px4_meta() -> dict[str, dict[str, Any]]:
    if not META.exists():
        pytest.skip(f"no PX4 parameter metadata at {META} (set PX4_SIH_DIR to a PX4 SITL build)")
    data = json.loads(lzma.decompress(META.read_bytes()))
    return {p["name"]: p for p in data["parameters"]}


@pytest.mark.parametrize("spec", PX4_PARAMS, ids=lambda s: s.name)
def test_the_shim_knows_a_parameter_as_px4_documents_it(
    spec: ParamSpec, px4_meta: dict[str, dict[str, Any]]
) -> None:
    p = px4_meta.get(spec.name)
    assert p is not None, f"{spec.name} is not a PX4 v1.16 parameter"
    assert ("Int32" if spec.is_int else "Float") == p["type"], (spec.name, p["type"])
    assert spec.default == pytest.approx(float(p["default"])), (spec.name, p["default"])
    values = [float(v["value"]) for v in p.get("values", [])]
    # a bound PX4 does not document is none in the shim either: it refuses nothing PX4 takes
    lo = float(p["min"]) if "min" in p else (min(values) if values else -math.inf)
    hi = float(p["max"]) if "max" in p else (max(values) if values else math.inf)
    assert spec.min_value == pytest.approx(lo), (spec.name, "min", p.get("min"))
    assert spec.max_value == pytest.approx(hi), (spec.name, "max", p.get("max"))
    if values:  # an enumeration: the shim's range spans exactly its values
        assert (spec.min_value, spec.max_value) == (min(values), max(values)), (spec.name, values)
        assert spec.default in values, (spec.name, spec.default, values)
