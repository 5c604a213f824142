"""The config bounds every value a client can send (the app runs configs it receives over HTTP)."""

import dataclasses

import pytest

from gegs.config import RegistrationConfig
from gegs.errors import ConfigError


def _fields(obj, prefix=""):
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _fields(v, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f, v


def test_every_number_and_list_has_a_bound():
    unbounded = []
    for name, f, v in _fields(RegistrationConfig()):
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)) and "range" not in f.metadata:
            unbounded.append(name)
        if isinstance(v, tuple) and "max_len" not in f.metadata:
            unbounded.append(name)
        if isinstance(v, tuple) and v and not isinstance(v[0], str) and "range" not in f.metadata:
            unbounded.append(name)
    assert not unbounded, unbounded


@pytest.mark.parametrize("fine, expect", [
    ({"levels": [0.0001], "iterations": [10]}, "fine.levels: 0.0001 is outside"),
    ({"levels": [0.02], "iterations": [1_000_000_000]}, "fine.iterations: 1000000000 is outside"),
    ({"levels": [0.02] * 50, "iterations": [1] * 50}, "at most 6 entries"),
    ({"levels": [0.02], "iterations": [2.5]}, "expected a list of integers"),
    ({"levels": [], "iterations": []}, "non-empty list"),
    ({"levels": [True], "iterations": [1]}, "positive numbers"),
])
def test_the_probe_s_unbounded_configs_are_refused(fine, expect):
    with pytest.raises(ConfigError, match=expect):
        RegistrationConfig.from_dict({"fine": fine})


def test_a_huge_value_is_not_echoed_whole():
    with pytest.raises(ConfigError) as e:
        RegistrationConfig.from_dict({"fine": {"photometric": "x" * 100_000}})
    assert len(str(e.value)) < 300 and "100002 characters" in str(e.value)
    with pytest.raises(ConfigError) as e:
        RegistrationConfig.from_dict({"k" * 100_000: 1})
    assert len(str(e.value)) < 2000


def test_resolve_layers_overrides_and_skips_what_was_not_given():
    """config.resolve: the one way CLI, API, app and bench make a run's config (issue #24)."""
    from gegs.config import RegistrationConfig, resolve

    base = {"matcher": "fpfh", "fine": {"enabled": False, "polish": "none"}}
    cfg = resolve(base, {"coarse": None, "device": None, "fine": {"enabled": None, "photometric": "on"}},
                  {"estimator": {"min_inliers": 20}})
    assert cfg.matcher == "fpfh" and cfg.coarse == RegistrationConfig().coarse  # None: not given
    assert cfg.fine.enabled is False and cfg.fine.polish == "none" and cfg.fine.photometric == "on"
    assert cfg.estimator.min_inliers == 20
    assert base == {"matcher": "fpfh", "fine": {"enabled": False, "polish": "none"}}  # the caller's dict unchanged
    obj = RegistrationConfig()
    out = resolve(obj, {"matcher": "fpfh"})
    assert out is not obj and out.matcher == "fpfh" and obj.matcher == "learned"
    assert resolve().to_dict() == RegistrationConfig().to_dict()


def test_resolve_names_a_bad_override():
    from gegs.config import resolve
    from gegs.errors import ConfigError

    with pytest.raises(ConfigError, match=r"config\.fine: unknown key 'nope'"):
        resolve(None, {"fine": {"nope": 1}})
    with pytest.raises(ConfigError, match="expected a gegs.RegistrationConfig, a dict or None"):
        resolve("fine.json")
    with pytest.raises(ConfigError, match="estimator.min_inliers"):
        resolve({}, {"estimator": {"min_inliers": -5}})
