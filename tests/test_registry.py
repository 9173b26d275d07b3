"""The task registry: names, errors that list what is valid, and config overrides."""

import dataclasses

import pytest

from envs_mjx import list_envs, make
from envs_mjx.registry import default_config, task_class

SMALL_TASKS = ("blind_nav", "bumps_2d", "car_flag")


def test_list_envs_is_sorted_and_holds_the_small_tasks():
    names = list_envs()
    assert names == sorted(names) and len(set(names)) == len(names)
    assert set(SMALL_TASKS) <= set(names)


def test_unknown_env_error_lists_the_valid_names():
    with pytest.raises(ValueError, match="unknown env 'blind_navv'") as error:
        make("blind_navv")
    for name in list_envs():
        assert name in str(error.value)


def test_unknown_override_error_names_it_and_the_valid_fields():
    with pytest.raises(ValueError, match=r"unknown override\(s\) \['grid_sise'\]") as error:
        make("blind_nav", grid_sise=9)
    assert "'grid_size'" in str(error.value) and "'episode_length'" in str(error.value)


def test_overrides_apply():
    nav = make("blind_nav", grid_size=5, episode_length=30)
    assert nav.config.grid_size == 5 and nav.episode_length == 30
    # observations scale with the grid: the far corner is 1.0
    assert float(nav.reset_to((4, 4), (0, 0)).obs["target"]["agent"][0]) == 1.0
    assert make("car_flag", episode_length=7).episode_length == 7
    assert make("bumps_2d").config == default_config("bumps_2d")


def test_override_of_the_wrong_type_is_rejected_naming_the_field():
    with pytest.raises(TypeError, match=r"grid_size='5'.*type str, expected int"):
        make("blind_nav", grid_size="5")
    with pytest.raises(TypeError, match="episode_length=True"):
        make("car_flag", episode_length=True)


def test_bad_override_values_are_rejected_by_the_task():
    with pytest.raises(ValueError, match="grid_size must be >= 2"):
        make("bumps_2d", grid_size=1)
    with pytest.raises(ValueError, match="episode_length must be >= 1"):
        make("car_flag", episode_length=0)


@pytest.mark.parametrize("name", list_envs())
def test_every_task_has_a_frozen_config_with_defaults(name):
    cls = task_class(name)
    config = cls.Config()
    assert dataclasses.is_dataclass(config)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(config, dataclasses.fields(config)[0].name, None)
