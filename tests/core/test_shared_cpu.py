"""A CPU render beside a busy process slows down in proportion to the cores it loses.

Timing-based, hence ``slow``: fresh ``torchpt render`` processes (OpenMP reads its wait
policy when torch loads), alone and beside one process spinning on a core.
"""

import os

import pytest

from torchpt.bench.shared_cpu import beside_busy, render_seconds
from torchpt.cpu_threads import available_cores, prefer_passive_waiting


def test_passive_waiting_is_the_commands_default_and_the_users_choice_wins():
    env = {}
    assert prefer_passive_waiting(env) and env == {"OMP_WAIT_POLICY": "PASSIVE"}
    env = {"OMP_WAIT_POLICY": "active"}
    assert not prefer_passive_waiting(env) and env == {"OMP_WAIT_POLICY": "active"}


@pytest.mark.slow
@pytest.mark.skipif(available_cores() < 2, reason="needs 2 cores: one for the busy neighbour")
def test_render_beside_one_busy_process_takes_at_most_2_2x_its_time_alone(tmp_path):
    # The best of two runs each: the machine's other load only ever adds time.
    alone = min(render_seconds(16, 64, out=tmp_path) for _ in range(2))
    busy = min(beside_busy(1, render_seconds, 16, 64, out=tmp_path) for _ in range(2))
    cores = available_cores()
    fair = cores / (cores - 1)  # one core of `cores` taken: 2x on 2 cores
    assert busy <= 1.1 * fair * alone, (f"{busy:.2f} s beside a busy process, {alone:.2f} s alone "
                                       f"(load {os.getloadavg()[0]:.1f})")
