"""The first-render benchmark's main-thread sampler: it finds where the main thread spends
its time."""

import time

from torchpt.bench.first_render import MainThreadSampler


def _spin(seconds: float) -> None:
    t = time.perf_counter()
    while time.perf_counter() - t < seconds:
        sum(range(100))


def _sleep_then_spin() -> None:
    time.sleep(0.15)
    _spin(0.15)


def test_sampler_gives_each_function_its_share_of_the_main_thread():
    s = MainThreadSampler(interval=0.002)
    s.start()
    _sleep_then_spin()
    s.stop()
    top = {name.rsplit(":", 1)[1]: (on, inner) for name, on, inner in s.top(50)}
    assert s.samples > 20
    on, inner = top["_sleep_then_spin"]
    assert 0.2 <= on <= s.seconds + 1e-6  # on the stack throughout
    assert 0.08 <= inner <= 0.22  # innermost while it sleeps (a C call)
    assert 0.08 <= top["_spin"][0] <= 0.22
