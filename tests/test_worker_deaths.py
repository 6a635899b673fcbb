"""A worker process that dies takes no finished work with it: its items go to fresh workers, and a
call whose workers keep dying stops with a one-line error."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from evalkit.errors import EvalkitError
from evalkit.executor import Executor


def die_once(item: tuple[str, int]) -> int:
    folder, n = item
    mark = Path(folder) / f"died-{n}"
    if n == 3 and not mark.exists():  # the first time only, like a crash in native code
        mark.write_text("x")
        os.kill(os.getpid(), signal.SIGKILL)
    return n * n


def always_die(n: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return n


def test_items_of_a_dead_worker_go_to_fresh_workers(tmp_path, capsys):
    with Executor(2) as ex:
        out = ex.map(die_once, [(str(tmp_path), n) for n in range(8)], progress=False)
    assert out == [n * n for n in range(8)]
    assert "a worker process died" in capsys.readouterr().err


def test_workers_that_keep_dying_stop_the_call_with_one_line(tmp_path):
    with Executor(2) as ex, pytest.raises(EvalkitError) as err:
        ex.map(always_die, list(range(4)), progress=False)
    text = str(err.value)
    assert "a worker process died 3 times" in text and "run the command again" in text and "\n" not in text
