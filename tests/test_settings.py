"""The one settings object (runtime/settings.py): modes as enums with one spelling of "off", the old
spelling accepted with a deprecation warning, clear errors, and deploy.yaml and the commands agreeing."""

from __future__ import annotations

import warnings

import pytest

from dinoreg_edge.app.deploy_config import load_deploy_config
from dinoreg_edge.errors import ConfigError, InputError
from dinoreg_edge.runtime.settings import (
    AcceptanceMode,
    RefineMode,
    RegistrationSettings,
    TrackingMode,
    parse_mode,
)


def test_modes_parse_values_members_and_yaml_false():
    assert parse_mode("refine", "icp") is RefineMode.ICP
    assert parse_mode("refine", RefineMode.OFF) is RefineMode.OFF
    assert parse_mode("tracking", False) is TrackingMode.OFF  # YAML 1.1 reads unquoted off as false
    assert parse_mode("acceptance", " Bundle ") is AcceptanceMode.BUNDLE
    assert str(RefineMode.OFF) == "off" and f"{AcceptanceMode.BUNDLE:>7}" == " bundle"


def test_old_spelling_of_off_works_and_warns():
    with pytest.warns(FutureWarning, match="refine 'none' is deprecated: write 'off'"):
        assert parse_mode("refine", "none") is RefineMode.OFF
    with pytest.warns(FutureWarning, match="deprecated"):
        assert RegistrationSettings(refine="none").refine is RefineMode.OFF


def test_bad_modes_and_values_name_the_field_and_the_choices():
    with pytest.raises(ConfigError, match=r"^refine: expected one of icp, off, got 'fast'$"):
        parse_mode("refine", "fast")
    with pytest.raises(ConfigError, match=r"^tracking: expected one of icp, off, got 'on'"):
        RegistrationSettings.build(tracking="on")
    with pytest.raises(ConfigError, match=r"^threads: "):
        RegistrationSettings.build(threads=0)
    with pytest.raises(ConfigError, match=r"^model_scale: .*0\.5"):
        RegistrationSettings.build(model_scale=0.5)
    with pytest.raises(ConfigError, match=r"^colour: "):
        RegistrationSettings.build(colour="red")


def test_settings_are_frozen_and_replace_validates():
    base = RegistrationSettings()
    with pytest.raises(Exception, match="frozen"):
        base.threads = 4  # type: ignore[misc]
    changed = base.replace(threads=1, refine="off", model_scale="1.5")
    assert (changed.threads, changed.refine, changed.model_scale) == (1, RefineMode.OFF, 1.5)
    assert base.threads == 2 and base.refine is RefineMode.ICP
    with pytest.raises(ConfigError, match="max_points"):
        base.replace(max_points=3)
    assert changed.to_json()["refine"] == "off" and changed.scale_rule.fixed == 1.5


def test_deploy_yaml_runtime_section_is_the_same_object(tmp_path):
    deploy = tmp_path / "deploy.yaml"
    runtime = "runtime: {threads: 1, refine: off, tracking: off, acceptance: 'off', model_scale: 2}\n"
    deploy.write_text("bundle: models/default-int8\nsource: {type: synthetic}\n" + runtime)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # quoted or unquoted (YAML's false), 'off' is the current spelling
        config = load_deploy_config(deploy)
    assert isinstance(config.runtime, RegistrationSettings)
    same = RegistrationSettings.build(threads=1, refine="off", tracking="off", acceptance="off", model_scale=2.0)
    assert config.runtime.registration() == same.replace(bounded_memory=True)
    assert config.runtime.bounded_memory is True  # a deployment's default: a stream's memory must not grow
    deploy.write_text("bundle: b\nsource: {type: synthetic}\nruntime: {refine: none}\n")
    with pytest.warns(FutureWarning, match="refine 'none' is deprecated"):
        assert load_deploy_config(deploy).runtime.refine is RefineMode.OFF
    deploy.write_text("bundle: b\nsource: {type: synthetic}\nruntime: {refine: fast}\n")
    with pytest.raises(InputError, match=r"deploy.yaml: field 'runtime.refine': expected one of icp, off, got 'fast'"):
        load_deploy_config(deploy)


def test_keyframe_counts_are_strict_ints_too(tmp_path):
    deploy = tmp_path / "deploy.yaml"
    deploy.write_text("bundle: b\nsource: {type: synthetic}\nkeyframe: {max_interval: true}\n")
    with pytest.raises(InputError, match=r"field 'keyframe.max_interval': .*integer"):
        load_deploy_config(deploy)
    deploy.write_text("bundle: b\nsource: {type: synthetic}\nkeyframe: {min_inliers: 12, max_interval: 7}\n")
    assert (load_deploy_config(deploy).keyframe.min_inliers, load_deploy_config(deploy).keyframe.max_interval) == (
        12,
        7,
    )
