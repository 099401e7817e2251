"""The first-run notice: said when kernels compile, silent when they only load."""

from __future__ import annotations

import numba

from bridge import compile_notice


def test_a_compilation_is_announced_once_and_timed() -> None:
    @numba.njit
    def twice(x):
        return 2 * x

    @numba.njit
    def plus_one(x):
        return twice(x) + 1  # compiles ``twice`` inside: one outermost compilation

    said: list[str] = []
    with compile_notice.compile_notice(said.append) as watch:
        assert plus_one(3) == 7
        assert plus_one(4.5) == 10.0  # a second signature: compiled again, not announced again
    assert said[0] == compile_notice.STARTING
    assert watch.compiled == 2 and watch.seconds > 0
    assert said[1:] == [compile_notice.FINISHED.format(n=2, seconds=watch.seconds)]
    assert all(compile_notice.is_notice(f"mavatt: {line}") for line in said)


def test_nothing_is_said_when_nothing_compiles() -> None:
    @numba.njit
    def square(x):
        return x * x

    square(2)  # compiled before the block
    said: list[str] = []
    with compile_notice.compile_notice(said.append) as watch:
        assert square(3) == 9
    assert said == [] and watch.compiled == 0
    assert not compile_notice.is_notice("mavatt: compiled the log in 3 s")
