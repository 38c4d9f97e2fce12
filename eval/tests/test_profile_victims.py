"""eval.profile_victims' config overrides."""

import pytest

from eval.profile_victims import parse_settings


def test_settings_become_numbers_and_booleans():
    assert parse_settings(["n_action_samples=4", "compile_graph=true", "tau=0.01", "name=x"]) == \
        {"n_action_samples": 4, "compile_graph": True, "tau": 0.01, "name": "x"}


def test_a_setting_without_a_value_is_refused():
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_settings(["batch_size"])
