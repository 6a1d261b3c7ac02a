"""Property tests of the config loader: any TOML-shaped input either parses into
settings or raises ConfigError; unknown keys are rejected by name; valid settings
round-trip through ``model_dump``."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from grainctl.config import Settings, load_settings, parse_settings
from grainctl.errors import ConfigError

DEFAULTS: dict[str, dict[str, Any]] = parse_settings({}).model_dump()
SECTIONS = tuple(DEFAULTS)
PROPS = settings(
    max_examples=100, deadline=None, database=None, suppress_health_check=list(HealthCheck)
)

keys = st.one_of(st.sampled_from(SECTIONS), st.text(min_size=1, max_size=12))
field_names = st.sampled_from(sorted({f for s in DEFAULTS.values() for f in s}))
scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=16),
)
toml_values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.one_of(field_names, st.text(max_size=8)), inner, max_size=4),
    ),
    max_leaves=12,
)


@st.composite
def section_overrides(draw: st.DrawFn) -> dict[str, Any]:
    """Known sections with known fields set to values of random type (or of the
    default's type)."""
    out: dict[str, Any] = {}
    for section in draw(st.lists(st.sampled_from(SECTIONS), max_size=4, unique=True)):
        fields = sorted(DEFAULTS[section])
        chosen = draw(st.lists(st.sampled_from(fields), max_size=4, unique=True))
        out[section] = {f: draw(_like(DEFAULTS[section][f])) for f in chosen}
    return out


def _like(default: Any) -> st.SearchStrategy[Any]:
    """Values mostly of the default's type, sometimes of any type."""
    if isinstance(default, bool):
        same: st.SearchStrategy[Any] = st.booleans()
    elif isinstance(default, int):
        same = st.integers(min_value=-10, max_value=max(10, 4 * default))
    elif isinstance(default, float):
        same = st.floats(-4 * abs(default) - 1, 4 * abs(default) + 1, allow_nan=False)
    elif isinstance(default, str):
        same = st.sampled_from([default, "", "x", "sim", "hardware", "gantry", "quadruped"])
    elif isinstance(default, tuple):
        floats = bool(default) and isinstance(default[0], float)
        item = st.floats(-100, 100) if floats else st.integers(0, 8)
        same = st.just(list(default)) | st.lists(item, max_size=max(3, len(default)))
    else:
        same = st.just(default)
    return st.one_of(same, same, same, toml_values)


@PROPS
@given(st.dictionaries(keys, toml_values, max_size=6))
def test_arbitrary_dicts_raise_only_config_error(data: dict[str, Any]) -> None:
    try:
        result = parse_settings(data)
    except ConfigError as err:
        assert str(err).startswith("<config>: ")
    else:
        assert isinstance(result, Settings)


@PROPS
@given(section_overrides())
def test_known_keys_with_random_values_raise_only_config_error(data: dict[str, Any]) -> None:
    try:
        parsed = parse_settings(data)
    except ConfigError as err:
        # the message names the section at fault
        assert any(f"{section}" in str(err) for section in data), str(err)
    else:
        assert isinstance(parsed, Settings)


@PROPS
@given(
    section=st.sampled_from((None, *SECTIONS)),
    key=st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=16),
    value=toml_values,
)
def test_unknown_keys_are_rejected_by_name(section: str | None, key: str, value: Any) -> None:
    known = SECTIONS if section is None else tuple(DEFAULTS[section])
    if key in known:
        return
    data: dict[str, Any] = {key: value} if section is None else {section: {key: value}}
    name = key if section is None else f"{section}.{key}"
    try:
        parse_settings(data)
    except ConfigError as err:
        assert f"{name}: unknown key" in str(err), str(err)
    else:
        raise AssertionError(f"unknown key {name!r} accepted")


@PROPS
@given(section_overrides())
def test_valid_settings_round_trip(data: dict[str, Any]) -> None:
    try:
        parsed = parse_settings(data)
    except ConfigError:
        return
    again = parse_settings(parsed.model_dump())
    assert again == parsed
    assert again.model_dump() == parsed.model_dump()


@PROPS
@given(st.text(max_size=200))
def test_arbitrary_files_raise_only_config_error(text: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "grainctl.toml"
        path.write_text(text, encoding="utf-8")
        try:
            load_settings(path)
        except ConfigError as err:
            assert str(path) in str(err)
