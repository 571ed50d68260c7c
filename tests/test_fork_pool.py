"""The forked executor (one worker forked from this process): results, errors, and its end.

``sdre worstcase`` computes its worst cases' margins there when the search's runs take every core
on this process's threads; the margins must be the same numbers as in this process.
"""

from __future__ import annotations

import os
import time

import pandas as pd
import pytest
from test_worstcase import BUDGET, CASE, CONTROLLER, LEVEL, _doc

from sdre_cli.pipeline_worstcase import margins_executor, run_worstcase, worstcase_scenarios
from sdre_cli.storage.worstcase import read_worstcase
from sdre_cli.study.config import parse_config
from sdre_cli.study.executors import BackendError, SerialExecutor, map_ordered
from sdre_cli.study.fork_pool import ForkedExecutor
from sdre_cli.study.thread_pool import ThreadExecutor


def _pid_and_square(x: int) -> tuple[int, int]:
    return os.getpid(), x * x


def _fails(x: int) -> int:
    raise ValueError(f"bad item {x}")


def _dies(x: int) -> int:
    os._exit(3)


def _warm_fails() -> None:
    raise ImportError("no such module: control")


def test_results_come_from_another_process_in_order():
    with ForkedExecutor() as ex:
        got = map_ordered(ex, _pid_and_square, range(5))
    assert [sq for _, sq in got] == [0, 1, 4, 9, 16]
    assert {pid for pid, _ in got} != {os.getpid()} and len({pid for pid, _ in got}) == 1


def test_an_error_in_the_task_is_raised_here_and_the_worker_goes_on():
    with ForkedExecutor() as ex:
        with pytest.raises(ValueError, match="bad item 7"):
            list(ex.map_unordered(_fails, [7]))
        assert list(ex.map_unordered(_pid_and_square, [3]))[0][1] == 9


def test_a_warm_up_error_ends_the_first_map():
    with ForkedExecutor(_warm_fails) as ex, pytest.raises(ImportError, match="no such module"):
        list(ex.map_unordered(_pid_and_square, [1]))


def test_a_worker_that_dies_is_one_backend_error():
    with ForkedExecutor() as ex, pytest.raises(BackendError, match=r"stopped before it answered \(exit code 3\)"):
        list(ex.map_unordered(_dies, [1]))


def test_close_ends_a_busy_worker_at_once():
    ex = ForkedExecutor(lambda: time.sleep(60))
    t0 = time.perf_counter()
    ex.close()
    assert not ex._process.is_alive() and time.perf_counter() - t0 < 5


def test_a_search_on_threads_gets_its_margins_from_a_forked_worker_and_the_same_numbers(tmp_path):
    cfg = parse_config(_doc(), "wc.yaml")
    scenarios = worstcase_scenarios(cfg, CASE, CONTROLLER, LEVEL)
    here = run_worstcase(cfg, tmp_path / "serial", "final_angle_deg", scenarios, BUDGET, SerialExecutor())
    margins = margins_executor(cfg, "threads", os.cpu_count() or 2)
    if (os.cpu_count() or 1) >= 2:
        assert isinstance(margins, ForkedExecutor)
    there = run_worstcase(
        cfg, tmp_path / "threads", "final_angle_deg", scenarios, BUDGET, ThreadExecutor(2), margins=margins
    )
    pd.testing.assert_frame_equal(here, there)  # every column, the margins included, bit for bit
    assert here["disk_margin"].notna().all()
    pd.testing.assert_frame_equal(read_worstcase(tmp_path / "serial")[0], read_worstcase(tmp_path / "threads")[0])
    assert margins is None or not margins._process.is_alive()  # closed with the search
