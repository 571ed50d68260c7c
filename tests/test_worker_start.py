"""The loky pool's start-up: tasks queue behind the warm-ups at once, and a failing warm-up still
ends the map with its error."""

import functools
import os

import pytest

from sdre_cli.study.executors import LokyExecutor


def test_every_task_runs_once_behind_the_warm_ups():
    with LokyExecutor(2, warm_up=os.getpid) as ex:
        got = sorted(ex.map_unordered(abs, range(-20, 0)))
    assert got == list(range(1, 21))


def test_an_empty_map_waits_for_the_warm_ups_and_the_pool_serves_the_next():
    with LokyExecutor(2, warm_up=os.getpid) as ex:
        assert list(ex.map_unordered(abs, [])) == []
        assert sorted(ex.map_unordered(abs, [-3, 4])) == [3, 4]  # the pool still serves a second map


def test_a_failing_warm_up_ends_the_map_with_its_error():
    with LokyExecutor(2, warm_up=functools.partial(int, "not a number")) as ex:
        with pytest.raises(ValueError):
            list(ex.map_unordered(abs, range(-50, 0)))
